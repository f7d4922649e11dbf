"""Grasp files: exact round trip, and a specific error for every kind of bad file."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from optigrasp import GraspSet, InvalidGraspFile
from optigrasp.rotations import random_quat


@pytest.fixture
def grasps(allegro, rng):
    k = 7
    th = rng.uniform(allegro.joint_lower, allegro.joint_upper, size=(k, allegro.n_joints))
    return GraspSet.from_grasps(
        allegro,
        rng.normal(scale=0.05, size=(k, 3)),
        random_quat(rng, k),
        th,
        score=rng.uniform(size=k),
        status=np.array(["ok", "penetration", "ok", "ok", "no_contact", "ok", "ok"]),
        meta={"producer": "test", "config": {"threshold_m": 0.02}},
    )


def test_round_trip_is_exact(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    back = GraspSet.load(path)
    assert back.hand == grasps.hand and back.joint_names == grasps.joint_names and back.meta == grasps.meta
    for name in ("wrist_pos", "wrist_quat", "joints", "pregrasp_wrist_pos", "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints", "score", "status"):
        np.testing.assert_array_equal(getattr(back, name), getattr(grasps, name))
    with np.load(path, allow_pickle=False) as data:
        assert set(data.files) == {
            "hand", "joint_names", "wrist_pos", "wrist_quat", "joints", "pregrasp_wrist_pos",
            "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints", "score", "status", "meta",
        }
        assert json.loads(str(data["meta"]))["producer"] == "test"


def test_arrays_are_read_only(grasps):
    with pytest.raises(ValueError):
        grasps.joints[0, 0] = 1.0


def test_subset_and_concatenate(grasps):
    a, b = grasps.subset(slice(0, 3)), grasps.subset(np.array([5, 6]))
    both = GraspSet.concatenate([a, b])
    assert len(both) == 5
    np.testing.assert_array_equal(both.joints, grasps.joints[[0, 1, 2, 5, 6]])
    assert both.meta == {} and a.meta == grasps.meta  # the parts' meta is not the whole's
    assert GraspSet.concatenate([a, b], meta={"producer": "merge"}).meta == {"producer": "merge"}


def _rewrite(path, out, drop=None, replace=None):
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k != drop}
    arrays.update(replace or {})
    np.savez(out, **arrays)
    return out


def test_missing_key_is_named(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", drop="squeeze_joints")
    with pytest.raises(InvalidGraspFile, match="squeeze_joints"):
        GraspSet.load(bad)


def test_wrong_shape_is_named(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", replace={"wrist_quat": np.ones((7, 3))})
    with pytest.raises(InvalidGraspFile, match="wrist_quat"):
        GraspSet.load(bad)
    bad = _rewrite(path, tmp_path / "bad2.npz", replace={"score": np.ones(6)})
    with pytest.raises(InvalidGraspFile, match="score"):
        GraspSet.load(bad)


def test_non_unit_quaternion_is_refused(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", replace={"wrist_quat": 2 * grasps.wrist_quat})
    with pytest.raises(InvalidGraspFile, match="unit quaternions"):
        GraspSet.load(bad)


def test_pickled_content_is_refused(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", replace={"meta": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(InvalidGraspFile, match="pickle"):
        GraspSet.load(bad)


def test_not_an_npz(tmp_path):
    (tmp_path / "x.npz").write_text("not a zip")
    with pytest.raises(InvalidGraspFile, match="readable"):
        GraspSet.load(tmp_path / "x.npz")
    with pytest.raises(InvalidGraspFile, match="no such"):
        GraspSet.load(tmp_path / "missing.npz")


def test_bad_meta_json(grasps, tmp_path):
    path = grasps.save(tmp_path / "g.npz")
    bad = _rewrite(path, tmp_path / "bad.npz", replace={"meta": np.array("{oops")})
    with pytest.raises(InvalidGraspFile, match="JSON"):
        GraspSet.load(bad)


def test_save_is_atomic(grasps, tmp_path, monkeypatch):
    """A writer killed mid-save leaves the previous file intact and no partial file behind."""
    path = grasps.save(tmp_path / "g.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        grasps.subset(slice(0, 2)).save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["g.npz"]
    assert zipfile.is_zipfile(path)
