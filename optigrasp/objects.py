"""optigrasp's object sets (assets/objects/sets.json): training and validation objects by name.

``train``: 255 pybullet random_urdfs blobs and 60 procedural shapes; ``validation``: 40 other
blobs and 25 other procedural shapes (no object in both). Every object's largest extent is
5–20 cm. See tools/build_object_sets.py for how they were made.
"""

from __future__ import annotations

import difflib
import functools
import json
import pathlib

from optigrasp import assets
from optigrasp.errors import UnknownObject

__all__ = ["SET_NAMES", "object_sets", "object_names", "object_info", "object_path", "load_object", "resolve_object_names"]

SET_NAMES = ("train", "validation")


@functools.lru_cache(maxsize=1)
def object_sets() -> dict:
    """The parsed sets file: ``{"train": [...], "validation": [...], "objects": {name: info}}``."""
    return json.loads(assets.path("objects", "sets.json").read_text())


def object_names(set_name: str) -> list[str]:
    """Names of the objects of set ``train`` or ``validation``."""
    if set_name not in SET_NAMES:
        raise UnknownObject(f"unknown object set {set_name!r}; sets: {', '.join(SET_NAMES)}")
    return list(object_sets()[set_name])


def object_info(name: str) -> dict:
    """Source, scale, extent and file of one object; raises UnknownObject with close matches."""
    objects = object_sets()["objects"]
    if name not in objects:
        close = difflib.get_close_matches(name, list(objects), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else "; `optigrasp objects list` prints them"
        raise UnknownObject(f"unknown object {name!r}{hint}")
    return dict(objects[name])


def object_path(name: str) -> pathlib.Path:
    """Path of the mesh file of object ``name``."""
    return assets.path("objects", object_info(name)["file"])


def resolve_object_names(spec: str) -> list[str]:
    """Object names from a set name (``train``, ``validation``) or a comma-separated list of names."""
    if spec in SET_NAMES:
        return object_names(spec)
    names = [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise UnknownObject("no object given; use a set name (train, validation) or comma-separated object names")
    for n in names:
        object_info(n)
    return names


@functools.lru_cache(maxsize=64)
def load_object(name: str):
    """``ObjectGeometry`` of object ``name`` (convex pieces come precomputed with optigrasp)."""
    from optigrasp.geometry import ObjectGeometry

    return ObjectGeometry.from_mesh(object_path(name), name=name)
