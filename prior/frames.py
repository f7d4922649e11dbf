"""The canonical frame of a point cloud, so that the learned prior sees every cloud in one pose.

A cloud arrives in any rigid frame (a camera's). Its canonical frame has its origin at the
centroid and its axes along the principal axes of the points (largest spread first), each axis
pointing toward the side where the points' third moment is positive, and the third axis
completing a right-handed frame. Rotating and moving the cloud rotates and moves its canonical
frame with it, so the prior's grasps follow the cloud exactly (up to rounding), except where
the cloud is symmetric: equal spreads or a vanishing third moment leave the axes free, and there
the object looks (nearly) the same in each of the choices. The prior is trained with those
ambiguities as augmentation (see :mod:`optigrasp.prior.data`).

numpy only: the frame is computed once per cloud, before any network runs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["canonical_frame", "farthest_point_indices"]


def canonical_frame(points: np.ndarray) -> np.ndarray:
    """4×4 pose of the canonical frame of ``points`` (N, 3) in the points' frame.

    ``T⁻¹ · p`` gives the points in the canonical frame.
    """
    p = np.asarray(points, dtype=float)
    c = p.mean(axis=0)
    d = p - c
    _, vecs = np.linalg.eigh(d.T @ d / len(d))
    R = vecs[:, ::-1].copy()  # largest spread first
    for k in range(2):
        if np.sum((d @ R[:, k]) ** 3) < 0:
            R[:, k] = -R[:, k]
    R[:, 2] = np.cross(R[:, 0], R[:, 1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, c
    return T


def farthest_point_indices(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` points of ``points`` (N, 3) chosen by farthest point sampling.

    Starts at the point farthest from the centroid, so that the choice does not depend on the
    order of the points (up to exact ties). All indices when N ≤ n.
    """
    p = np.asarray(points, dtype=float)
    if len(p) <= n:
        return np.arange(len(p))
    d = p - p.mean(0)
    first = int(np.argmax(np.einsum("ij,ij->i", d, d)))
    x, y, z = (np.ascontiguousarray(p[:, k]) for k in range(3))  # per-axis arrays: fewer, cheaper numpy calls
    chosen = np.empty(n, dtype=int)
    chosen[0] = first
    dist = (x - x[first]) ** 2 + (y - y[first]) ** 2 + (z - z[first]) ** 2
    for i in range(1, n):
        j = int(np.argmax(dist))
        chosen[i] = j
        np.minimum(dist, (x - x[j]) ** 2 + (y - y[j]) ** 2 + (z - z[j]) ** 2, out=dist)
    return chosen
