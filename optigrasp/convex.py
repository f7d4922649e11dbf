"""Convex decomposition of object meshes (coacd), cached on disk under a content hash.

coacd takes 3–115 s per object on one core, so it never runs on a hot path: pieces are looked
up first among those shipped with optigrasp (``assets/objects/pieces``), then in the user cache
(``$OPTIGRASP_CACHE_DIR/convex``, default ``~/.cache/optigrasp/convex``), and computed only on
a miss, then stored. A cache file is an ``.npz`` of the pieces' hull vertices, written
atomically. A mesh that is already convex (volume within 0.1 % of its hull's) is one piece.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import pathlib

import numpy as np
import trimesh

from optigrasp import assets
from optigrasp.errors import InvalidConfig, InvalidMesh
from optigrasp.grasps import atomic_write_npz

__all__ = ["CoacdConfig", "decompose", "mesh_key", "cache_dirs", "user_cache_dir", "SHIPPED_PIECES_DIR"]

log = logging.getLogger(__name__)
SHIPPED_PIECES_DIR = assets.path("objects", "pieces")


@dataclasses.dataclass(frozen=True)
class CoacdConfig:
    """Settings of coacd's approximate convex decomposition: coacd's own defaults, which DexGraspBench
    uses, so that both judges collide the same pieces.

    Attributes:
        threshold: concavity threshold (dimensionless, of the normalized mesh); lower = more pieces.
        preprocess_resolution: voxel resolution of coacd's manifold preprocessing.
        mcts_iterations, mcts_max_depth, mcts_nodes: coacd's cut search budget.
        max_convex_hull: upper bound on the number of pieces (-1: none).
        seed: coacd's random seed (deterministic output).
    """

    threshold: float = 0.05
    preprocess_resolution: int = 50
    mcts_iterations: int = 150
    mcts_max_depth: int = 3
    mcts_nodes: int = 20
    max_convex_hull: int = -1
    seed: int = 0

    def __post_init__(self):
        if not 0.01 <= self.threshold <= 1.0:
            raise InvalidConfig(f"coacd threshold must be in [0.01, 1]; got {self.threshold}")


def mesh_key(mesh: trimesh.Trimesh, config: CoacdConfig) -> str:
    """Content hash of a mesh and the decomposition settings (hex, 24 characters)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.round(mesh.vertices, 9), dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(dataclasses.asdict(config), sort_keys=True).encode())
    return h.hexdigest()[:24]


def user_cache_dir(kind: str) -> pathlib.Path:
    """``$OPTIGRASP_CACHE_DIR/<kind>``, default ``~/.cache/optigrasp/<kind>``: where optigrasp
    keeps what it computes once per machine (convex pieces, compiled refinement problems)."""
    return pathlib.Path(os.environ.get("OPTIGRASP_CACHE_DIR", pathlib.Path.home() / ".cache" / "optigrasp")) / kind


def cache_dirs() -> list[pathlib.Path]:
    """Where pieces are looked up, in order; the last one is where new ones are written."""
    return [SHIPPED_PIECES_DIR, user_cache_dir("convex")]


def _load(path: pathlib.Path) -> list[np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        vertices, counts = data["vertices"].astype(np.float64), data["counts"]
    return np.split(vertices, np.cumsum(counts)[:-1])


def _save(path: pathlib.Path, pieces: list[np.ndarray]) -> None:
    # float32 keeps 0.1 m coordinates to ~1e-8 m and halves the files
    atomic_write_npz(path, {"vertices": np.concatenate(pieces).astype(np.float32), "counts": np.array([len(p) for p in pieces])})


def _is_convex(mesh: trimesh.Trimesh) -> bool:
    return abs(mesh.convex_hull.volume - mesh.volume) <= 1e-3 * mesh.convex_hull.volume


def _coacd(vertices: np.ndarray, faces: np.ndarray, config: CoacdConfig, seed: int, resolution: int, preprocess: str) -> list[np.ndarray]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(vertices, faces),
        threshold=config.threshold,
        preprocess_resolution=resolution,
        preprocess_mode=preprocess,
        mcts_iterations=config.mcts_iterations,
        mcts_max_depth=config.mcts_max_depth,
        mcts_nodes=config.mcts_nodes,
        max_convex_hull=config.max_convex_hull,
        seed=seed,
    )
    return [np.asarray(trimesh.Trimesh(v, f).convex_hull.vertices, dtype=float) for v, f in parts if len(v) >= 4]


