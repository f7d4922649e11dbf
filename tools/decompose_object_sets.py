"""Precompute the convex pieces of every object in assets/objects/sets.json into
assets/objects/pieces/ (shipped, so that nobody runs coacd for the bundled objects).

Resumable: objects whose pieces exist are skipped; each file is written atomically.

    python tools/decompose_object_sets.py [--workers W]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def one(name: str) -> tuple[str, int, float]:
    from optigrasp.convex import SHIPPED_PIECES_DIR, CoacdConfig, decompose, mesh_key
    from optigrasp.geometry import load_mesh
    from optigrasp.objects import object_path

    mesh = load_mesh(object_path(name))
    if (SHIPPED_PIECES_DIR / f"{mesh_key(mesh, CoacdConfig())}.npz").is_file():
        return name, -1, 0.0
    t = time.perf_counter()
    try:
        pieces = decompose(mesh, write_to=SHIPPED_PIECES_DIR)
    except Exception as e:  # report and go on with the other objects
        print(f"{name}: FAILED {e}", file=sys.stderr, flush=True)
        return name, -2, time.perf_counter() - t
    return name, len(pieces), time.perf_counter() - t


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    sets = json.loads((ROOT / "assets/objects/sets.json").read_text())
    names = sets["validation"] + sets["train"]
    with cf.ProcessPoolExecutor(args.workers) as pool:
        for i, (name, n, dt) in enumerate(pool.map(one, names), 1):
            print(f"{i}/{len(names)} {name}: " + ("cached" if n == -1 else "failed" if n == -2 else f"{n} pieces in {dt:.1f} s"), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
