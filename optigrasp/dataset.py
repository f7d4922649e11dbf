"""The grasp dataset format, shared by the generator (evaluation.datagen) and training (prior).

A dataset is a folder::

    DIR/index.json                  what is in it (written atomically, derived from the shards)
    DIR/shards/<object>/<k>.npz     shard k of one object: its accepted grasps (maybe none)

Each shard holds the grasp-file keys (``optigrasp.grasps``: wrist_pos, wrist_quat, joints,
pregrasp_*, squeeze_joints, score, status) plus ``taxonomy`` (K,) int (index into the index's
``taxonomies``), ``attempts`` () int, ``attempts_per_taxonomy`` (T,) int and ``meta`` (JSON:
seed, elapsed seconds). Shards are written atomically (temporary file + rename), so a shard
file that exists is complete; a reader never needs more than one shard in memory.
``index.json``: ``format``, ``hand``, ``joint_names``, ``taxonomies``, ``config`` (generation
settings), ``objects`` {name: {"shards": [k, ...], "grasps": n, "attempts": m}}, ``totals``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile

import numpy as np

from optigrasp.errors import InvalidDataset, InvalidGraspFile
from optigrasp.grasps import GraspSet, atomic_write_npz

__all__ = ["FORMAT", "Shard", "GraspDataset", "write_shard", "write_json_atomic"]

FORMAT = "optigrasp-grasp-dataset/1"
_GRASP_KEYS = ("wrist_pos", "wrist_quat", "joints", "pregrasp_wrist_pos", "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints", "score", "status")


def write_json_atomic(path: pathlib.Path, data: dict) -> None:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


@dataclasses.dataclass(frozen=True)
class Shard:
    """One shard: its grasps (a GraspSet), their taxonomy indices and the attempt counts."""

    object: str
    index: int
    grasps: GraspSet
    taxonomy: np.ndarray
    attempts: int
    attempts_per_taxonomy: np.ndarray
    meta: dict


def shard_path(root: pathlib.Path, obj: str, k: int) -> pathlib.Path:
    return pathlib.Path(root) / "shards" / obj / f"{k:04d}.npz"


def write_shard(root, obj: str, k: int, grasps: GraspSet, taxonomy, attempts: int, attempts_per_taxonomy, meta: dict) -> pathlib.Path:
    """Write shard k of object ``obj`` atomically."""
    arrays = {name: np.asarray(getattr(grasps, name)) for name in _GRASP_KEYS}
    arrays["status"] = np.asarray(grasps.status, dtype=str)
    arrays.update(
        taxonomy=np.asarray(taxonomy, dtype=np.int16),
        attempts=np.array(int(attempts)),
        attempts_per_taxonomy=np.asarray(attempts_per_taxonomy, dtype=np.int64),
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    for name in ("wrist_pos", "wrist_quat", "joints", "pregrasp_wrist_pos", "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints"):
        arrays[name] = arrays[name].astype(np.float64)
    return atomic_write_npz(shard_path(root, obj, k), arrays)


class GraspDataset:
    """Read access to a dataset folder; shards are loaded one at a time.

    Raises InvalidDataset when the folder has no index, the index is not of this format, or a
    shard named by the index is missing or malformed (see :meth:`validate`).
    """

    def __init__(self, root):
        self.root = pathlib.Path(root)
        path = self.root / "index.json"
        if not path.is_file():
            raise InvalidDataset(f"{self.root}: no index.json; not a grasp dataset (make one with `optigrasp datagen`)")
        try:
            self.index = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise InvalidDataset(f"{path}: not valid JSON ({e})") from None
        if self.index.get("format") != FORMAT:
            raise InvalidDataset(f"{path}: format {self.index.get('format')!r}, expected {FORMAT!r}")
        self.hand = self.index["hand"]
        self.joint_names = tuple(self.index["joint_names"])
        self.taxonomies = tuple(self.index["taxonomies"])

    @property
    def objects(self) -> list[str]:
        return sorted(self.index["objects"])

    def shard_indices(self, obj: str) -> list[int]:
        return list(self.index["objects"][obj]["shards"])

    def load_shard(self, obj: str, k: int) -> Shard:
        path = shard_path(self.root, obj, k)
        if not path.is_file():
            raise InvalidDataset(f"{path}: shard listed in the index is missing")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except Exception as e:  # zip or pickle errors of a damaged file
            raise InvalidDataset(f"{path}: unreadable shard ({e})") from None
        missing = [n for n in (*_GRASP_KEYS, "taxonomy", "attempts", "attempts_per_taxonomy", "meta") if n not in arrays]
        if missing:
            raise InvalidDataset(f"{path}: shard lacks {missing}")
        try:
            grasps = GraspSet(hand=self.hand, joint_names=self.joint_names, meta={}, **{n: arrays[n] for n in _GRASP_KEYS})
        except InvalidGraspFile as e:
            raise InvalidDataset(f"{path}: {e}") from None
        taxonomy = arrays["taxonomy"].astype(int)
        if taxonomy.shape != (len(grasps),) or np.any((taxonomy < 0) | (taxonomy >= len(self.taxonomies))):
            raise InvalidDataset(f"{path}: taxonomy must be ({len(grasps)},) indices below {len(self.taxonomies)}")
        return Shard(obj, k, grasps, taxonomy, int(arrays["attempts"]), arrays["attempts_per_taxonomy"].astype(int), json.loads(str(arrays["meta"])))

    def shards(self):
        """Every shard, object by object, one at a time."""
        for obj in self.objects:
            for k in self.shard_indices(obj):
                yield self.load_shard(obj, k)

    def validate(self) -> dict:
        """Load every shard, check it against the index, and return the counts."""
        per_tax = np.zeros(len(self.taxonomies), dtype=int)
        grasps = attempts = 0
        per_object = {}
        for obj in self.objects:
            n = a = 0
            for k in self.shard_indices(obj):
                s = self.load_shard(obj, k)
                n += len(s.grasps)
                a += s.attempts
                np.add.at(per_tax, s.taxonomy, 1)
            entry = self.index["objects"][obj]
            if n != entry["grasps"] or a != entry["attempts"]:
                raise InvalidDataset(f"{self.root}: object {obj} has {n} grasps / {a} attempts in its shards, the index says {entry['grasps']} / {entry['attempts']}")
            per_object[obj] = n
            grasps += n
            attempts += a
        return {
            "hand": self.hand,
            "grasps": grasps,
            "objects": len(per_object),
            "attempts": attempts,
            "acceptance_rate": grasps / attempts if attempts else 0.0,
            "per_taxonomy": dict(zip(self.taxonomies, per_tax.tolist())),
            "per_hand": {self.hand: grasps},
            "per_object": per_object,
        }
