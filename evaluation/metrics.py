"""Grasp metrics of docs/protocol.md §2 that do not need simulation.

- ε (Q1, Ferrari–Canny): contact forces within linearized friction cones, 6-D wrenches with
  torque divided by the mean contact radius, distance from the origin to their convex hull.
- Penetration volume: voxel centres of the object inside the hand's collision geoms.
- Coverage rate and diversity over grasp sets.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree

from optigrasp.errors import InvalidGrasp

__all__ = ["epsilon_q1", "object_voxels", "points_in_geom", "penetration_volume", "coverage_rate", "diversity"]


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


def epsilon_q1(points: np.ndarray, normals: np.ndarray, center: np.ndarray, mu: float, edges: int = 8) -> float:
    """Ferrari–Canny ε of contacts at ``points`` pushing along ``normals`` (unit, into the object).

    Each friction cone (coefficient ``mu``) is linearized by ``edges`` unit-normal-force edge
    vectors f = n + mu·(cos φ t1 + sin φ t2); each gives the wrench [f, (p − c) × f / ρ] with
    ρ the mean distance of the contacts to ``center``. ε is the radius of the largest origin-
    centred ball inside the hull of all these wrenches, 0 when the origin is outside it (no
    force closure) or the hull is degenerate.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    if len(points) < 2:
        return 0.0
    rho = float(np.mean(np.linalg.norm(points - center, axis=1)))
    rho = max(rho, 1e-6)
    wrenches = []
    for p, n in zip(points, normals):
        n = n / np.linalg.norm(n)
        t1, t2 = _tangent_basis(n)
        for phi in np.linspace(0, 2 * np.pi, edges, endpoint=False):
            f = n + mu * (np.cos(phi) * t1 + np.sin(phi) * t2)
            wrenches.append(np.concatenate([f, np.cross(p - center, f) / rho]))
    try:
        hull = ConvexHull(np.array(wrenches))
    except (QhullError, ValueError):
        return 0.0
    offsets = hull.equations[:, -1]  # n·x + b <= 0 inside; the origin is inside iff all b < 0
    if np.any(offsets >= 0):
        return 0.0
    return float(np.min(-offsets))


def object_voxels(obj, pitch: float) -> np.ndarray:
    """Centres (V, 3) of the voxels (pitch ``pitch`` m) filling the object.

    From the mesh when there is one (trimesh voxelization, filled), else from the convex pieces.
    """
    if obj.mesh is not None:
        grid = obj.mesh.voxelized(pitch).fill()
        return np.asarray(grid.points, dtype=float)
    lo, hi = obj.bounds
    axes = [np.arange(lo[i] + pitch / 2, hi[i], pitch) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return g[obj.contains(g)]


def points_in_geom(geom, T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) True where world points lie inside a hand collision geom (HandGeom) at pose ``T``."""
    local = (points - T[:3, 3]) @ T[:3, :3]
    s = geom.size
    if geom.kind == "box":
        return np.all(np.abs(local) <= s[:3], axis=1)
    if geom.kind == "sphere":
        return np.linalg.norm(local, axis=1) <= s[0]
    if geom.kind == "capsule":
        z = np.clip(local[:, 2], -s[1], s[1])
        return np.linalg.norm(local - np.c_[np.zeros((len(local), 2)), z], axis=1) <= s[0]
    if geom.kind == "cylinder":
        return (np.hypot(local[:, 0], local[:, 1]) <= s[0]) & (np.abs(local[:, 2]) <= s[1])
    if geom.kind == "ellipsoid":
        return np.sum((local / s[:3]) ** 2, axis=1) <= 1.0
    eq = ConvexHull(geom.key_points).equations  # mesh geoms: their hull
    return np.all(local @ eq[:, :3].T + eq[:, 3] <= 0, axis=1)


def penetration_volume(hand, geom_poses: np.ndarray, voxels: np.ndarray, pitch: float) -> float:
    """Volume (m³) of the object's voxels whose centres lie inside any hand collision geom."""
    inside = np.zeros(len(voxels), dtype=bool)
    if len(voxels) == 0:
        return 0.0
    lo, hi = voxels.min(0), voxels.max(0)
    for geom, T in zip(hand.geoms, geom_poses):
        reach = float(np.max(np.linalg.norm(geom.key_points, axis=1)) + geom.radius)
        c = T[:3, 3]
        if np.any(c + reach < lo) or np.any(c - reach > hi):
            continue
        near = np.all(np.abs(voxels - c) <= reach, axis=1)
        if near.any():
            idx = np.flatnonzero(near)
            inside[idx[points_in_geom(geom, T, voxels[idx])]] = True
    return float(inside.sum()) * pitch**3


def coverage_rate(generated_wrist_pos: np.ndarray, positive_wrist_pos: np.ndarray, radius: float = 0.02) -> float:
    """Fraction of positive grasps whose wrist translation lies within ``radius`` m of a generated one."""
    positive = np.asarray(positive_wrist_pos, dtype=float).reshape(-1, 3)
    generated = np.asarray(generated_wrist_pos, dtype=float).reshape(-1, 3)
    if len(positive) == 0:
        raise InvalidGrasp("coverage needs at least one positive grasp")
    if len(generated) == 0:
        return 0.0
    d, _ = cKDTree(generated).query(positive)
    return float(np.mean(d <= radius))


def diversity(grasps, success: np.ndarray | None = None) -> dict:
    """Diversity of (successful) grasps: mean per-joint std (rad) and PCA explained variance.

    PCA is over [wrist translation, wrist axis-angle, joints] (standardized); returned as the
    cumulative explained variance ratio of the first components.
    """
    from optigrasp.rotations import quat_to_matrix, matrix_to_rotvec

    idx = np.arange(len(grasps)) if success is None else np.flatnonzero(success)
    if len(idx) < 2:
        return {"n": int(len(idx)), "joint_std_mean_rad": 0.0, "pca_cumulative_explained_variance": []}
    joints = grasps.joints[idx]
    feats = np.concatenate([grasps.wrist_pos[idx], matrix_to_rotvec(quat_to_matrix(grasps.wrist_quat[idx])), joints], axis=1)
    std = feats.std(axis=0)
    z = (feats - feats.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    s = np.linalg.svd(z, compute_uv=False) ** 2
    ratio = np.cumsum(s) / s.sum() if s.sum() > 0 else np.zeros_like(s)
    return {
        "n": int(len(idx)),
        "joint_std_mean_rad": float(joints.std(axis=0).mean()),
        "pca_cumulative_explained_variance": [float(r) for r in ratio[: min(10, len(ratio))]],
    }
