"""The grasp dataset format, shared by the generator (evaluation.datagen) and training (prior).

A dataset is a folder::

    DIR/index.json                  what is in it (written atomically)
    DIR/shards/<object>/<k>.npz     a shard of one object: its accepted grasps (maybe none)

Each shard holds the grasp-file keys (``optigrasp.grasps``: wrist_pos, wrist_quat, joints,
pregrasp_*, squeeze_joints, score, status) plus ``taxonomy`` (K,) int (index into the index's
``taxonomies``), ``attempts`` () int, ``attempts_per_taxonomy`` (T,) int, ``units`` () int and
``meta`` (JSON: seed, elapsed seconds). A generator writes one shard per unit of work (units
= 1); ``pack`` merges an object's shards into one (units = how many it merged). The shards of
an object form a chain: the first is ``0000.npz``, each next one starts at the unit after the
previous one's last (k + units); files off the chain (left by an interrupted pack) are ignored.
Shards are written atomically (temporary file + rename), so a shard file that exists is
complete; a reader never needs more than one shard in memory. ``index.json``: ``format``,
``hand``, ``joint_names``, ``taxonomies``, ``config`` (generation settings), ``objects``
{name: {"grasps": n, "attempts": m, ...}}, ``totals``.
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

__all__ = ["FORMAT", "Shard", "GraspDataset", "write_shard", "write_json_atomic", "shard_chain", "pack_dataset"]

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
    units: int = 1


def shard_path(root: pathlib.Path, obj: str, k: int) -> pathlib.Path:
    return pathlib.Path(root) / "shards" / obj / f"{k:04d}.npz"


def shard_chain(root, obj: str) -> list[tuple[int, int, int, int]]:
    """(k, units, grasps, attempts) of the shards on an object's chain, in order."""
    out, k = [], 0
    while True:
        path = shard_path(root, obj, k)
        if not path.is_file():
            return out
        try:
            with np.load(path, allow_pickle=False) as data:
                units = int(data["units"]) if "units" in data.files else 1
                out.append((k, units, int(len(data["wrist_pos"])), int(data["attempts"])))
        except Exception as e:  # zip, pickle or key errors of a damaged file
            raise InvalidDataset(f"{path}: unreadable shard ({e})") from None
        if units < 1:
            raise InvalidDataset(f"{path}: units must be >= 1")
        k += units


def write_shard(root, obj: str, k: int, grasps: GraspSet, taxonomy, attempts: int, attempts_per_taxonomy, meta: dict, units: int = 1) -> pathlib.Path:
    """Write the shard of object ``obj`` that starts at unit ``k`` (and spans ``units``), atomically."""
    arrays = {name: np.asarray(getattr(grasps, name)) for name in _GRASP_KEYS}
    arrays["status"] = np.asarray(grasps.status, dtype=str)
    arrays.update(
        taxonomy=np.asarray(taxonomy, dtype=np.int16),
        attempts=np.array(int(attempts)),
        units=np.array(int(units)),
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
        """First units of the shards of ``obj`` (the chain on disk)."""
        return [k for k, *_ in shard_chain(self.root, obj)]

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
        units = int(arrays["units"]) if "units" in arrays else 1
        return Shard(obj, k, grasps, taxonomy, int(arrays["attempts"]), arrays["attempts_per_taxonomy"].astype(int), json.loads(str(arrays["meta"])), units)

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


def pack_dataset(root) -> dict:
    """Merge every object's shards into one shard per object (same grasps, same counts).

    Safe to interrupt: the packed shard replaces ``0000.npz`` atomically and spans all units, so
    the old shards fall off the chain before they are deleted. Returns {object: shards merged}.
    """
    ds = GraspDataset(root)
    merged = {}
    for obj in ds.objects:
        chain = shard_chain(ds.root, obj)
        if len(chain) > 1:
            shards = [ds.load_shard(obj, k) for k, *_ in chain]
            grasps = GraspSet.concatenate([s.grasps for s in shards], meta={})
            write_shard(
                ds.root, obj, 0, grasps,
                np.concatenate([s.taxonomy for s in shards]),
                sum(s.attempts for s in shards),
                np.sum([s.attempts_per_taxonomy for s in shards], axis=0),
                {"packed": [s.meta for s in shards]},
                units=sum(s.units for s in shards),
            )
            merged[obj] = len(chain)
        on_chain = {shard_path(ds.root, obj, k).name for k, *_ in shard_chain(ds.root, obj)}
        for path in (ds.root / "shards" / obj).glob("*.npz"):
            if path.name not in on_chain:
                path.unlink()
    return merged
