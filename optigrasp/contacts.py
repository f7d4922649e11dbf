"""Contact candidate points on the palmar surfaces of a hand, generated from its collision geoms.

DVGG hand-labels about 50 points per hand; here they are generated deterministically so that a
new hand needs no labelling:

1. sample every collision geom's surface densely (trimesh primitives of the same shape, fixed
   seed) and drop samples that lie inside another geom of the hand (hidden surface);
2. keep the palmar samples: on a finger link, those whose outward normal n faces the direction
   the link moves when its nearest closing joint flexes, n · v̂ ≥ cos(finger_angle) with
   v = s · a × (x − c) (axis a, anchor c, closing sign s); on the palm, n · palm_normal ≥
   cos(palm_angle);
3. pick N of them by farthest point sampling over the open hand: ``palm_share`` of them on
   the palm, the rest shared evenly by the fingers, each group sampled on its own from its most
   distal point (so fingertips are always covered).

The result goes into the hand's metadata file (``optigrasp hands contacts NAME --write``).
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

__all__ = ["generate_contact_candidates", "farthest_point_sampling"]


def farthest_point_sampling(points: np.ndarray, k: int, start: list[int] | None = None) -> np.ndarray:
    """Indices of ``k`` points of (N, 3) ``points`` chosen greedily farthest from those chosen.

    Deterministic: starts from ``start`` (default: the point farthest from the centroid).
    """
    points = np.asarray(points, dtype=float)
    if k >= len(points):
        return np.arange(len(points))
    chosen = list(start) if start else [int(np.argmax(np.linalg.norm(points - points.mean(0), axis=1)))]
    d = np.min(np.linalg.norm(points[:, None] - points[chosen][None], axis=2), axis=1)
    # per-axis arrays: the distances norm() gives, bit for bit ((x² + y²) + z², then the root),
    # in a third of the time (the loop runs k times; the prior calls it on every cloud)
    x, y, z = (np.ascontiguousarray(points[:, j]) for j in range(3))
    while len(chosen) < k:
        i = int(np.argmax(d))
        chosen.append(i)
        np.minimum(d, np.sqrt((x - x[i]) ** 2 + (y - y[i]) ** 2 + (z - z[i]) ** 2), out=d)
    return np.array(chosen[:k], dtype=int)


def _geom_mesh(geom) -> trimesh.Trimesh:
    s = geom.size
    if geom.kind == "box":
        mesh = trimesh.creation.box(extents=2 * s[:3])
    elif geom.kind == "capsule":
        mesh = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[24, 24])
    elif geom.kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=32)
    elif geom.kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=s[0])
    elif geom.kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=3)
        mesh.apply_scale(s[:3])
    else:  # mesh geoms collide as the hull of their vertices
        mesh = trimesh.convex.convex_hull(geom.key_points)
    return mesh


def _body_frames(hand, joints):
    return hand.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), joints)


def generate_contact_candidates(
    hand,
    n_points: int = 50,
    samples_per_cm2: float = 40.0,
    finger_angle_deg: float = 50.0,
    palm_angle_deg: float = 30.0,
    palm_share: float = 0.2,
    seed: int = 0,
) -> list[dict]:
    """Contact candidate points of ``hand`` as metadata records {body, pos, normal} (body frame)."""
    rng = np.random.default_rng(seed)
    tree = hand.tree
    open_q = hand.open_posture
    T = _body_frames(hand, open_q)
    root_R = T[hand.palm_body, :3, :3]
    palm_n = root_R @ hand.palm_normal

    # Palm-side bodies: the palm and bodies that are neither the palm's descendants nor ancestors
    # are not used; finger links are the palm's descendants.
    def ancestors(b):
        out = []
        while b >= 0:
            out.append(b)
            b = tree.parent[b]
        return out

    finger_joint = {}  # body -> (axis world, anchor world, sign) of its nearest closing joint
    for b in range(tree.n_bodies):
        chain = ancestors(b)
        if hand.palm_body not in chain or b == hand.palm_body:
            continue
        for a in chain:
            j = tree.joint[a]
            if j >= 0 and hand.closing[j] != 0:
                axis = T[a, :3, :3] @ tree.joint_axis[j]
                anchor = T[a, :3, :3] @ tree.joint_anchor[j] + T[a, :3, 3]
                finger_joint[b] = (axis, anchor, float(np.sign(hand.closing[j])))
                break

    hulls = []
    for g in hand.geoms:
        Tg = T[g.body] @ g.pose_in_body()
        mesh = _geom_mesh(g).copy()
        mesh.apply_transform(Tg)
        hulls.append(ConvexHull(mesh.vertices).equations)

    pts, nrm, bodies = [], [], []
    cos_f, cos_p = np.cos(np.radians(finger_angle_deg)), np.cos(np.radians(palm_angle_deg))
    for gi, g in enumerate(hand.geoms):
        if g.body != hand.palm_body and g.body not in finger_joint:
            continue
        Tg = T[g.body] @ g.pose_in_body()
        mesh = _geom_mesh(g)
        mesh.apply_transform(Tg)
        count = max(int(mesh.area * 1e4 * samples_per_cm2), 50)
        x, face = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2**31)))
        n = mesh.face_normals[face]
        if g.body == hand.palm_body:
            keep = n @ palm_n >= cos_p
        else:
            axis, anchor, s = finger_joint[g.body]
            v = s * np.cross(axis, x - anchor)
            v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
            keep = np.einsum("ij,ij->i", n, v) >= cos_f
        for hj, eq in enumerate(hulls):  # drop surface hidden inside another geom
            if hj != gi:
                inside = np.all(x @ eq[:, :3].T + eq[:, 3] < -5e-4, axis=1)
                keep &= ~inside
        pts.append(x[keep])
        nrm.append(n[keep])
        bodies.append(np.full(int(keep.sum()), g.body))
    pts, nrm, bodies = np.concatenate(pts), np.concatenate(nrm), np.concatenate(bodies)

    # Quotas: a share for the palm, the rest evenly over the fingers (subtrees of the palm's
    # children); farthest point sampling inside each group, from its most distal sample.
    group = np.full(len(bodies), -1)
    fingers = [b for b in range(tree.n_bodies) if tree.parent[b] == hand.palm_body]
    for f, root in enumerate(fingers):
        members = [b for b in finger_joint if root in ancestors(b)]
        group[np.isin(bodies, members)] = f
    n_palm = int(round(palm_share * n_points))
    n_finger = np.full(len(fingers), (n_points - n_palm) // len(fingers))
    n_finger[: (n_points - n_palm) - n_finger.sum()] += 1
    palm_centre = T[hand.palm_body, :3, 3]
    chosen = []
    for f, k in [(-1, n_palm), *enumerate(n_finger)]:
        idx = np.flatnonzero(group == f)
        first = int(np.argmax(np.linalg.norm(pts[idx] - palm_centre, axis=1)))
        chosen.extend(idx[farthest_point_sampling(pts[idx], int(k), start=[first])])

    records = []
    for i in chosen:
        b = int(bodies[i])
        R, p = T[b, :3, :3], T[b, :3, 3]
        records.append(
            {
                "body": tree.body_names[b],
                "pos": [round(float(v), 6) for v in R.T @ (pts[i] - p)],
                "normal": [round(float(v), 6) for v in R.T @ nrm[i]],
            }
        )
    records.sort(key=lambda r: (tree.body_names.index(r["body"]), r["pos"]))
    return records
