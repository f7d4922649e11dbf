"""Judge benchmark: seconds per judged grasp on one core, the share spent in simulation vs
metrics, and agreement with DexGraspBench's verdicts on the reference grasps.

    python benchmarks/bench_judge.py [--cases DIR] [--json]

DIR defaults to tests/data/judge-cases (DexGraspBench reference grasps shipped with the tests).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cases", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parents[1] / "tests" / "data" / "judge-cases")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from optigrasp import GraspSet, load_hand
    from optigrasp.evaluation.judge import Judge, JudgeConfig
    from optigrasp.geometry import ObjectGeometry
    from optigrasp.provenance import provenance

    reference = json.loads((args.cases / "dexgraspbench_reference.json").read_text())
    hand = load_hand("allegro")
    rows = {}
    for case, mesh in (("allegro_sphere", "sphere6cm.obj"), ("allegro_cyl", "cyl6x12.obj")):
        grasps = GraspSet.load(args.cases / f"{case}.npz")
        obj = ObjectGeometry.from_mesh(args.cases / mesh)
        for setting in ("fc", "seed"):
            judge = Judge(hand, obj, JudgeConfig(setting=setting))
            t = time.perf_counter()
            r = judge(grasps)
            wall = time.perf_counter() - t
            row = {
                "grasps": len(grasps),
                "seconds_per_grasp": wall / len(grasps),
                "simulation_share": float(r.seconds_simulation.sum() / (r.seconds_simulation.sum() + r.seconds_metrics.sum())),
                "success_rate": r.success_rate,
            }
            if setting == "fc":
                want = np.array(reference[case]["dexgraspbench_success"])
                row["agreement_with_dexgraspbench"] = float(np.mean(r.success == want))
                row["dexgraspbench_rate"] = reference[case]["rate"]
            rows[f"{case}/{setting}"] = row
    if args.json:
        print(json.dumps({"cases": rows, "provenance": provenance()}))
        return 0
    print("judge, one core:")
    for name, row in rows.items():
        extra = f"; agrees with DexGraspBench on {100 * row['agreement_with_dexgraspbench']:.0f} % (its rate {100 * row['dexgraspbench_rate']:.1f} %)" if "agreement_with_dexgraspbench" in row else ""
        print(
            f"  {name:22s} {row['seconds_per_grasp']:.3f} s/grasp, {100 * row['simulation_share']:.0f} % simulation, "
            f"success {100 * row['success_rate']:.1f} %{extra}"
        )
    print(f"commit {provenance()['commit']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
