"""``GraspSet``: K grasps of one hand, with their pregrasp and squeeze postures, and its file format.

File format (``.npz``, no pickle): ``hand`` str; ``joint_names`` (n,) str; ``wrist_pos`` (K, 3) m;
``wrist_quat`` (K, 4) wxyz; ``joints`` (K, n) rad; ``pregrasp_wrist_pos`` (K, 3);
``pregrasp_wrist_quat`` (K, 4); ``pregrasp_joints`` (K, n); ``squeeze_joints`` (K, n);
``score`` (K,); ``status`` (K,) str; ``meta`` a JSON string (versions, config, commit, ...).
The wrist pose is the pose of the hand MJCF's world frame in the object (cloud) frame.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile
import zipfile

import numpy as np

from optigrasp.errors import InvalidGraspFile

__all__ = ["GraspSet", "GRASP_FILE_KEYS", "atomic_write", "atomic_write_npz"]

GRASP_FILE_KEYS = (
    "hand",
    "joint_names",
    "wrist_pos",
    "wrist_quat",
    "joints",
    "pregrasp_wrist_pos",
    "pregrasp_wrist_quat",
    "pregrasp_joints",
    "squeeze_joints",
    "score",
    "status",
    "meta",
)

_FLOAT_FIELDS = {
    "wrist_pos": 3,
    "wrist_quat": 4,
    "joints": None,
    "pregrasp_wrist_pos": 3,
    "pregrasp_wrist_quat": 4,
    "pregrasp_joints": None,
    "squeeze_joints": None,
}


def atomic_write(path: str | os.PathLike, write) -> pathlib.Path:
    """Write ``path`` atomically: ``write(f)`` fills a temporary binary file in the same folder,
    which is then synced and renamed over ``path``. A reader never sees a half-written file,
    whatever moment the writer is killed at."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes files private; these are data files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> pathlib.Path:
    """Write ``arrays`` to ``path`` (.npz, compressed, no pickle) atomically (:func:`atomic_write`)."""
    path = pathlib.Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(path.suffix + ".npz")
    return atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def _shard_hand(path: pathlib.Path) -> dict:
    """``hand`` and ``joint_names`` of a dataset shard, from its dataset's index.json."""
    index = path.resolve().parents[2] / "index.json" if len(path.resolve().parents) > 2 else None
    if index is None or not index.is_file():
        raise InvalidGraspFile(f"{path}: a grasp dataset shard whose dataset index (DIR/index.json for DIR/shards/OBJECT/K.npz) is missing")
    try:
        info = json.loads(index.read_text())
        return {"hand": np.array(info["hand"]), "joint_names": np.array(info["joint_names"], dtype=str)}
    except (json.JSONDecodeError, KeyError) as e:
        raise InvalidGraspFile(f"{path}: its dataset index {index} is unreadable ({e})") from None


