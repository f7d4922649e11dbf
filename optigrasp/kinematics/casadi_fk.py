"""Symbolic forward kinematics for CasADi, walked over the :class:`KinematicTree`.

The ``pin`` wheel has no ``pinocchio.casadi``, so the chain of transforms is written out here,
one Rodrigues rotation per hinge:

    Rot(a, q) = I + sin(q) [a]× + (1 − cos q) [a]×²

Expressions are built for any CasADi symbolic type (SX or MX) and any wrist rotation expression,
so that the refinement NLP can put its own parametrization (R₀·exp(δω)) in front.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from optigrasp.kinematics.tree import KinematicTree
from optigrasp.rotations import quat_to_matrix

__all__ = ["skew", "axis_angle_matrix", "rotvec_matrix", "quat_matrix", "body_transforms", "points_function"]


def skew(v):
    """Cross-product matrix [v]× of a 3-vector (numpy or CasADi)."""
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def axis_angle_matrix(axis: np.ndarray, angle):
    """Rotation about the constant unit ``axis`` by the symbolic ``angle``."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return ca.DM.eye(3) + ca.sin(angle) * ca.DM(K) + (1 - ca.cos(angle)) * ca.DM(K @ K)


def rotvec_matrix(w, eps: float = 1e-8):
    """exp map of a symbolic rotation vector, smooth at zero.

    exp([w]×) = I + a(θ)[w]× + b(θ)[w]×² with a = sin θ / θ and b = (1 − cos θ)/θ², θ = ‖w‖.
    Near zero the Taylor series a ≈ 1 − θ²/6, b ≈ 1/2 − θ²/24 replaces the ratios, so the
    expression and its derivatives stay finite at θ = 0.
    """
    th2 = ca.dot(w, w)
    th = ca.sqrt(th2 + 1e-300)
    small = th2 < eps
    a = ca.if_else(small, 1 - th2 / 6 + th2 * th2 / 120, ca.sin(th) / th)
    b = ca.if_else(small, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - ca.cos(th)) / th2)
    K = skew(w)
    return ca.DM.eye(3) + a * K + b * (K @ K)


def quat_matrix(q):
    """Rotation matrix of a symbolic unit quaternion wxyz (not normalized here)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def body_transforms(tree: KinematicTree, wrist_rot, wrist_pos, joints) -> list[tuple]:
    """(R, p) of every body of ``tree`` for a symbolic wrist rotation matrix, position and joints."""
    out = []
    for b in range(tree.n_bodies):
        p = tree.parent[b]
        R_par, p_par = (wrist_rot, wrist_pos) if p < 0 else out[p]
        R_loc = ca.DM(quat_to_matrix(tree.body_quat[b]))
        R = R_par @ R_loc
        pos = p_par + R_par @ ca.DM(tree.body_pos[b])
        j = tree.joint[b]
        if j >= 0:
            a = ca.DM(tree.joint_anchor[j])
            R_j = axis_angle_matrix(tree.joint_axis[j], joints[j] - tree.joint_ref[j])
            anchor_world = pos + R @ a
            R = R @ R_j
            pos = anchor_world - R @ a
        out.append((R, pos))
    return out


def points_function(tree: KinematicTree, bodies: np.ndarray, local_points: np.ndarray, name: str = "points") -> ca.Function:
    """Compiled CasADi function (wrist_pos 3, wrist_quat 4 wxyz, joints n) -> (N, 3) world points.

    Point i is ``local_points[i]`` fixed in body ``bodies[i]`` (indices into ``tree.body_names``).
    """
    t = ca.SX.sym("wrist_pos", 3)
    q = ca.SX.sym("wrist_quat", 4)
    th = ca.SX.sym("joints", tree.n_joints)
    T = body_transforms(tree, quat_matrix(q / ca.norm_2(q)), t, th)
    rows = [(T[b][1] + T[b][0] @ ca.DM(x)).T for b, x in zip(bodies, local_points)]
    return ca.Function(name, [t, q, th], [ca.vertcat(*rows)], ["wrist_pos", "wrist_quat", "joints"], ["points"])
