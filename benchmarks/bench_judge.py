"""Judge benchmark: seconds per judged grasp on one core, the share spent in simulation vs
metrics, and agreement with DexGraspBench's verdicts on the reference grasps and on the
calibration set.

    python benchmarks/bench_judge.py [--cases DIR] [--no-calibration] [--workers 2] [--json]

DIR defaults to tests/data/judge-cases (DexGraspBench reference grasps shipped with the tests).
Its ``calibration/`` folder holds 240 harder Allegro grasps on 8 validation objects (coarse,
refined, and refined then nudged) with DexGraspBench's verdicts (its README says how they were
made): agreement overall, by kind and per object, the confusion, and each disagreement split
into *near the threshold* (the judge that failed the grasp saw < 20° and < 65 mm) and *gross*.
On the calibration grasps also the planner's settled verification (``--settle MM,DEG[,CHUNKS]``, the
default ``PlanConfig.verify_settle_m`` / ``_deg``, in its ``verify_chunk_steps``): its verdicts against the protocol's (the
judge's above) and the simulation seconds of both.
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
    parser.add_argument("--no-calibration", action="store_true", help="skip the 240 calibration grasps")
    parser.add_argument("--workers", type=int, default=1, help="processes for the calibration grasps")
    parser.add_argument("--settle", default=None, help="MM,DEG[,CHUNKS] of the settled verification compared on the calibration grasps (default: PlanConfig's)")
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
    from optigrasp import PlanConfig

    if args.settle:
        values = args.settle.split(",")
        if len(values) not in (2, 3):
            parser.error("--settle takes MM,DEG or MM,DEG,CHUNKS")
        extra = {"verify_settle_chunks": int(values[2])} if len(values) == 3 else {}
        settle = PlanConfig(verify_settle_m=1e-3 * float(values[0]), verify_settle_deg=float(values[1]), **extra)
    else:
        settle = PlanConfig()
    calibration = None if args.no_calibration else calibration_agreement(args.cases / "calibration", hand, args.workers, settle)
    if args.json:
        print(json.dumps({"cases": rows, "calibration": calibration, "provenance": provenance()}))
        return 0
    print("judge, one core:")
    for name, row in rows.items():
        extra = f"; agrees with DexGraspBench on {100 * row['agreement_with_dexgraspbench']:.0f} % (its rate {100 * row['dexgraspbench_rate']:.1f} %)" if "agreement_with_dexgraspbench" in row else ""
        print(
            f"  {name:22s} {row['seconds_per_grasp']:.3f} s/grasp, {100 * row['simulation_share']:.0f} % simulation, "
            f"success {100 * row['success_rate']:.1f} %{extra}"
        )
    if calibration is not None:
        c = calibration
        print(f"calibration ({c['grasps']} grasps, {len(c['per_object'])} objects): agreement {100 * c['agreement']:.1f} %, "
              f"DexGraspBench success / project failure {c['dgb_success_project_fail']}, the other way {c['dgb_fail_project_success']}; "
              f"disagreements near the threshold {c['near_threshold']}, gross {c['gross']}")
        print("  by kind: " + ", ".join(f"{k} {100 * v:.1f} %" for k, v in c["by_kind"].items()))
        print("  per object: " + ", ".join(f"{k} {100 * v:.0f} %" for k, v in c["per_object"].items()))
        st = c["settled"]
        print(f"  settled verification ({1e3 * st['settle_m']:.2f} mm, {st['settle_deg']:.2f} deg per chunk of {st['chunk_steps']} steps, {st['settle_chunks']} such chunks in a row): the protocol's verdict on {100 * st['agreement_with_protocol']:.1f} % "
              f"(held there only {st['settled_only']}, the other way {st['protocol_only']}), {st['seconds']:.1f} s against the protocol's {st['protocol_seconds']:.1f} s")
    print(f"commit {provenance()['commit']}")
    return 0


def calibration_agreement(folder: pathlib.Path, hand, workers: int, settle) -> dict:
    """Agreement with DexGraspBench on the calibration grasps; ``settle``: the PlanConfig whose
    settled pushes (``settled_judge_config``) are compared with the protocol's."""
    from optigrasp import GraspSet
    from optigrasp.evaluation.judge import judge
    from optigrasp.evaluation.judge import verdicts as replay
    from optigrasp.objects import load_object

    verdicts = json.loads((folder / "verdicts.json").read_text())
    agree, kinds, near, gross, dgb_only, project_only, per_object, n = [], [], 0, 0, 0, 0, {}, 0
    protocol, settled, seconds = [], [], {"protocol": 0.0, "settled": 0.0}  # the judge's own verdicts are the protocol's
    settled_config = settle.settled_judge_config()
    for name, entry in verdicts["objects"].items():
        grasps = GraspSet.load(folder / entry["grasps"])
        obj = load_object(name)
        r = judge(hand, obj, grasps, workers=workers)
        want = np.array(entry["success"], dtype=bool)
        same = r.success == want
        agree.extend(same.tolist())
        kinds.extend(entry["kind"])
        per_object[name] = float(same.mean())
        protocol.extend(r.success.tolist())
        seconds["protocol"] += float(r.seconds_simulation.sum())
        t = time.perf_counter()
        settled.extend(replay(hand, obj, grasps, settled_config)[0].tolist())
        seconds["settled"] += time.perf_counter() - t
        for i in np.flatnonzero(~same):
            if want[i]:
                dgb_only += 1
                mm, deg = 1e3 * r.object_translation_m[i], r.object_rotation_deg[i]
            else:
                project_only += 1
                mm, deg = entry["object_translation_mm"][i], entry["object_rotation_deg"][i]
            if np.isfinite(mm) and np.isfinite(deg) and mm < 65 and deg < 20:
                near += 1
            else:
                gross += 1
        n += len(grasps)
    agree, kinds = np.array(agree), np.array(kinds)
    return {
        "grasps": n, "agreement": float(agree.mean()),
        "by_kind": {k: float(agree[kinds == k].mean()) for k in ("coarse", "refined", "perturbed")},
        "per_object": per_object, "dgb_success_project_fail": dgb_only, "dgb_fail_project_success": project_only,
        "near_threshold": near, "gross": gross,
        "settled": {"settle_m": settle.verify_settle_m, "settle_deg": settle.verify_settle_deg, "chunk_steps": settle.verify_chunk_steps, "settle_chunks": settle.verify_settle_chunks, "agreement_with_protocol": float(np.mean(np.array(protocol) == np.array(settled))),
                    "settled_only": int(np.sum(np.array(settled) & ~np.array(protocol))), "protocol_only": int(np.sum(np.array(protocol) & ~np.array(settled))),
                    "seconds": seconds["settled"], "protocol_seconds": seconds["protocol"]},
        "dexgraspbench": {k: verdicts.get(k) for k in ("dexgraspbench_commit", "mujoco", "setting")},
    }


if __name__ == "__main__":
    sys.exit(main())
