"""Squeeze postures whose grip forces balance on the object.

A position-controlled hand squeezes with joint torques τ = k_p (θ_squeeze − θ_contact). If the
contact forces that τ produces do not sum to zero wrench, the free object turns and slides until
they do — the judge measures that motion against its 15° / 5 cm limits, and on the benchmark
seeds it is the main reason grasps fail (the object had turned by a median 18–29° once the
fingers had closed, before any external force). The balanced squeeze chooses the forces first:

1. contacts: for every hand body, its collision geom nearest the object, if within
   ``squeeze_contact_gap_m`` — the witness point and the unit normal along which the hand pushes;
2. forces: each contact's force in its friction cone (μ ``squeeze_friction``,
   ``squeeze_cone_edges`` edges), every finger pushing with at least ``squeeze_force_n`` along
   its normals, the palm (and any body without joints) pushing only as much as balance needs;
   chosen by non-negative least squares (``scipy.optimize.nnls``) to make the net wrench on the
   object as small as possible, torques taken about the centre of mass and divided by the mean
   contact radius, with the added forces penalized (``squeeze_regularization``): a grip balanced
   only by tens of newtons of internal force makes the fingers slam into a free object, and
   judged grasps with such grips failed most of the time (18 % success with a finger above 20 N,
   against 46–50 % at 6–20 N, at a penalty of 0.01);
3. torques τ = Σ Jᵢᵀ fᵢ (Jᵢ the point Jacobian of contact i, from the hinge axes), and
   θ_squeeze = θ_contact + τ / ``squeeze_kp``, clipped to the joint limits (and couplings).

No torch; numpy and scipy only, so the refinement keeps its dependencies.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import nnls


@dataclasses.dataclass(frozen=True)
class GraspForces:
    """Contacts of a grasp and the balanced forces chosen for them.

    Attributes:
        bodies: (m,) tree index of each contact's hand body.
        finger: (m,) index into ``hand.fingers`` of the contact's finger, −1 for the palm.
        points: (m, 3) contact points on the hand, object frame, m.
        normals: (m, 3) unit directions along which the hand pushes the object.
        forces: (m, 3) force of the hand on the object at each contact, N.
        residual: (6,) net wrench of the forces (N; torque N·m divided by the contact radius, N).
    """

    bodies: np.ndarray
    finger: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    forces: np.ndarray
    residual: np.ndarray

    @property
    def residual_norm(self) -> float:
        return float(np.linalg.norm(self.residual))

    @property
    def relative_residual(self) -> float:
        """‖net wrench‖ over the sum of the contacts' normal forces (0 when balanced)."""
        total = float(np.sum(self.forces * self.normals))
        return self.residual_norm / total if total > 0 else float("inf")


