"""Prior benchmark: the grasp CVAE's samples, raw and refined, beside the sampling baseline.

    python benchmarks/bench_prior.py [--hand allegro] [--checkpoint PATH] [--objects validation] [--per-object 8]
                                     [--baseline-objects 10] [--baseline-attempts 150] [--coverage-objects 20]
                                     [--judge-workers 2] [--seed 0] [--temperature 1] [--support] [--json OUT.json]

For every object of ``--objects`` (a set name or comma-separated names): 2048 surface samples of
its mesh, moved to a random rigid frame (seeded per object), are the cloud; the prior samples
``--per-object`` grasps from it (one batch, timed on one core); the grasps are taken back to the
mesh frame and judged (fc setting) on the object's convex pieces: **raw** samples. They are then
refined by the NLP (the hand's defaults, one core, timed) and judged again: **CVAE → NLP**; of
those, the better half of each object's grasps as ``refine()`` ranks them (status ok first, then
the grip residual; what a planner keeps when it refines twice the grasps it needs): **CVAE → NLP,
best half** (its seconds per grasp count every refinement, over half as many grasps).
The same cloud in the mesh frame gives the same grasps moved (the canonical frame): the largest
difference is printed. The **sampling baseline** (``sample_grasps``, the DVGG annotation
procedure used as a planner) runs on the first ``--baseline-objects`` objects, ``--per-object``
grasps each from ``--baseline-attempts`` attempts, refined and judged the same way.
Figures: fc success, judged penetration (share ≤ 1 mm), self penetration, NLP seconds and IPOPT
iterations per grasp, sampling seconds, seconds per refined grasp (sampling + NLP) and per
judged-successful grasp; diversity (mean joint std of successful grasps); the seed's coverage
rate on ``--coverage-objects`` training objects (their dataset grasps are the positives G*; 64
samples each, 2 cm).

``--support`` stands every object on a table in one of its stable poses (trimesh's
``compute_stable_poses``, drawn by probability with the seeds of ``bench_plan.py --support``): a
prior that reads a support plane samples with it (one that does not, without); the raw samples'
share whose hand stays within 1 mm above the table is printed; samples reaching below it are
lifted along its normal to 2 mm clear (as the planner does) and refined with the table
(``ObjectGeometry.with_support``), the refined grasps' motion (pregrasp, grasp, squeeze) checked
against it; the judge has no table (the fc protocol).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def random_rigid(rng):
    from optigrasp.rotations import quat_to_matrix, random_quat

    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(random_quat(rng))
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def judged(hand, obj, grasps, workers):
    from optigrasp.evaluation.judge import judge

    return judge(hand, obj, grasps, workers=workers)


def best_half(res) -> np.ndarray:
    """Indices of the better half (rounded up) of refined grasps: status ok first, then the grip
    residual (NaN, no balanced grip, last)."""
    grip = np.where(np.isfinite(res.grip_residual), res.grip_residual, np.inf)
    order = np.lexsort((grip, res.status != "ok"))
    return order[: (len(order) + 1) // 2]


def summarize(rows: dict) -> dict:
    out = {}
    for key, r in rows.items():
        if not r["success"]:
            continue
        n = len(r["success"])
        succ = int(np.sum(r["success"]))
        seconds = float(np.sum(r["sample_seconds"]) + np.sum(r.get("nlp_seconds", [0.0])))
        out[key] = {
            "grasps": n,
            "success": succ / n,
            "penetration_le_1mm": float(np.mean(np.array(r["penetration_mm"]) <= 1.0)),
            "self_penetration_le_1mm": float(np.mean(np.array(r["self_mm"]) <= 1.0)),
            "sample_seconds_per_grasp": float(np.sum(r["sample_seconds"]) / n),
            "nlp_seconds_median": float(np.median(r["nlp_seconds"])) if r.get("nlp_seconds") else None,
            "nlp_seconds_mean": float(np.mean(r["nlp_seconds"])) if r.get("nlp_seconds") else None,
            "ipopt_iterations_mean": float(np.mean(r["ipopt"])) if r.get("ipopt") else None,
            "seconds_per_grasp": seconds / n,
            "seconds_per_success": seconds / succ if succ else None,
            "joint_std_of_successes_rad": float(np.mean(r["joint_std"])) if r["joint_std"] else None,
        }
        if r["status"]:  # refined rows: where the failures are, by the refinement's own status
            status, success = np.array(r["status"]), np.array(r["success"], bool)
            out[key]["status_share"] = {v: float(np.mean(status == v)) for v in sorted(set(r["status"]))}
            out[key]["success_by_status"] = {v: float(np.mean(success[status == v])) for v in sorted(set(r["status"]))}
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--checkpoint", type=pathlib.Path, help="a CVAE checkpoint (default: the shipped one)")
    parser.add_argument("--objects", default="validation")
    parser.add_argument("--per-object", type=int, default=8)
    parser.add_argument("--baseline-objects", type=int, default=10)
    parser.add_argument("--baseline-attempts", type=int, default=150)
    parser.add_argument("--coverage-objects", type=int, default=20)
    parser.add_argument("--judge-workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--temperature", type=float, default=1.0, help="the prior's latents drawn from N(0, T² I)")
    parser.add_argument("--refine-set", action="append", default=[], metavar="NAME=JSON", help="a RefineConfig field over the hand's defaults; repeatable")
    parser.add_argument("--support", action="store_true", help="every object on a table in a stable pose (see the docstring)")
    parser.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = parser.parse_args()
    if args.support and args.baseline_objects:
        parser.error("--support measures the prior only: add --baseline-objects 0")

    import torch

    torch.set_num_threads(1)
    import trimesh

    from optigrasp import load_hand
    from optigrasp.dataset import GraspDataset
    from optigrasp.evaluation.datagen import sample_grasps
    from optigrasp.evaluation.metrics import coverage_rate, diversity
    from optigrasp.objects import load_object, object_names, object_path, resolve_object_names
    from optigrasp.prior.sampler import GraspPrior
    from optigrasp.provenance import provenance
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import refine

    hand = load_hand(args.hand)
    prior = GraspPrior.load(hand, args.checkpoint)
    names = resolve_object_names(args.objects)
    config = RefineConfig.for_hand(hand, {name: json.loads(value) for name, _, value in (item.partition("=") for item in args.refine_set)})
    keys = ("raw", "cvae_nlp", "cvae_nlp_best_half", "sampling_raw", "sampling_nlp")
    rows = {k: {"success": [], "penetration_mm": [], "self_mm": [], "sample_seconds": [], "nlp_seconds": [], "ipopt": [], "joint_std": [], "status": []} for k in keys}
    max_frame_diff = 0.0
    table_clearance = {"raw": [], "cvae_nlp": []}  # with --support: each grasp's lowest clearance of the table, m
    t_start = time.perf_counter()
    prior.sample(np.random.default_rng(0).normal(size=(500, 3)) * 0.03, 4)  # warm-up (first torch call)
    for n_obj, name in enumerate(names):
        rng = np.random.default_rng([args.seed, n_obj])
        mesh = trimesh.load(object_path(name), force="mesh")
        points, _ = trimesh.sample.sample_surface(mesh, 2048, seed=int(rng.integers(2**31)))
        M = random_rigid(rng)
        cloud = points @ M[:3, :3].T + M[:3, 3]
        table = None
        if args.support:  # a stable pose on a table (z = 0 after its transform), seeded per object as bench_plan.py
            from optigrasp.support import SupportPlane

            poses, probability = mesh.compute_stable_poses()
            pose = poses[np.random.default_rng([args.seed, n_obj, 5]).choice(len(poses), p=probability / probability.sum())]
            table = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0).transformed(np.linalg.inv(pose))  # in the mesh frame
        told = lambda T: table.transformed(T) if table is not None and prior.reads_support else None  # noqa: E731
        t0 = time.perf_counter()
        in_frame = prior.sample(cloud, args.per_object, seed=args.seed, temperature=args.temperature, support_plane=told(M))
        sample_s = time.perf_counter() - t0
        raw = in_frame.transformed(np.linalg.inv(M))
        same = prior.sample(points, args.per_object, seed=args.seed, temperature=args.temperature, support_plane=told(np.eye(4)))
        max_frame_diff = max(max_frame_diff, float(np.abs(same.wrist_pos - raw.wrist_pos).max()), float(np.abs(same.joints - raw.joints).max()))
        obj = load_object(name)
        to_refine, refine_on = raw, obj
        if table is not None:
            from optigrasp.planner import SUPPORT_LIFT_CLEARANCE_M

            clear = table.grasp_clearances(hand, raw)
            table_clearance["raw"].extend(clear.tolist())
            to_refine = table.lifted(raw, clear, SUPPORT_LIFT_CLEARANCE_M)  # as the planner lifts its candidates
            refine_on = obj.with_support(table)

        def record(key, grasps, verdict, seconds, res=None, keep=None):
            # keep: the indices the row returns (default all); its seconds and iterations count
            # every grasp refined
            keep = np.arange(len(grasps)) if keep is None else keep
            r = rows[key]
            r["success"].extend(verdict.success[keep].tolist())
            r["penetration_mm"].extend(verdict.penetration_depth_mm[keep].tolist())
            r["self_mm"].extend(verdict.self_penetration_mm[keep].tolist())
            r["sample_seconds"].append(seconds)
            if res is not None:
                r["nlp_seconds"].extend(res.seconds.tolist())
                r["ipopt"].extend(res.inner_iterations.tolist())
                r["status"].extend(str(v) for v in res.status[keep])
            d = diversity(grasps.subset(keep), verdict.success[keep])
            if d["n"] >= 2:
                r["joint_std"].append(d["joint_std_mean_rad"])

        v_raw = judged(hand, obj, raw, args.judge_workers)
        record("raw", raw, v_raw, sample_s)
        res = refine(hand, refine_on, to_refine, config)
        v_ref = judged(hand, obj, res.grasps, args.judge_workers)
        if table is not None:
            table_clearance["cvae_nlp"].extend(table.motion_clearance(hand, res.grasps).tolist())
        record("cvae_nlp", res.grasps, v_ref, sample_s, res)
        record("cvae_nlp_best_half", res.grasps, v_ref, sample_s, res, keep=best_half(res))
        line = f"{name:16s} raw {v_raw.success.mean():5.0%}  cvae→nlp {v_ref.success.mean():5.0%}  sample {1e3 * sample_s:6.1f} ms  nlp median {np.median(res.seconds):.3f} s"
        if n_obj < args.baseline_objects:
            t0 = time.perf_counter()
            base, info = sample_grasps(hand, obj, args.per_object, args.baseline_attempts, seed=args.seed)
            base_s = time.perf_counter() - t0
            if len(base):
                v_b = judged(hand, obj, base, args.judge_workers)
                record("sampling_raw", base, v_b, base_s)
                res_b = refine(hand, obj, base, config)
                v_bref = judged(hand, obj, res_b.grasps, args.judge_workers)
                record("sampling_nlp", res_b.grasps, v_bref, base_s, res_b)
                line += f"  | sampling {len(base)} in {base_s:.1f} s, →nlp {v_bref.success.mean():5.0%}"
            else:
                rows["sampling_nlp"]["sample_seconds"].append(base_s)
                rows["sampling_raw"]["sample_seconds"].append(base_s)
                line += f"  | sampling: none accepted in {base_s:.1f} s"
        print(line, flush=True)
    coverage = []
    train_names = object_names("train")
    ds = GraspDataset(ROOT / "assets" / "datasets" / hand.name)
    for i, name in enumerate(train_names[: args.coverage_objects]):
        shards = [ds.load_shard(name, k) for k in ds.shard_indices(name)]
        positives = np.concatenate([s.grasps.wrist_pos for s in shards]) if shards else np.zeros((0, 3))
        if len(positives) == 0:
            continue
        mesh = trimesh.load(object_path(name), force="mesh")
        points, _ = trimesh.sample.sample_surface(mesh, 2048, seed=i)
        coverage.append(coverage_rate(prior.sample(points, 64, seed=args.seed, temperature=args.temperature).wrist_pos, positives, 0.02))
    summary = summarize(rows)
    print()
    print(f"{'row':18s} {'grasps':>6s} {'success':>8s} {'pen≤1mm':>8s} {'self≤1mm':>8s} {'sample s/g':>10s} {'nlp med s':>9s} {'ipopt':>6s} {'s/grasp':>8s} {'s/success':>9s} {'joint std':>9s}")
    for key, s in summary.items():
        fmt = lambda v, f: (f % v) if v is not None else "—"  # noqa: E731
        print(f"{key:18s} {s['grasps']:6d} {100 * s['success']:7.1f}% {100 * s['penetration_le_1mm']:7.1f}% {100 * s['self_penetration_le_1mm']:7.1f}% "
              f"{s['sample_seconds_per_grasp']:10.4f} {fmt(s['nlp_seconds_median'], '%9.3f')} {fmt(s['ipopt_iterations_mean'], '%6.1f')} "
              f"{s['seconds_per_grasp']:8.3f} {fmt(s['seconds_per_success'], '%9.3f')} {fmt(s['joint_std_of_successes_rad'], '%9.3f')}")
    for key, s in summary.items():
        if "status_share" in s:
            print(f"{key}: " + ", ".join(f"{v} {100 * share:.1f} % (success {100 * s['success_by_status'][v]:.1f} %)" for v, share in s["status_share"].items()))
    if "cvae_nlp" in summary and summary.get("sampling_nlp", {}).get("seconds_per_success"):
        ratio = summary["sampling_nlp"]["seconds_per_success"] / summary["cvae_nlp"]["seconds_per_success"]
        print(f"seconds per judged-successful grasp: sampling→nlp / cvae→nlp = {ratio:.1f}×")
    if coverage:
        print(f"coverage rate (2 cm, {len(coverage)} training objects, 64 samples): {100 * np.mean(coverage):.1f} %")
    print(f"same cloud in the mesh frame and in a random frame: grasps differ by at most {max_frame_diff:.2g} (m or rad)")
    above = {}
    if args.support:
        for key, c in table_clearance.items():
            c = np.array(c)
            above[key] = {"above_1mm": float(np.mean(c >= -0.001)), "within_1cm": float(np.mean(c >= -0.01)), "median_mm": float(1000 * np.median(c))}
        print(f"on tables ({'the prior told of them' if prior.reads_support else 'the prior not told'}): raw samples within 1 mm above "
              f"{100 * above['raw']['above_1mm']:.1f} %, within 1 cm {100 * above['raw']['within_1cm']:.1f} % (median {above['raw']['median_mm']:.1f} mm); "
              f"refined grasps' motion within 1 mm above {100 * above['cvae_nlp']['above_1mm']:.1f} %")
    timings = {"seconds_total": time.perf_counter() - t_start}
    print(f"total {timings['seconds_total']:.0f} s")
    if args.json:
        out = {"summary": summary, "table": above or None, "coverage_rate": float(np.mean(coverage)) if coverage else None, "max_frame_difference": max_frame_diff,
               "objects": names, "per_object": args.per_object, "checkpoint": prior.sidecar.get("dataset_hash"),
               "checkpoint_sidecar": {k: prior.sidecar.get(k) for k in ("hand", "encoder", "latent", "dataset_hash", "commit", "final_val_losses")},
               "argv": sys.argv[1:], "provenance": provenance(), **timings}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
