"""The object sets: sizes, disjointness, files, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from optigrasp.errors import UnknownObject
from optigrasp.geometry import load_mesh
from optigrasp.objects import object_info, object_names, object_path, object_sets, resolve_object_names


def test_sets_are_large_disjoint_and_sized():
    train, val = object_names("train"), object_names("validation")
    assert len(train) >= 300 and len(val) >= 60
    assert not set(train) & set(val)
    kinds = {object_info(n)["kind"] for n in train + val}
    assert {"blob", "box", "cylinder", "sphere", "ellipsoid", "capsule", "torus", "bowl", "mug"} <= kinds
    for name in train + val:
        info = object_info(name)
        assert 0.05 <= info["extent_m"] <= 0.20, name
        assert object_path(name).is_file()


@pytest.mark.parametrize("name", ["blob_000", "mug_v00", "bowl_t00", "torus_v01"])
def test_meshes_are_watertight_at_their_recorded_size(name):
    mesh = load_mesh(object_path(name))
    assert mesh.is_watertight
    assert mesh.extents.max() == pytest.approx(object_info(name)["extent_m"], abs=1e-4)


def test_license_ships_with_the_blobs():
    text = (object_path("blob_000").parent / "LICENSE-random_urdfs.txt").read_text()
    assert "zlib" in text


def test_unknown_object_suggests_names():
    with pytest.raises(UnknownObject, match="mug_v00"):
        object_info("mug_v0")
    with pytest.raises(UnknownObject, match="sets: train, validation"):
        object_names("test")


def test_resolve_object_names():
    assert resolve_object_names("validation") == object_names("validation")
    assert resolve_object_names("mug_v00, box_t01") == ["mug_v00", "box_t01"]


def test_cli_lists_and_prints_paths():
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "objects", "list", "--json"], capture_output=True, text=True)
    assert r.returncode == 0
    assert json.loads(r.stdout) == {"train": object_sets()["train"], "validation": object_sets()["validation"]}
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "objects", "path", "mug_v00"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == str(object_path("mug_v00"))
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "objects", "path", "nope"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
