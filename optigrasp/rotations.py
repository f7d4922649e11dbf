"""Rotations in optigrasp's convention: quaternions are **wxyz** (MuJoCo's order).

scipy and Pinocchio store quaternions as xyzw; every conversion between the two orders happens
in this module and nowhere else.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "pose_to_matrix",
    "random_quat",
    "canonical_quat",
    "slerp",
]


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder quaternion(s) (..., 4) from wxyz to xyzw."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder quaternion(s) (..., 4) from xyzw to wxyz."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def quat_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of unit quaternion(s) (..., 4) wxyz."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(wxyz_to_xyzw(q.reshape(-1, 4))).as_matrix().reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4) wxyz with w >= 0 of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    q = xyzw_to_wxyz(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat())
    return canonical_quat(q).reshape(R.shape[:-2] + (4,))


def canonical_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """The same rotation(s) with w >= 0 (q and -q are one rotation)."""
    q = np.array(q_wxyz, dtype=float)
    flip = q[..., :1] < 0
    return np.where(flip, -q, q)


def quat_multiply(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of wxyz quaternions (..., 4)."""
    a = np.asarray(a_wxyz, dtype=float)
    b = np.asarray(b_wxyz, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """exp map: rotation matrix (..., 3, 3) of rotation vector(s) (..., 3), radians."""
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """log map: rotation vector(s) (..., 3) of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def pose_to_matrix(pos: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """Homogeneous transform(s) (..., 4, 4) from position(s) (..., 3) and quaternion(s) (..., 4)."""
    pos = np.asarray(pos, dtype=float)
    R = quat_to_matrix(quat_wxyz)
    T = np.zeros(pos.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = pos
    T[..., 3, 3] = 1.0
    return T


def random_quat(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly distributed unit quaternion(s) wxyz, w >= 0, drawn from ``rng``."""
    q = Rotation.random(1 if n is None else n, random_state=rng).as_quat()
    q = canonical_quat(xyzw_to_wxyz(q))
    return q[0] if n is None else q


def slerp(q0_wxyz: np.ndarray, q1_wxyz: np.ndarray, s: float) -> np.ndarray:
    """Spherical linear interpolation between two wxyz quaternions, s in [0, 1]."""
    q0 = np.asarray(q0_wxyz, dtype=float)
    q1 = np.asarray(q1_wxyz, dtype=float)
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # take the short way round
        q1, dot = -q1, -dot
    if dot > 1.0 - 1e-12:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    return (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1) / np.sin(theta)
