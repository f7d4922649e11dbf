"""Refinement benchmark: speed and quality of the NLP refinement on perturbed grasps.

    python benchmarks/bench_refine.py [--max-grasps K] [--rows default,seed,delta,wrench] [--row NAME=JSON] [--no-jit]
                                      [--perturbation-seed S[,S...]] [--judge-workers N] [--json] [--per-grasp OUT.npz]
                                      [--dataset DIR] [--per-object K] [--object-stride S]

Coarse grasps, two sets: (1) the grasps of assets/benchmarks/allegro_validation_grasps (made
by ``optigrasp datagen`` on 30 validation objects, seed 1; they passed the seed test) and (2)
DexGraspBench's hand-built reference grasps (tests/data/judge-cases); ``--dataset`` takes
another dataset's grasps instead of (1) (e.g. assets/datasets/allegro: the training objects, never
used for choosing the defaults; ``--per-object 1 --object-stride 2`` spreads them over the
objects); each grasp
perturbed once (fixed seed) by a wrist translation N(0, 1.5 cm) per axis clipped to 3 cm, a
wrist rotation N(0, 8°) per axis and joint noise N(0, 0.1 rad) — seeds within 3 cm of the
object (``--perturbation-seed``, default 2026, fixes the draw; several seeds pool their
draws). Rows: ``unrefined`` (the perturbed seeds as they are), ``default`` (the hand's defaults,
``RefineConfig.for_hand``; every other row changes fields of them),
``seed`` (DVGG's literal terms: contact energy above 2 cm, proximity, penetration constraints;
no touch or opposition term), ``delta`` (the default without the balanced squeeze and the grasp
clearance: fingers squeeze 10° past contact), ``wrench`` (the wrench term on, the opposition term
off), and any RefineConfig fields given as JSON with ``--row NAME=JSON``. Figures per row:
median and 90th-percentile seconds per refined grasp on one core, outer and IPOPT iterations,
penetration before/after (exact, coal) and at the pregrasp, share of grasps with judged
penetration ≤ 1 mm at grasp and pregrasp, and judged success (docs/protocol.md §1, fc setting);
where the time goes (IPOPT's own work per iteration, the NLP function evaluations, the rest);
the median in units of the run's IPOPT iteration (comparable between runs on a machine whose
speed changes); for rows with the balanced squeeze, judged success of the grasps whose grip balances and of the others;
the judge's failure modes per row. ``--per-grasp`` also writes every grasp's record, for
analyses of one's own (e.g. which grasps a configuration's extra solves pay off on).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
BALANCED = 0.1  # grip residual (net wrench over total normal force) below which a grip counts as balanced


def perturbed_seeds(hand, grasps, rng):
    from optigrasp import GraspSet
    from optigrasp.rotations import matrix_to_quat, quat_to_matrix, rotvec_to_matrix

    k = len(grasps)
    dt = np.clip(rng.normal(scale=0.015, size=(k, 3)), -0.03, 0.03)
    dw = rng.normal(scale=np.radians(8.0), size=(k, 3))
    R = np.array([quat_to_matrix(q) @ rotvec_to_matrix(w) for q, w in zip(grasps.wrist_quat, dw)])
    th = hand.clip_joints(grasps.joints + rng.normal(scale=0.1, size=grasps.joints.shape))
    return GraspSet.from_grasps(hand, grasps.wrist_pos + dt, matrix_to_quat(R), th)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", type=pathlib.Path, default=ROOT / "assets" / "benchmarks" / "allegro_validation_grasps",
                        help="grasps to perturb (any hand's dataset, e.g. assets/datasets/leap: training objects)")
    parser.add_argument("--judge-cases", type=pathlib.Path, default=ROOT / "tests" / "data" / "judge-cases",
                        help="also refine DexGraspBench's hand-built reference grasps (perturbed the same way), if present")
    parser.add_argument("--per-object", type=int, help="at most this many grasps of each object (default: all, in order, until --max-grasps)")
    parser.add_argument("--object-stride", type=int, default=1, help="every k-th object of the dataset")
    parser.add_argument("--max-grasps", type=int, default=150)
    parser.add_argument("--perturbation-seed", default="2026",
                        help="seed of the perturbations (another value draws an independent set of coarse grasps); "
                             "several, comma-separated, pool their draws")
    parser.add_argument("--row", action="append", default=[], help="NAME=JSON of RefineConfig fields")
    parser.add_argument("--rows", default="default,seed,delta,wrench", help="which of the built-in rows to run (comma-separated; '' for none)")
    parser.add_argument("--no-jit", action="store_true",
                        help="evaluate every row's NLP functions interpreted (RefineConfig jit=False; by default they are compiled, ~25 s once per row, then cached)")
    parser.add_argument("--judge-workers", type=int, default=1,
                        help="processes for judging (the refinement itself, and its timing, stay on one core; the verdicts do not depend on it)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--per-grasp", type=pathlib.Path, default=None, metavar="OUT.npz",
                        help="also write every grasp's record to this .npz (no pickle), keyed SET.ROW.FIELD in the order of "
                             "SET.object (the grasps' objects); fields: seconds, solver_seconds, function_seconds, outer, inner, "
                             "ok (status ok), grip (grip residual), judged_success, failure (the judge's word, '' on success), "
                             "judged_pen_ok, pen_before, pen_after, pen_pregrasp (m); the unrefined row: judged_success, failure, pen_after")
    args = parser.parse_args()
    if args.per_grasp is not None and args.per_grasp.suffix != ".npz":
        parser.error(f"--per-grasp writes an .npz file; got {str(args.per_grasp)!r}")

    from optigrasp import GraspSet, load_hand
    from optigrasp.dataset import GraspDataset
    from optigrasp.evaluation.judge import Judge, judge as judge_many
    from optigrasp.objects import load_object
    from optigrasp.provenance import provenance
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import Refiner

    ds = GraspDataset(args.dataset)
    hand = load_hand(ds.hand)
    # every row is the hand's defaults (RefineConfig.for_hand) with its own fields over them
    builtin = {
        "default": {},
        "seed": {"lambda_touch": 0.0, "lambda_opposition": 0.0},
        "delta": {"squeeze": "delta", "grasp_clearance_m": 0.0},
        "wrench": {"lambda_wrench": 10.0, "lambda_opposition": 0.0},
    }
    wanted = [r for r in args.rows.split(",") if r]
    unknown = sorted(set(wanted) - set(builtin))
    if unknown:
        parser.error(f"unknown row(s) {', '.join(unknown)}; built-in rows: {', '.join(builtin)}")
    rows_cfg = {name: RefineConfig.for_hand(hand, builtin[name]) for name in wanted}
    for spec in args.row:
        name, js = spec.split("=", 1)
        rows_cfg[name] = RefineConfig.for_hand(hand, json.loads(js))
    if args.no_jit:
        rows_cfg = {name: dataclasses.replace(cfg, jit=False) for name, cfg in rows_cfg.items()}
    compiled = {}  # per row: whether its NLP functions ran compiled
    try:
        draws = [int(v) for v in args.perturbation_seed.split(",")]
    except ValueError:
        parser.error(f"--perturbation-seed takes integers, comma-separated; got {args.perturbation_seed!r}")
    set_name = "validation" if args.dataset.name.endswith("validation_grasps") else args.dataset.name
    sets = {set_name: []}
    cases = ds.hand == "allegro" and (args.judge_cases / "dexgraspbench_reference.json").is_file()  # the cases are Allegro grasps
    if cases:
        from optigrasp.geometry import ObjectGeometry

        sets["dexgraspbench_cases"] = []
    for draw in draws:  # each draw perturbs the same grasps once more; the sets pool them
        rng = np.random.default_rng(draw)
        total = 0
        for obj_name in list(ds.objects)[:: args.object_stride]:
            shards = [ds.load_shard(obj_name, k) for k in ds.shard_indices(obj_name)]
            grasp_sets = [s.grasps for s in shards if len(s.grasps)]
            if not grasp_sets:
                continue
            g = GraspSet.concatenate(grasp_sets)
            g = g.subset(slice(0, max(0, min(len(g), args.per_object or len(g), args.max_grasps - total))))
            if len(g) == 0:
                break
            sets[set_name].append((obj_name, lambda name=obj_name: load_object(name), g, perturbed_seeds(hand, g, rng)))
            total += len(g)
        if cases:
            rng = np.random.default_rng(draw + 1)  # its own stream: the same seeds whatever --max-grasps is
            for case, mesh in (("allegro_sphere", "sphere6cm.obj"), ("allegro_cyl", "cyl6x12.obj")):
                g = GraspSet.load(args.judge_cases / f"{case}.npz")
                sets["dexgraspbench_cases"].append((case, lambda m=mesh: ObjectGeometry.from_mesh(args.judge_cases / m), g, perturbed_seeds(hand, g, rng)))

    summary = {"sets": {}}
    per_grasp = {}  # with --per-grasp: SET.ROW.FIELD -> one value per grasp
    t_start = time.perf_counter()
    for set_name, items in sets.items():
        results = {name: {"seconds": [], "outer": [], "inner": [], "pen_before": [], "pen_after": [], "pen_pregrasp": [], "ok": [],
                          "judged_success": [], "judged_pen_ok": [], "grip": [], "failure": [],
                          "solver_seconds": [], "function_seconds": []} for name in ["unrefined", *rows_cfg]}
        original_success, judged_originals = [], set()
        per_grasp[f"{set_name}.object"] = [name for name, _, _, seeds in items for _ in range(len(seeds))]
        for obj_name, make_obj, originals, seeds in items:
            obj = make_obj()
            if args.judge_workers > 1:
                judge = lambda g, obj=obj: judge_many(hand, obj, g, workers=args.judge_workers)  # noqa: E731
            else:
                judge = Judge(hand, obj)
            if obj_name not in judged_originals:  # every draw perturbs the same originals
                judged_originals.add(obj_name)
                original_success.extend(judge(originals).success.tolist())
            r0 = judge(seeds)
            u = results["unrefined"]
            u["judged_success"].extend(r0.success.tolist())
            u["failure"].extend(r0.failure.tolist())
            u["pen_after"].extend((r0.penetration_depth_mm / 1e3).tolist())
            for name, cfg in rows_cfg.items():
                refiner = Refiner(hand, obj, cfg)
                compiled[name] = refiner.problem.compiled
                res = refiner(seeds)
                jr = judge(res.grasps)
                pre_pen = res.pregrasp_penetration
                row = results[name]
                row["seconds"].extend(res.seconds.tolist())
                row["solver_seconds"].extend(res.solver_seconds.tolist())
                row["function_seconds"].extend(res.function_seconds.tolist())
                row["outer"].extend(res.outer_iterations.tolist())
                row["inner"].extend(res.inner_iterations.tolist())
                row["pen_before"].extend(res.penetration_before.tolist())
                row["pen_after"].extend(res.penetration.tolist())
                row["pen_pregrasp"].extend(pre_pen.tolist())
                row["ok"].extend((res.status == "ok").tolist())
                row["judged_success"].extend(jr.success.tolist())
                row["failure"].extend(jr.failure.tolist())
                row["grip"].extend(res.grip_residual.tolist())
                row["judged_pen_ok"].extend(((jr.penetration_depth_mm <= 1.0) & (pre_pen <= 1e-3)).tolist())
        per_grasp.update({f"{set_name}.{name}.{field}": values for name, row in results.items() for field, values in row.items() if values})
        out_set = {"grasps": sum(len(it[2]) for it in items), "objects": len({it[0] for it in items}), "original_judged_success": float(np.mean(original_success)), "rows": {}}
        for name, row in results.items():
            out = {"judged_success": float(np.mean(row["judged_success"])),
                   # the judge's failure modes: initial_penetration (hand in the object or in
                   # itself at the pregrasp), dropped (the object moved or turned too far)
                   "failures": {f: row["failure"].count(f) for f in sorted(set(row["failure"]) - {""})}}
            if row["seconds"]:
                s_ = np.array(row["seconds"])
                out.update(
                    seconds_median=float(np.median(s_)), seconds_p90=float(np.percentile(s_, 90)),
                    # means per grasp: IPOPT calls, of which NLP function evaluations; the rest
                    # of the time is linearization, exact checks, squeeze and pregrasp
                    seconds_mean=float(np.mean(s_)), solver_seconds_mean=float(np.mean(row["solver_seconds"])),
                    function_seconds_mean=float(np.mean(row["function_seconds"])),
                    ms_per_ipopt_iteration=1e3 * float(np.sum(row["solver_seconds"]) - np.sum(row["function_seconds"])) / max(1, int(np.sum(row["inner"]))),
                    # the median in units of this run's IPOPT iteration: times of runs on a machine
                    # whose speed changes compare through it
                    median_in_ipopt_iterations=float(np.median(s_)) * max(1, int(np.sum(row["inner"])))
                    / max(1e-12, float(np.sum(row["solver_seconds"]) - np.sum(row["function_seconds"]))),
                    outer_mean=float(np.mean(row["outer"])), inner_mean=float(np.mean(row["inner"])),
                    penetration_before_mm_max=1e3 * float(np.max(row["pen_before"])), penetration_after_mm_max=1e3 * float(np.max(row["pen_after"])),
                    pregrasp_penetration_mm_max=1e3 * float(np.max(row["pen_pregrasp"])),
                    judged_penetration_ok=float(np.mean(row["judged_pen_ok"])), status_ok=float(np.mean(row["ok"])),
                )
                grip, succ = np.array(row["grip"]), np.array(row["judged_success"], dtype=bool)
                bal = grip < BALANCED
                if np.isfinite(grip).any():
                    out.update(balanced_share=float(bal.mean()), success_balanced=float(succ[bal].mean()) if bal.any() else None,
                               success_unbalanced=float(succ[~bal].mean()) if (~bal).any() else None)
            else:
                out["penetration_mm_max"] = 1e3 * float(np.max(row["pen_after"]))
            out_set["rows"][name] = out
        summary["sets"][set_name] = out_set
    summary["perturbation_seeds"] = draws
    summary["configs"] = {name: cfg.to_dict() for name, cfg in rows_cfg.items()}
    summary["compiled"] = compiled
    summary["wall_seconds"] = time.perf_counter() - t_start
    summary["provenance"] = provenance()
    if args.per_grasp is not None:
        from optigrasp.grasps import atomic_write_npz

        atomic_write_npz(args.per_grasp, {key: np.asarray(values) for key, values in per_grasp.items()})
    if args.json:
        print(json.dumps(summary))
        return 0
    for set_name, out_set in summary["sets"].items():
        print(f"{set_name}: {out_set['grasps']} perturbed grasps on {out_set['objects']} objects, perturbation seed(s) {','.join(map(str, draws))} (the unperturbed ones: judged success {100 * out_set['original_judged_success']:.1f} %)")
        print(f"  {'row':10s} {'success':>8s} {'pen≤1mm':>8s} {'ok':>6s} {'med s':>7s} {'p90 s':>7s} {'outer':>6s} {'ipopt':>6s} {'pen before':>11s} {'after max':>10s} {'pregrasp':>9s}")
        for name, o in out_set["rows"].items():
            if "seconds_median" in o:
                print(f"  {name:10s} {100 * o['judged_success']:7.1f}% {100 * o['judged_penetration_ok']:7.1f}% {100 * o['status_ok']:5.1f}% {o['seconds_median']:7.3f} {o['seconds_p90']:7.3f} "
                      f"{o['outer_mean']:6.2f} {o['inner_mean']:6.1f} {o['penetration_before_mm_max']:9.1f}mm {o['penetration_after_mm_max']:8.2f}mm {o['pregrasp_penetration_mm_max']:7.2f}mm")
            else:
                print(f"  {name:10s} {100 * o['judged_success']:7.1f}%   (penetration up to {o['penetration_mm_max']:.1f} mm)")
        for name, o in out_set["rows"].items():
            print(f"  {name}: judged failures " + (", ".join(f"{f} {n}" for f, n in o["failures"].items()) or "none"))
        for name, o in out_set["rows"].items():
            if "seconds_mean" in o:
                rest = o["seconds_mean"] - o["solver_seconds_mean"]
                print(f"  {name} ({'compiled' if compiled.get(name) else 'interpreted'} functions): mean {1e3 * o['seconds_mean']:.0f} ms per grasp = IPOPT {1e3 * (o['solver_seconds_mean'] - o['function_seconds_mean']):.0f} ms "
                      f"({o['ms_per_ipopt_iteration']:.2f} ms per iteration) + NLP functions {1e3 * o['function_seconds_mean']:.0f} ms "
                      f"+ linearization, checks, squeeze, pregrasp {1e3 * rest:.0f} ms; "
                      f"the median is worth {o['median_in_ipopt_iterations']:.0f} IPOPT iterations of this run")
        for name, o in out_set["rows"].items():
            if "balanced_share" in o:
                fmt = lambda v: "—" if v is None else f"{100 * v:.1f} %"  # noqa: E731
                print(f"  {name}: grip balances (residual < {BALANCED}) for {100 * o['balanced_share']:.1f} % of grasps; "
                      f"judged success {fmt(o['success_balanced'])} of those, {fmt(o['success_unbalanced'])} of the others")
    print(f"commit {summary['provenance']['commit']}; wall {summary['wall_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
