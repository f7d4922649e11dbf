"""Build optigrasp's object sets under assets/objects/ (run once; the output is committed).

Two sources:

- ``random_urdfs`` of pybullet's data (1000 procedurally generated blobs, zlib license). The
  meshes are read straight out of the pybullet wheel (a zip archive; pybullet is neither
  imported nor installed), scaled, and written as OBJ files with the license notice.
- procedural shapes written here: boxes, cylinders, spheres, ellipsoids, capsules, tori, and
  thin-walled bowls and mugs.

Every object is scaled so that its largest extent lies in [0.05, 0.20] m (what an Allegro hand
spans), centred on its bounding-box centre, and recorded in ``assets/objects/sets.json`` with
its source, scale and extent. Usage:

    python tools/build_object_sets.py [--wheel PATH_TO_PYBULLET_WHEEL]

Without ``--wheel`` the wheel is fetched with ``pip download pybullet==3.2.7 --no-deps``.
Booleans for the mugs need ``manifold3d`` (pip install manifold3d).
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import subprocess
import sys
import tempfile
import zipfile

import numpy as np
import trimesh

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "assets" / "objects"
PYBULLET = "pybullet==3.2.7"
# Blobs 000-499 feed the training set, 500-999 the validation set, in index order, skipping
# those that are not watertight.
URDF_SPLITS = {"train": (range(0, 500), 255), "validation": (range(500, 1000), 40)}
EXTENT_RANGE = (0.06, 0.16)  # target largest extent of the random_urdfs blobs, m


def fetch_wheel(tmp: pathlib.Path) -> pathlib.Path:
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q", "-d", str(tmp), PYBULLET], check=True)
    return next(tmp.glob("pybullet-*.whl"))


def finish(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh = mesh.copy()
    if not mesh.is_watertight:  # OBJ files split vertices at seams; booleans do not need this
        mesh.merge_vertices()
        trimesh.repair.fix_normals(mesh)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def revolve(profile) -> trimesh.Trimesh:
    return trimesh.creation.revolve(np.asarray(profile, dtype=float), sections=64)


def bowl(radius, depth_ratio, wall):
    """Thin-walled bowl: a spherical cap of the given rim radius, wall thickness ``wall``."""
    top = np.arccos(1 - depth_ratio)
    th = np.linspace(0, top, 20)
    R = radius / np.sin(top)
    outer = np.c_[R * np.sin(th), R * (1 - np.cos(th))]
    inner = np.c_[(R - wall) * np.sin(th[::-1]), R - (R - wall) * np.cos(th[::-1])]
    prof = np.vstack([outer, inner])
    prof[0, 0] = prof[-1, 0] = 0.0
    return revolve(prof)


def mug(radius, height, wall, handle_r, handle_t):
    cup = revolve([[0, 0], [radius, 0], [radius, height], [radius - wall, height], [radius - wall, wall], [0, wall]])
    handle = trimesh.creation.torus(major_radius=handle_r, minor_radius=handle_t, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([radius + 0.6 * handle_r, 0, height / 2])
    cavity = trimesh.creation.cylinder(radius=radius - wall, height=height, sections=64)
    cavity.apply_translation([0, 0, wall + height / 2])
    body = trimesh.boolean.union([cup, handle], engine="manifold")
    return trimesh.boolean.difference([body, cavity], engine="manifold")


def procedural(kind: str, rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict]:
    u = rng.uniform
    if kind == "box":
        p = dict(extents=[u(0.025, 0.08), u(0.04, 0.12), u(0.05, 0.18)])
        return trimesh.creation.box(extents=p["extents"]), p
    if kind == "cylinder":
        p = dict(radius=u(0.015, 0.045), height=u(0.05, 0.18))
        return trimesh.creation.cylinder(radius=p["radius"], height=p["height"], sections=64), p
    if kind == "sphere":
        p = dict(radius=u(0.028, 0.05))
        return trimesh.creation.icosphere(subdivisions=4, radius=p["radius"]), p
    if kind == "ellipsoid":
        p = dict(semi_axes=[u(0.02, 0.04), u(0.025, 0.06), u(0.03, 0.08)])
        m = trimesh.creation.icosphere(subdivisions=4)
        m.apply_scale(p["semi_axes"])
        return m, p
    if kind == "capsule":
        p = dict(radius=u(0.015, 0.035), length=u(0.03, 0.11))
        return trimesh.creation.capsule(height=p["length"], radius=p["radius"], count=[32, 32]), p
    if kind == "torus":
        p = dict(major_radius=u(0.03, 0.06), minor_radius=u(0.009, 0.02))
        return trimesh.creation.torus(major_sections=48, minor_sections=20, **p), p
    if kind == "bowl":
        p = dict(radius=u(0.05, 0.08), depth_ratio=u(0.35, 0.7), wall=u(0.003, 0.005))
        return bowl(**p), p
    if kind == "mug":
        p = dict(radius=u(0.03, 0.045), height=u(0.07, 0.11), wall=u(0.003, 0.005), handle_r=u(0.018, 0.028), handle_t=u(0.004, 0.007))
        return mug(**p), p
    raise ValueError(kind)


PROCEDURAL_COUNTS = {
    "train": {"box": 10, "cylinder": 10, "sphere": 5, "ellipsoid": 8, "capsule": 7, "torus": 6, "bowl": 8, "mug": 6},
    "validation": {"box": 4, "cylinder": 4, "sphere": 2, "ellipsoid": 3, "capsule": 3, "torus": 3, "bowl": 3, "mug": 3},
}


def write(mesh: trimesh.Trimesh, name: str) -> str:
    rel = f"meshes/{name}.obj"
    path = OUT / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    text = trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_color=False, include_texture=False, digits=6)
    path.write_text(text)
    return rel


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheel", type=pathlib.Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        wheel = args.wheel or fetch_wheel(pathlib.Path(tmp))
        zf = zipfile.ZipFile(wheel)
        license_text = zf.read(next(n for n in zf.namelist() if n.endswith(".dist-info/LICENSE.txt"))).decode()
        objects, sets = {}, {"train": [], "validation": []}
        scale_rng = np.random.default_rng(2026)
        for split, (ids, wanted) in URDF_SPLITS.items():
            for i in ids:
                if len(sets[split]) == wanted:
                    break
                raw = zf.read(f"pybullet_data/random_urdfs/{i:03d}/{i:03d}.obj")
                mesh = trimesh.load(io.BytesIO(raw), file_type="obj", force="mesh")
                target = scale_rng.uniform(*EXTENT_RANGE)
                if len(mesh.faces) == 0:
                    print(f"skip random_urdfs/{i:03d}: empty mesh", file=sys.stderr)
                    continue
                mesh = finish(mesh)
                if not mesh.is_watertight:
                    trimesh.repair.fill_holes(mesh)
                if not mesh.is_watertight or mesh.volume <= 0:
                    print(f"skip random_urdfs/{i:03d}: not watertight", file=sys.stderr)
                    continue
                scale = target / mesh.extents.max()
                mesh.apply_scale(scale)
                name = f"blob_{i:03d}"
                objects[name] = {
                    "file": write(mesh, name),
                    "source": f"pybullet_data/random_urdfs/{i:03d}/{i:03d}.obj ({PYBULLET})",
                    "scale": round(float(scale), 8),
                    "extent_m": round(float(mesh.extents.max()), 5),
                    "kind": "blob",
                }
                sets[split].append(name)
        for split, seed in (("train", 0), ("validation", 1)):
            rng = np.random.default_rng(seed)
            for kind, count in PROCEDURAL_COUNTS[split].items():
                for k in range(count):
                    mesh, params = procedural(kind, rng)
                    mesh = finish(mesh)
                    assert mesh.is_watertight, (kind, k)
                    scale = 1.0
                    if not 0.05 <= mesh.extents.max() <= 0.20:
                        scale = float(np.clip(mesh.extents.max(), 0.05, 0.20) / mesh.extents.max())
                        mesh.apply_scale(scale)
                    name = f"{kind}_{'t' if split == 'train' else 'v'}{k:02d}"
                    objects[name] = {
                        "file": write(mesh, name),
                        "source": f"procedural {kind} {json.dumps({k2: np.round(v, 5).tolist() for k2, v in params.items()})}",
                        "scale": scale,
                        "extent_m": round(float(mesh.extents.max()), 5),
                        "kind": kind,
                    }
                    sets[split].append(name)
    (OUT / "meshes" / "LICENSE-random_urdfs.txt").write_text(
        "The meshes blob_*.obj are pybullet_data/random_urdfs from the pybullet wheel "
        f"({PYBULLET}), rescaled. Their license:\n\n" + license_text
    )
    (OUT / "sets.json").write_text(json.dumps({"train": sets["train"], "validation": sets["validation"], "objects": objects}, indent=1) + "\n")
    print(f"train {len(sets['train'])}, validation {len(sets['validation'])} objects written to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
