"""Generate the bundled grasp dataset of a hand on the training objects, in sittings.

    python tools/generate_dataset.py --hand allegro --per-object 35 [--workers 2] [--wait]

Runs ``optigrasp datagen`` (the same function) on the training objects whose convex pieces are
shipped; with ``--wait`` it keeps going until every training object is done, picking up objects
as tools/decompose_object_sets.py finishes them. Resumable like datagen itself; wall time and
acceptance are appended to assets/datasets/<hand>/LOG.md after each sitting.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def ready_objects() -> list[str]:
    from optigrasp.convex import SHIPPED_PIECES_DIR, CoacdConfig, mesh_key
    from optigrasp.geometry import load_mesh
    from optigrasp.objects import object_names, object_path

    return [n for n in object_names("train") if (SHIPPED_PIECES_DIR / f"{mesh_key(load_mesh(object_path(n)), CoacdConfig())}.npz").is_file()]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--per-object", type=int, default=35)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wait", action="store_true")
    args = parser.parse_args()
    from optigrasp.evaluation.datagen import run_datagen
    from optigrasp.objects import object_names

    out = ROOT / "assets" / "datasets" / args.hand
    command = f"python tools/generate_dataset.py --hand {args.hand} --per-object {args.per_object} --seed {args.seed}"
    while True:
        names = ready_objects()
        t0 = time.time()
        info = run_datagen(args.hand, names, out, per_object=args.per_object, seed=args.seed, workers=args.workers, command=command)
        line = (
            f"- {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC: {len(names)} objects ready, "
            f"sitting {time.time() - t0:.0f} s with {args.workers} worker(s); dataset {info['grasps']} grasps on "
            f"{info['objects']} objects, {info['attempts']} attempts, acceptance {100 * info['acceptance_rate']:.1f} %\n"
        )
        with open(out / "LOG.md", "a") as f:
            f.write(line)
        print(line, end="", flush=True)
        if not args.wait or len(names) == len(object_names("train")):
            return 0
        time.sleep(30)


if __name__ == "__main__":
    sys.exit(main())