def grasp_contacts(hand, obj, wrist_pos, wrist_quat, joints, reach: np.ndarray, contact_gap_m: float):
    """(bodies, finger, points, normals) of the hand bodies within ``contact_gap_m`` of the object."""
    poses = hand.geom_poses(wrist_pos, wrist_quat, joints)
    finger_of_geom = {g: k for k, f in enumerate(hand.fingers) for g in f.geoms}
    best = {}
    bound = obj.piece_box_distances(poses[:, :3, 3]) - reach[:, None]  # (G, P) lower bounds of the distances
    near = bound.min(axis=1) <= contact_gap_m  # the others are farther than the gap
    for gi in np.flatnonzero(near):
        geom = hand.geoms[gi]
        d, p_hand, _, n, _ = obj.shape_distance(geom.shape, poses[gi], reach[gi], contact_gap_m, bounds=bound[gi])
        if d <= contact_gap_m and (geom.body not in best or d < best[geom.body][0]):
            best[geom.body] = (d, gi, np.asarray(p_hand, dtype=float), np.asarray(n, dtype=float))
    bodies = np.array(sorted(best), dtype=int)
    finger = np.array([finger_of_geom.get(best[b][1], -1) for b in bodies], dtype=int)
    points = np.array([best[b][2] for b in bodies]).reshape(-1, 3)
    normals = np.array([best[b][3] / np.linalg.norm(best[b][3]) for b in bodies]).reshape(-1, 3)
    return bodies, finger, points, normals


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b of two 3-vectors: ``np.cross``'s arithmetic without its overhead (it is called
    thousands of times per refined grasp)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def tangents(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit ``normal`` to an orthonormal frame."""
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = _cross(normal, a)
    t1 /= np.linalg.norm(t1)
    return t1, _cross(normal, t1)


def cone_edges(normal: np.ndarray, mu: float, k: int) -> np.ndarray:
    """(k, 3) unit edges of the friction cone of half-angle atan(μ) about ``normal``."""
    t1, t2 = tangents(normal)
    phi = 2 * np.pi * np.arange(k) / k
    e = normal[None] + mu * (np.cos(phi)[:, None] * t1[None] + np.sin(phi)[:, None] * t2[None])
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def balance_forces(points, normals, finger, center, finger_force_n: float, mu: float, n_edges: int, regularization: float):
    """Forces (m, 3) in the friction cones with least net wrench; see the module docstring.

    Each finger's contacts share ``finger_force_n`` as a fixed push along their normals; on top
    of it every contact may add any force of its cone (weights ≥ 0 on the cone edges).
    """
    m = len(points)
    r = points - center
    radius = max(float(np.mean(np.linalg.norm(r, axis=1))), 1e-3)
    base = np.zeros((m, 3))
    for f in set(finger.tolist()) - {-1}:
        sel = finger == f
        base[sel] = normals[sel] * (finger_force_n / sel.sum())
    edges = np.stack([cone_edges(n, mu, n_edges) for n in normals])  # (m, k, 3)

    def wrench(F):  # (..., m, 3) → (..., 6)
        return np.concatenate([F.sum(axis=-2), np.cross(r, F).sum(axis=-2) / radius], axis=-1)

    # column (i, e): the wrench of a unit force along edge e at contact i
    cols = np.zeros((m * n_edges, m, 3))
    cols[np.arange(m * n_edges), np.repeat(np.arange(m), n_edges)] = edges.reshape(-1, 3)
    A = wrench(cols).T  # (6, m k)
    b = -wrench(base)
    A_reg = np.vstack([A, regularization * np.eye(m * n_edges)])
    b_reg = np.concatenate([b, np.zeros(m * n_edges)])
    # non-negative least squares (the regularization makes the minimizer unique): scipy's
    # Lawson–Hanson NNLS, a quarter of the time of lsq_linear's BVLS for the same solution
    w = nnls(A_reg, b_reg, maxiter=50 * A_reg.shape[1])[0]
    forces = base + np.einsum("mk,mkj->mj", w.reshape(m, n_edges), edges)
    return forces, wrench(forces)


def point_jacobians(hand, wrist_pos, wrist_quat, joints, bodies, points) -> np.ndarray:
    """(m, 3, n) derivatives of points fixed in ``bodies`` with respect to the joints.

    Column j of a point p on body b: a_j × (p − o_j) for every hinge j on b's chain, with the
    hinge's world axis a_j and anchor o_j at the posed configuration (zero elsewhere).
    """
    tree = hand.tree
    T = hand.body_poses(wrist_pos, wrist_quat, joints)
    J = np.zeros((len(bodies), 3, hand.n_joints))
    for i, (b, p) in enumerate(zip(np.asarray(bodies, dtype=int), np.asarray(points, dtype=float).reshape(-1, 3))):
        k = int(b)
        while k >= 0:
            j = int(tree.joint[k])
            if j >= 0:
                axis = T[k, :3, :3] @ tree.joint_axis[j]
                anchor = T[k, :3, :3] @ tree.joint_anchor[j] + T[k, :3, 3]
                J[i, :, j] = _cross(axis, p - anchor)
            k = int(tree.parent[k])
    return J


def balanced_squeeze(hand, obj, wrist_pos, wrist_quat, contact_joints, reach, config, center):
    """(squeeze joints, GraspForces), or (None, forces) when no finger touches the object.

    ``contact_joints``: the grasp with every finger closed to contact; ``config``: a
    RefineConfig (its ``squeeze_*`` fields); ``center``: the object's centre for torques.
    """
    th = np.asarray(contact_joints, dtype=float)
    bodies, finger, points, normals = grasp_contacts(hand, obj, wrist_pos, wrist_quat, th, reach, config.squeeze_contact_gap_m)
    if not np.any(finger >= 0):
        empty = np.zeros((len(bodies), 3))
        return None, GraspForces(bodies, finger, points, normals, empty, np.zeros(6))
    forces, residual = balance_forces(points, normals, finger, np.asarray(center, dtype=float), config.squeeze_force_n,
                                      config.squeeze_friction, config.squeeze_cone_edges, config.squeeze_regularization)
    active = finger >= 0
    J = point_jacobians(hand, wrist_pos, wrist_quat, th, bodies[active], points[active])
    tau = np.einsum("mij,mi->j", J, forces[active])
    squeeze = hand.clip_joints(th + tau / config.squeeze_kp)
    return squeeze, GraspForces(bodies, finger, points, normals, forces, residual)
