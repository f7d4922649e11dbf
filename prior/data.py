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

__all__ = ["TrainingSet", "SDFGrids", "build_training_set", "build_sdf_grids", "dataset_hash", "augment", "FLIPS"]

# The proper rotations that flip the signs of two canonical axes (and the identity).
FLIPS = np.array([np.diag(d) for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])], dtype=float)


class _ArrayFile:
    """save / load of a dataclass of arrays as one npz (no pickle, written atomically)."""

    def save(self, path) -> pathlib.Path:
        return atomic_write_npz(path, {f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @classmethod
    def load(cls, path):
        with np.load(path, allow_pickle=False) as d:
            return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls)})


@dataclasses.dataclass(frozen=True)
class TrainingSet(_ArrayFile):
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


@dataclasses.dataclass(frozen=True)
class SDFGrids(_ArrayFile):
    """A signed distance grid per object of a ``TrainingSet``, canonical frame (negative inside).

    Attributes:
        objects: (M,) object names, in the training set's order.
        values: (M, R, R, R) signed distances, m, at the nodes ``lo + (hi - lo) * (i, j, k) / (R - 1)``.
        lo, hi: (M, 3) corners of each grid.
    """

    objects: np.ndarray
    values: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def subset_objects(self, names) -> "SDFGrids":
        keep = np.isin(self.objects, list(names))
        return SDFGrids(self.objects[keep], self.values[keep], self.lo[keep], self.hi[keep])


def build_sdf_grids(ts: TrainingSet, resolution: int = 40, margin_m: float = 0.025) -> SDFGrids:
    """Signed distance grids of the training set's clouds, over their bounds grown by ``margin_m``.

    Inside is the inside of the convex pieces that ``ObjectGeometry.from_cloud`` builds from the
    cloud (what the planner itself plans against), the magnitude the distance to the nearest
    cloud point: a robust depth deep inside, where the nearest sample's tangent plane is not.
    """
    from scipy.spatial import cKDTree

    from optigrasp.geometry import ObjectGeometry

    values, los, his = [], [], []
    for cloud in ts.clouds.astype(float):
        lo, hi = cloud.min(0) - margin_m, cloud.max(0) + margin_m
        axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        distance = cKDTree(cloud).query(nodes)[0]
        inside = ObjectGeometry.from_cloud(cloud).contains(nodes)
        values.append(np.where(inside, -distance, distance).reshape((resolution,) * 3))
        los.append(lo)
        his.append(hi)
    return SDFGrids(ts.objects.copy(), np.stack(values).astype(np.float32), np.stack(los), np.stack(his))


def augment(rng: np.random.Generator, k: int, max_angle_rad: float = 0.25) -> np.ndarray:
    """(k, 3, 3) random rotations: a canonical sign flip composed with a small rotation."""
    flips = FLIPS[rng.integers(len(FLIPS), size=k)]
    axis = rng.normal(size=(k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    small = rotvec_to_matrix(axis * rng.uniform(0, max_angle_rad, size=(k, 1)))
    return small @ flips