@dataclasses.dataclass(frozen=True)
class GraspSet:
    """K grasps of one hand. Arrays are read-only; build a new set to change one.

    Attributes:
        hand: hand name (``optigrasp.known_hands()``).
        joint_names: (n,) joint names in the hand model's order.
        wrist_pos: (K, 3) wrist position (hand MJCF world frame) in the object frame, m.
        wrist_quat: (K, 4) wrist orientation, unit wxyz.
        joints: (K, n) grasp joint angles, rad.
        pregrasp_wrist_pos, pregrasp_wrist_quat, pregrasp_joints: the pregrasp posture.
        squeeze_joints: (K, n) squeeze joint targets (closed further than the grasp).
        score: (K,) higher is better (meaning depends on the producer; see ``meta``).
        status: (K,) a short status word per grasp (e.g. ``ok``, ``penetration``).
        meta: JSON-serializable dict: versions, config, commit, producer.
    """

    hand: str
    joint_names: tuple[str, ...]
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    joints: np.ndarray
    pregrasp_wrist_pos: np.ndarray
    pregrasp_wrist_quat: np.ndarray
    pregrasp_joints: np.ndarray
    squeeze_joints: np.ndarray
    score: np.ndarray
    status: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        n = len(self.joint_names)
        object.__setattr__(self, "joint_names", tuple(str(j) for j in self.joint_names))
        k = None
        for name, width in _FLOAT_FIELDS.items():
            arr = np.array(getattr(self, name), dtype=np.float64)
            want = n if width is None else width
            if arr.ndim != 2 or arr.shape[1] != want or (k is not None and arr.shape[0] != k):
                raise InvalidGraspFile(
                    f"{name} must have shape (K, {want}) with the same K as the other fields; got {arr.shape}"
                )
            if not np.isfinite(arr).all():
                raise InvalidGraspFile(f"{name} contains NaN or inf")
            k = arr.shape[0]
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("wrist_quat", "pregrasp_wrist_quat"):
            norms = np.linalg.norm(getattr(self, name), axis=1)
            if np.any(np.abs(norms - 1) > 1e-6):
                raise InvalidGraspFile(f"{name} must hold unit quaternions (wxyz); norms range {norms.min():.6g}..{norms.max():.6g}")
        score = np.array(self.score, dtype=np.float64).reshape(-1)
        status = np.array(self.status, dtype=str).reshape(-1)
        if score.shape != (k,) or status.shape != (k,):
            raise InvalidGraspFile(f"score and status must have shape ({k},); got {score.shape}, {status.shape}")
        for name, arr in (("score", score), ("status", status)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        try:
            json.dumps(self.meta)
        except TypeError as e:
            raise InvalidGraspFile(f"meta must be JSON-serializable: {e}") from None

    def __len__(self) -> int:
        return self.wrist_pos.shape[0]

    @classmethod
    def from_grasps(cls, hand, wrist_pos, wrist_quat, joints, score=None, status=None, meta=None) -> "GraspSet":
        """A set whose pregrasp and squeeze postures follow the rules of ``hand`` (a HandModel)."""
        wrist_pos = np.atleast_2d(np.asarray(wrist_pos, dtype=float))
        wrist_quat = np.atleast_2d(np.asarray(wrist_quat, dtype=float))
        joints = np.atleast_2d(np.asarray(joints, dtype=float))
        pre_pos, pre_quat, pre_joints = hand.pregrasps(wrist_pos, wrist_quat, joints)
        k = len(wrist_pos)
        return cls(
            hand=hand.name,
            joint_names=hand.joint_names,
            wrist_pos=wrist_pos,
            wrist_quat=wrist_quat / np.linalg.norm(wrist_quat, axis=1, keepdims=True),
            joints=joints,
            pregrasp_wrist_pos=pre_pos.reshape(k, 3),
            pregrasp_wrist_quat=pre_quat.reshape(k, 4),
            pregrasp_joints=pre_joints.reshape(k, hand.n_joints),
            squeeze_joints=hand.squeeze_joints(joints).reshape(k, hand.n_joints),
            score=np.zeros(k) if score is None else score,
            status=np.full(k, "ok") if status is None else status,
            meta=dict(meta or {}),
        )

    def subset(self, index) -> "GraspSet":
        """The grasps at ``index`` (an int array, a slice or a boolean mask), same hand and meta."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name in (*_FLOAT_FIELDS, "score", "status"):
            fields[name] = np.atleast_1d(fields[name][index]).reshape((-1,) + fields[name].shape[1:])
        return GraspSet(**fields)

    def transformed(self, T) -> "GraspSet":
        """The same grasps with the object (cloud) frame moved by ``T`` (4×4 rigid): wrist poses
        of grasp and pregrasp become ``T · pose``; joints unchanged."""
        from optigrasp.rotations import matrix_to_quat, quat_to_matrix

        T = np.asarray(T, dtype=float)
        R, c = T[:3, :3], T[:3, 3]
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for pos, quat in (("wrist_pos", "wrist_quat"), ("pregrasp_wrist_pos", "pregrasp_wrist_quat")):
            fields[pos] = fields[pos] @ R.T + c
            fields[quat] = matrix_to_quat(R @ quat_to_matrix(fields[quat])).reshape(-1, 4)
        return GraspSet(**fields)

    @classmethod
    def concatenate(cls, sets: list["GraspSet"], meta: dict | None = None) -> "GraspSet":
        """One set of the grasps of ``sets`` (same hand and joints), in order, with ``meta``
        (default: empty; the parts' own metas describe the parts, not the whole)."""
        if not sets:
            raise InvalidGraspFile("cannot concatenate an empty list of grasp sets")
        first = sets[0]
        for s in sets[1:]:
            if s.hand != first.hand or s.joint_names != first.joint_names:
                raise InvalidGraspFile("grasp sets of different hands cannot be concatenated")
        fields = {name: np.concatenate([getattr(s, name) for s in sets]) for name in (*_FLOAT_FIELDS, "score", "status")}
        return cls(hand=first.hand, joint_names=first.joint_names, meta=dict(meta or {}), **fields)

    def save(self, path: str | os.PathLike) -> pathlib.Path:
        """Write the set to ``path`` (.npz, no pickle), atomically. Returns the path written."""
        arrays = {name: getattr(self, name) for name in _FLOAT_FIELDS}
        arrays.update(
            hand=np.array(self.hand),
            joint_names=np.array(self.joint_names, dtype=str),
            score=self.score,
            status=np.array(self.status, dtype=str),
            meta=np.array(json.dumps(self.meta, sort_keys=True)),
        )
        return atomic_write_npz(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "GraspSet":
        """Read a grasp file written by :meth:`save`.

        Raises:
            InvalidGraspFile: the file is missing, not an npz, holds pickled objects, lacks keys
                or has arrays of the wrong shape; the message names the problem.
        """
        path = pathlib.Path(path)
        if not path.is_file():
            raise InvalidGraspFile(f"{path}: no such grasp file")
        if not zipfile.is_zipfile(path):
            raise InvalidGraspFile(f"{path}: not a readable .npz file (not a zip archive)")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in GRASP_FILE_KEYS if k not in data.files and k != "meta"]
                shard_keys = {}
                if set(missing) <= {"hand", "joint_names"} and "taxonomy" in data.files:
                    # a shard of a grasp dataset (DIR/shards/OBJECT/K.npz): hand and joints are in DIR/index.json
                    shard_keys = _shard_hand(path)
                    missing = [k for k in missing if k not in shard_keys]
                if missing:
                    raise InvalidGraspFile(f"{path}: missing keys {missing} (a grasp file needs {list(GRASP_FILE_KEYS)})")
                arrays = {k: data[k] for k in GRASP_FILE_KEYS if k in data.files}
                arrays.update(shard_keys)
                arrays.setdefault("meta", np.array("{}"))  # meta is optional: files from elsewhere lack it
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise InvalidGraspFile(f"{path}: not a readable .npz file ({e})") from None
        except ValueError as e:  # object arrays need pickle, which is refused
            raise InvalidGraspFile(f"{path}: {e}") from None
        try:
            meta = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as e:
            raise InvalidGraspFile(f"{path}: meta is not valid JSON ({e})") from None
        if arrays["hand"].ndim != 0 or arrays["joint_names"].ndim != 1:
            raise InvalidGraspFile(f"{path}: hand must be a string and joint_names a (n,) string array")
        try:
            return cls(
                hand=str(arrays["hand"]),
                joint_names=tuple(arrays["joint_names"].tolist()),
                meta=meta,
                **{k: arrays[k] for k in (*_FLOAT_FIELDS, "score", "status")},
            )
        except InvalidGraspFile as e:
            raise InvalidGraspFile(f"{path}: {e}") from None
