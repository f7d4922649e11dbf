"""Resolving hand MJCF files through MuJoCo Menagerie and giving the hand a free root.

The hand's pose in optigrasp is the pose of its MJCF file's world frame (the frame in which the
MJCF places its top-level bodies). To give MuJoCo that pose, every top-level body of the hand is
wrapped in one body ``hand_root`` with a free joint. The wrapping edits the flattened MJCF that
``MjSpec.to_xml`` writes (attaching the spec to a parent spec would rename every element or warn),
so names, defaults and options stay those of the published model.
"""

from __future__ import annotations

import functools
import os
import pathlib
import xml.etree.ElementTree as ET

import mujoco

from optigrasp.errors import HandModelUnavailable

__all__ = ["ROOT_BODY", "ROOT_JOINT", "resolve_menagerie_xml", "hand_spec_with_free_root"]

ROOT_BODY = "hand_root"
ROOT_JOINT = "hand_root_free"


def resolve_menagerie_xml(robot: str, entry: str) -> pathlib.Path:
    """Path of the MJCF of Menagerie robot ``robot``, entry point ``entry``.

    Resolved through the ``mujoco-menagerie`` package: a local checkout when the environment
    variable ``MENAGERIE_ROOT`` is set, otherwise a download on first use (cached).
    """
    import mujoco_menagerie

    try:
        path = mujoco_menagerie.get(robot).xml(entry)
    except mujoco_menagerie.MenagerieError as e:
        root = os.environ.get("MENAGERIE_ROOT")
        where = f"MENAGERIE_ROOT={root}" if root else "the Menagerie download"
        raise HandModelUnavailable(
            f"cannot resolve Menagerie model {robot!r} ({entry}) from {where}: {e}. "
            "Connect to the internet for the first download, or set MENAGERIE_ROOT to a local "
            "mujoco_menagerie checkout that contains it."
        ) from e
    except OSError as e:  # network failures surface as URLError/OSError
        raise HandModelUnavailable(
            f"cannot download Menagerie model {robot!r}: {e}. Without internet, set "
            "MENAGERIE_ROOT to a local mujoco_menagerie checkout."
        ) from e
    if not path.is_file():
        raise HandModelUnavailable(f"Menagerie model file {path} does not exist")
    return path


def hand_spec_with_free_root(xml_path: pathlib.Path) -> mujoco.MjSpec:
    """The hand MJCF at ``xml_path`` with all top-level bodies under a free body ``hand_root``.

    The free joint's qpos is then the pose of the MJCF world frame: position, wxyz quaternion.
    """
    xml_path = pathlib.Path(xml_path)
    xml, dirs = _free_root_xml(str(xml_path), xml_path.stat().st_mtime_ns)
    spec = mujoco.MjSpec.from_string(xml)
    for setter, base in dirs:
        setattr(spec, setter, base)
    return spec


@functools.lru_cache(maxsize=8)
def _free_root_xml(xml_path: str, mtime_ns: int) -> tuple[str, tuple[tuple[str, str], ...]]:
    """The rewritten MJCF text of :func:`hand_spec_with_free_root` and its asset folders, made once
    per file and modification time (every judge's scene starts from it; the flattening and
    rewriting took half of a scene's set-up)."""
    xml_path = pathlib.Path(xml_path)
    flat = mujoco.MjSpec.from_file(str(xml_path)).to_xml()
    root = ET.fromstring(flat)
    worldbody = root.find("worldbody")
    children = list(worldbody)
    for child in children:
        worldbody.remove(child)
    hand_root = ET.SubElement(worldbody, "body", name=ROOT_BODY)
    ET.SubElement(hand_root, "freejoint", name=ROOT_JOINT)
    for child in children:
        if child.tag in ("light", "camera"):
            worldbody.append(child)  # scene furniture stays in the world
        else:
            hand_root.append(child)
    compiler = root.find("compiler")
    dirs = []
    for attr, setter in (("meshdir", "meshdir"), ("texturedir", "texturedir")):
        rel = compiler.get(attr) if compiler is not None else None
        base = xml_path.parent / rel if rel else xml_path.parent
        dirs.append((setter, str(base.resolve())))
    return ET.tostring(root, encoding="unicode"), tuple(dirs)
