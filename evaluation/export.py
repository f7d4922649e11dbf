"""Export grasps to DexGraspBench's data format.

One file per grasp with the keys DexGraspBench reads: ``obj_scale`` (float), ``obj_pose``
(7: position + wxyz quaternion of the object; identity, since optigrasp grasps are in the object
frame), ``obj_path`` (str), and ``pregrasp_qpos``, ``grasp_qpos``, ``squeeze_qpos`` — hand qpos
= wrist position (3) + wxyz quaternion (4) + joints in the hand model's order; the squeeze keeps
the grasp's wrist pose.

optigrasp writes no pickles, so each file is an ``.npz`` rather than DexGraspBench's pickled
dict ``.npy``; ``dict(np.load(path))`` gives the same dictionary (its strings as 0-d arrays:
``str(d["obj_path"])``).
"""

from __future__ import annotations

import pathlib

import numpy as np

from optigrasp.grasps import GraspSet, atomic_write_npz

__all__ = ["dexgraspbench_records", "export_dexgraspbench"]


def dexgraspbench_records(grasps: GraspSet, obj_path: str, obj_scale: float = 1.0) -> list[dict]:
    """The grasps as DexGraspBench dictionaries."""
    out = []
    for i in range(len(grasps)):
        out.append(
            {
                "obj_scale": float(obj_scale),
                "obj_pose": np.array([0.0, 0, 0, 1, 0, 0, 0]),
                "obj_path": str(obj_path),
                "pregrasp_qpos": np.concatenate([grasps.pregrasp_wrist_pos[i], grasps.pregrasp_wrist_quat[i], grasps.pregrasp_joints[i]]),
                "grasp_qpos": np.concatenate([grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i]]),
                "squeeze_qpos": np.concatenate([grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.squeeze_joints[i]]),
            }
        )
    return out


def export_dexgraspbench(grasps: GraspSet, obj_path: str, out_dir, obj_scale: float = 1.0) -> list[pathlib.Path]:
    """Write one ``<out_dir>/<i>.npz`` per grasp; returns the paths."""
    out_dir = pathlib.Path(out_dir)
    paths = []
    for i, rec in enumerate(dexgraspbench_records(grasps, obj_path, obj_scale)):
        arrays = {k: np.asarray(v) for k, v in rec.items()}
        paths.append(atomic_write_npz(out_dir / f"{i}.npz", arrays))
    return paths