def _coacd_guarded(vertices: np.ndarray, faces: np.ndarray, config: CoacdConfig) -> list[np.ndarray]:
    """coacd in a child process: coacd aborts the process on some meshes ("unexpected code path
    was hit"); then it is retried with the next seed, a finer preprocessing resolution, and
    without preprocessing, before giving up. The child is a fresh interpreter (``python -m
    optigrasp.convex IN OUT``), neither forked nor spawned by multiprocessing: coacd's OpenMP
    threads hang in a child forked from a process whose OpenMP pool has run (torch's, once a
    network has), and multiprocessing's spawn would re-import the caller's main module."""
    import subprocess
    import sys
    import tempfile

    res = config.preprocess_resolution
    # the last try skips coacd's manifold preprocessing, which is where the aborts come from;
    # the mesh is watertight already (ObjectGeometry.from_mesh checks it)
    tries = ((config.seed, res, "auto"), (config.seed + 1, res, "auto"), (config.seed, res + 10, "auto"), (config.seed, res, "off"))
    with tempfile.TemporaryDirectory(prefix="optigrasp-coacd-") as tmp:
        job, out = pathlib.Path(tmp) / "job.npz", pathlib.Path(tmp) / "pieces.npz"
        for seed, resolution, preprocess in tries:
            settings = {"config": dataclasses.asdict(config), "seed": seed, "resolution": resolution, "preprocess": preprocess}
            np.savez(job, vertices=vertices, faces=faces, settings=np.array(json.dumps(settings)))
            done = subprocess.run([sys.executable, "-m", "optigrasp.convex", str(job), str(out)], capture_output=True, text=True)
            if done.returncode == 0 and out.is_file():
                return _load(out)
            log.warning("coacd crashed (seed %d, resolution %d, preprocess %s): %s; retrying", seed, resolution, preprocess,
                        (done.stderr.strip().splitlines() or ["no message"])[-1])
    raise InvalidMesh(f"coacd failed on this mesh {len(tries)} times (seeds and resolutions varied); simplify or repair the mesh")


def _run_job(job: pathlib.Path, out: pathlib.Path) -> None:
    """The child's side of :func:`_coacd_guarded`: read the mesh and settings, write the pieces."""
    with np.load(job, allow_pickle=False) as data:
        vertices, faces, settings = data["vertices"], data["faces"], json.loads(str(data["settings"]))
    pieces = _coacd(vertices, faces, CoacdConfig(**settings["config"]), settings["seed"], settings["resolution"], settings["preprocess"])
    # float64 here: the parent stores them as float32 like every other piece file
    np.savez(out, vertices=np.concatenate(pieces), counts=np.array([len(p) for p in pieces]))


def decompose(mesh: trimesh.Trimesh, config: CoacdConfig | None = None, write_to: pathlib.Path | None = None) -> list[np.ndarray]:
    """Convex pieces of a watertight mesh, as a list of (m_i, 3) hull vertex arrays.

    Looked up in :func:`cache_dirs`, computed with coacd on a miss and stored in the user cache
    (or in ``write_to``).
    """
    config = config or CoacdConfig()
    key = mesh_key(mesh, config)
    dirs = cache_dirs()
    for d in dirs:
        path = d / f"{key}.npz"
        if path.is_file():
            pieces = _load(path)
            if write_to is not None and not (write_to / path.name).is_file():
                _save(write_to / path.name, pieces)  # asked for a copy where it is wanted
            return pieces
    if _is_convex(mesh):
        pieces = [np.asarray(mesh.convex_hull.vertices, dtype=float)]
    else:
        log.info("coacd on a %d-face mesh (cache miss %s)", len(mesh.faces), key)
        pieces = _coacd_guarded(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=int), config)
    target = (write_to or dirs[-1]) / f"{key}.npz"
    _save(target, pieces)
    # read back: the same pieces, bit for bit, whether computed now or found by a later lookup
    # (the file keeps float32), so that results do not depend on the cache's state
    return _load(target)


if __name__ == "__main__":
    import sys

    _run_job(pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]))
