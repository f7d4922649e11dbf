"""What a second worker buys on this machine: the same work with one process and with two.

    python benchmarks/bench_workers.py [--object blob_504] [--grasps 8] [--repeats 2]

Three measurements, each with ``workers=1`` and ``workers=2``:

- a pure Python loop run twice, one after the other and in a fork pool of two (the machine's
  own parallel speed-up, with nothing of the project in it);
- ``refine`` of ``--grasps`` CVAE samples of ``--object`` (wall time, and the sum of the solves'
  own times: it grows when the two solves slow each other down);
- ``verdicts`` of the refined grasps (the planner's verification:
  ``PlanConfig.verification_judge_config()``).

The planner's time per grasp with ``workers=2`` cannot fall below what the first line allows.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import multiprocessing
import sys
import time

import numpy as np


def burn(n: int) -> float:
    t = time.perf_counter()
    x = 0.0
    for i in range(n):
        x += (i * 0.5) ** 0.5
    return time.perf_counter() - t


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--object", default="blob_504")
    parser.add_argument("--grasps", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--loop", type=int, default=6_000_000, help="iterations of the pure Python loop")
    args = parser.parse_args()

    t = time.perf_counter()
    burn(args.loop)
    burn(args.loop)
    serial = time.perf_counter() - t
    t = time.perf_counter()
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pool.map(burn, [args.loop, args.loop])
    pooled = time.perf_counter() - t
    print(f"python loop twice: {serial:.2f} s serial, {pooled:.2f} s in a pool of two ({serial / pooled:.2f}x)")

    import trimesh

    from optigrasp import load_hand
    from optigrasp.evaluation.judge import verdicts
    from optigrasp.objects import load_object, object_path
    from optigrasp.planner import PlanConfig
    from optigrasp.prior.sampler import shipped_prior
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import refine

    hand = load_hand("allegro")
    obj = load_object(args.object)
    points, _ = trimesh.sample.sample_surface(trimesh.load(object_path(args.object), force="mesh"), 2048, seed=0)
    grasps = shipped_prior(hand).sample(points, args.grasps, seed=0)
    config = RefineConfig.for_hand(hand)
    judge_config = PlanConfig().verification_judge_config()
    refine(hand, obj, grasps.subset(np.arange(1)), config)  # builds and compiles the NLP once
    for _ in range(args.repeats):
        for workers in (1, 2):
            t = time.perf_counter()
            res = refine(hand, obj, grasps, config, workers=workers)
            refine_s = time.perf_counter() - t
            t = time.perf_counter()
            verdicts(hand, obj, res.grasps, judge_config, workers=workers)
            verify_s = time.perf_counter() - t
            print(f"workers {workers}: refine {len(grasps)} grasps {refine_s:.2f} s (solves' own times summed {res.seconds.sum():.2f} s), "
                  f"verify {verify_s:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
