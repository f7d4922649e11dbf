"""Training data of the prior: a grasp dataset's grasps with their objects' clouds, in canonical frames.

:func:`build_training_set` reads a grasp dataset (``optigrasp.dataset``) and, for each object,
samples ``n_cloud`` surface points with their normals from its mesh, computes the cloud's
canonical frame (:func:`optigrasp.cloud.principal_frame`) and expresses the cloud and
the object's grasps in it. The result is one ``TrainingSet`` (arrays only; saved as an npz
without pickle so a resumed run reads it back instead of sampling again).

:func:`augment` draws, per grasp, a proper rotation among the four sign choices the canonical
frame can get wrong on a symmetric object, composed with a small random rotation, and applies it
to cloud and grasp together: the prior learns to cope with the frame's ambiguities.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib

import numpy as np
import trimesh

from optigrasp.cloud import principal_frame
from optigrasp.dataset import GraspDataset
from optigrasp.errors import InvalidDataset
from optigrasp.grasps import atomic_write_npz
from optigrasp.objects import object_path
from optigrasp.rotations import quat_to_matrix, rotvec_to_matrix

__all__ = ["TrainingSet", "build_training_set", "dataset_hash", "augment", "FLIPS"]

# The proper rotations that flip the signs of two canonical axes (and the identity).
FLIPS = np.array([np.diag(d) for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])], dtype=float)


@dataclasses.dataclass(frozen=True)
class TrainingSet:
    """Arrays of grasps in their object's canonical frame, and each object's cloud in it.

    Attributes:
        objects: (M,) object names.
        clouds, normals: (M, n_cloud, 3) surface points and outward normals, canonical frame.
        object_index: (K,) object of each grasp.
        wrist_pos: (K, 3), wrist_rot: (K, 3, 3), joints: (K, n) the grasps, canonical frame.
    """

    objects: np.ndarray
    clouds: np.ndarray
    normals: np.ndarray
    object_index: np.ndarray
    wrist_pos: np.ndarray
    wrist_rot: np.ndarray
    joints: np.ndarray

    def __len__(self) -> int:
        return len(self.object_index)

    def save(self, path) -> pathlib.Path:
        return atomic_write_npz(path, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @classmethod
    def load(cls, path) -> "TrainingSet":
        with np.load(path, allow_pickle=False) as d:
            return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls)})

    def subset_objects(self, names) -> "TrainingSet":
        """The grasps of the objects ``names`` (same order of objects as here)."""
        keep = np.isin(self.objects, list(names))
        remap = -np.ones(len(self.objects), dtype=int)
        remap[keep] = np.arange(keep.sum())
        g = keep[self.object_index]
        return TrainingSet(
            self.objects[keep], self.clouds[keep], self.normals[keep], remap[self.object_index[g]],
            self.wrist_pos[g], self.wrist_rot[g], self.joints[g],
        )


def dataset_hash(root) -> str:
    """SHA-256 of a dataset's index.json (it records every object's counts and settings)."""
    return hashlib.sha256((pathlib.Path(root) / "index.json").read_bytes()).hexdigest()


def surface_samples(mesh: trimesh.Trimesh, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points on the surface of ``mesh`` (area-weighted) and their face normals."""
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points, dtype=float), np.asarray(mesh.face_normals[faces], dtype=float)


def build_training_set(dataset_dir, joint_names, n_cloud: int = 2048, seed: int = 0, fraction: float = 1.0) -> TrainingSet:
    """Grasps of ``dataset_dir`` with their objects' clouds, in canonical frames.

    ``fraction`` < 1 keeps that share of each object's grasps (the first ones of a seeded
    permutation), for data-size studies.
    """
    ds = GraspDataset(dataset_dir)
    if tuple(ds.joint_names) != tuple(joint_names):
        raise InvalidDataset(f"{dataset_dir}: joints {list(ds.joint_names)} differ from the hand's {list(joint_names)}")
    rng = np.random.default_rng(seed)
    names, clouds, normals, idx, pos, rot, joints = [], [], [], [], [], [], []
    for obj in ds.objects:
        grasps = [s.grasps for s in (ds.load_shard(obj, k) for k in ds.shard_indices(obj))]
        t = np.concatenate([g.wrist_pos for g in grasps]) if grasps else np.zeros((0, 3))
        if len(t) == 0:
            continue
        q = np.concatenate([g.wrist_quat for g in grasps])
        th = np.concatenate([g.joints for g in grasps])
        keep = rng.permutation(len(t))[: max(1, int(round(fraction * len(t))))]
        keep.sort()
        mesh = trimesh.load(object_path(obj), force="mesh", process=True)
        p, n = surface_samples(mesh, n_cloud, seed=int(rng.integers(2**31)))
        T = principal_frame(p)
        Rc, c = T[:3, :3], T[:3, 3]
        names.append(obj)
        clouds.append((p - c) @ Rc)
        normals.append(n @ Rc)
        idx.append(np.full(len(keep), len(names) - 1))
        pos.append((t[keep] - c) @ Rc)
        rot.append(Rc.T @ quat_to_matrix(q[keep]))
        joints.append(th[keep])
    if not names:
        raise InvalidDataset(f"{dataset_dir}: no grasps")
    return TrainingSet(
        np.array(names), np.stack(clouds).astype(np.float32), np.stack(normals).astype(np.float32),
        np.concatenate(idx), np.concatenate(pos), np.concatenate(rot), np.concatenate(joints),
    )


def augment(rng: np.random.Generator, k: int, max_angle_rad: float = 0.25) -> np.ndarray:
    """(k, 3, 3) random rotations: a canonical sign flip composed with a small rotation."""
    flips = FLIPS[rng.integers(len(FLIPS), size=k)]
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    small = rotvec_to_matrix(axis * rng.uniform(0, max_angle_rad, size=(k, 1)))
    return small @ flips
