"""Completion benchmark: how close each completion comes to the true surface, and what grasps
planned from it are worth on the true mesh.

    python benchmarks/bench_completion.py [--objects validation] [--views 2] [--grasp-stride 1] [--num 4]
                                          [--methods none,extrude,mirror,learned] [--checkpoint PT] [--seed 0]
                                          [--inputs PO,PC-learned,GT] [--judge-workers 2] [--json OUT.json]

Views: ``--views`` single depth views of every object (``partial_view``, camera frame, origin at
the view's centroid; camera distance 0.3-0.8 m, depth noise σ up to 2 mm, as in training; seeded
per object). Completion figures per method, against 8192 samples of the true surface in the
view's frame: Chamfer-L1 (mm: the mean of the two mean nearest-point distances), Chamfer-L2
(mm²: the same with squared distances), F-score at 5 mm (precision: share of completed points
within 5 mm of the surface, recall: share of surface points within 5 mm of the completion), and
seconds per view (one thread). ``none`` is the raw view.

Grasps: for the first view of every ``--grasp-stride``-th object, ``plan_grasp`` (the shipped
CVAE, the NLP, MuJoCo verification on the planned geometry) plans ``--num`` grasps from PO (the
raw view), PC (the view completed by each method) and GT (2048 samples of the true surface, in
the same frame); the grasps are judged on the true mesh (fc setting) and checked for penetration
(coal, > 1 mm). Figures per input: judged success, share within 1 mm, and PC success as a share
of GT's.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def surface_metrics(pred: np.ndarray, truth: np.ndarray, tau: float = 0.005) -> dict:
    from scipy.spatial import cKDTree

    d_pt = cKDTree(truth).query(pred)[0]
    d_tp = cKDTree(pred).query(truth)[0]
    precision, recall = float(np.mean(d_pt <= tau)), float(np.mean(d_tp <= tau))
    return {
        "cd_l1_mm": 1000 * 0.5 * (d_pt.mean() + d_tp.mean()),
        "cd_l2_mm2": 1e6 * 0.5 * ((d_pt**2).mean() + (d_tp**2).mean()),
        "f_score_5mm": 2 * precision * recall / (precision + recall) if precision + recall else 0.0,
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--objects", default="validation")
    parser.add_argument("--views", type=int, default=2, help="views per object for the completion figures")
    parser.add_argument("--grasp-stride", type=int, default=1, help="plan grasps on every k-th object's first view (0: no grasps)")
    parser.add_argument("--num", type=int, default=4, help="grasps per plan_grasp call")
    parser.add_argument("--methods", default="none,extrude,mirror,learned")
    parser.add_argument("--inputs", help="which grasp inputs to plan from (PO, PC-<method>, GT; default: all)")
    parser.add_argument("--checkpoint", help="a completion checkpoint (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--judge-workers", type=int, default=2)
    parser.add_argument("--json", type=pathlib.Path)
    args = parser.parse_args()
    methods = [m for m in args.methods.split(",") if m]

    import torch

    torch.set_num_threads(1)
    import trimesh

    from optigrasp import PlanConfig, load_hand, plan_grasp
    from optigrasp.evaluation.judge import judge
    from optigrasp.objects import load_object, object_path, resolve_object_names
    from optigrasp.prior import completion as C
    from optigrasp.provenance import provenance
    from optigrasp.views import CameraConfig, partial_view

    unknown = sorted(set(methods) - set(C.COMPLETIONS))
    if unknown:
        parser.error(f"unknown methods {unknown}; methods: {', '.join(C.COMPLETIONS)}")
    model = C.CompletionModel.load(args.checkpoint) if args.checkpoint else (C.shipped_completion() if "learned" in methods else None)
    def figures_cloud(m: str, points: np.ndarray) -> np.ndarray:
        # the learned completion's figures are of its own 2048 points; the others' of the view and what they add
        return model.complete(points, seed=args.seed) if m == "learned" else C.complete_view(points, m)
    names = resolve_object_names(args.objects)
    views = {}
    rows = {m: {"cd_l1_mm": [], "cd_l2_mm2": [], "f_score_5mm": [], "seconds": []} for m in methods}
    for i, name in enumerate(names):
        rng = np.random.default_rng([args.seed, i])
        mesh = trimesh.load(object_path(name), force="mesh")
        truth_obj = np.asarray(trimesh.sample.sample_surface(mesh, 8192, seed=int(rng.integers(2**31)))[0])
        gt_obj = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=int(rng.integers(2**31)))[0])
        for k in range(args.views):
            camera = CameraConfig(distance_m=(0.3, 0.8), depth_noise_m=float(rng.uniform(0, 0.002)))
            view = partial_view(mesh, seed=int(rng.integers(2**31)), config=camera)
            to_cloud = np.linalg.inv(view.cloud_to_object)
            truth = truth_obj @ to_cloud[:3, :3].T + to_cloud[:3, 3]
            if k == 0:
                views[name] = (view, gt_obj @ to_cloud[:3, :3].T + to_cloud[:3, 3])
            for m in methods:
                t0 = time.perf_counter()
                pred = figures_cloud(m, view.points)
                rows[m]["seconds"].append(time.perf_counter() - t0)
                for key, value in surface_metrics(pred, truth).items():
                    rows[m][key].append(value)
        print(f"{i + 1}/{len(names)} {name}: " + ", ".join(f"{m} {np.mean(rows[m]['cd_l1_mm'][-args.views:]):.1f} mm" for m in methods), flush=True)
    completion = {m: {k: float(np.mean(v)) for k, v in r.items()} | {"views": len(r["seconds"]), "seconds_median": float(np.median(r["seconds"]))}
                  for m, r in rows.items()}

    grasps = {}
    if args.grasp_stride > 0:
        hand = load_hand(args.hand)
        inputs = {f"PC-{m}" if m != "none" else "PO": m for m in methods}
        inputs["GT"] = None
        if args.inputs:
            wanted = args.inputs.split(",")
            if set(wanted) - set(inputs):
                parser.error(f"unknown inputs {sorted(set(wanted) - set(inputs))}; inputs: {', '.join(inputs)}")
            inputs = {k: v for k, v in inputs.items() if k in wanted}
        plan_grasp(views[names[0]][1], hand=hand, num_grasps=1, view="complete", verify=None, seed=args.seed)  # warm-up
        for label, m in inputs.items():
            rec = {"success": [], "pen_mm": [], "seconds": 0.0, "returned": 0}
            for name in names[:: args.grasp_stride]:
                view, gt = views[name]
                if m is None:
                    g = plan_grasp(gt, hand=hand, num_grasps=args.num, view="complete", seed=args.seed)
                else:
                    g = plan_grasp(view.points, hand=hand, num_grasps=args.num, view="partial", completion=m, seed=args.seed,
                                   config=PlanConfig(completion_checkpoint=args.checkpoint))
                rec["seconds"] += g.meta["seconds"]["total"]
                rec["returned"] += len(g)
                if len(g):
                    v = judge(hand, load_object(name), g.transformed(view.cloud_to_object), workers=args.judge_workers)
                    rec["success"].extend(v.success.tolist())
                    rec["pen_mm"].extend(v.penetration_depth_mm.tolist())
                print(f"{label:12s} {name:14s} {len(g)} grasps, success {np.mean(v.success) if len(g) else 0:4.0%}", flush=True)
            s, p = np.array(rec["success"], dtype=float), np.array(rec["pen_mm"])
            # success counts every grasp asked for: an object that yields fewer grasps counts its missing ones as failures
            asked = args.num * len(names[:: args.grasp_stride])
            grasps[label] = {"asked": asked, "returned": rec["returned"], "success": float(s.sum() / asked),
                             "success_of_returned": float(s.mean()) if len(s) else None,
                             "within_1mm": float(np.mean(p <= 1.0)) if len(p) else None,
                             "seconds_per_returned_grasp": rec["seconds"] / max(1, rec["returned"])}
        for label in grasps:
            gt = grasps.get("GT", {}).get("success")
            grasps[label]["share_of_gt"] = grasps[label]["success"] / gt if gt else None

    print()
    print(f"{'method':10s} {'CD-L1 mm':>9s} {'CD-L2 mm²':>10s} {'F@5mm':>6s} {'ms/view':>8s}")
    for m, r in completion.items():
        print(f"{m:10s} {r['cd_l1_mm']:9.2f} {r['cd_l2_mm2']:10.2f} {r['f_score_5mm']:6.3f} {1000 * r['seconds_median']:8.1f}")
    if grasps:
        print()
        print(f"{'input':12s} {'grasps':>6s} {'success':>8s} {'of GT':>6s} {'≤1 mm':>6s} {'s/grasp':>8s}")
        for label, r in grasps.items():
            print(f"{label:12s} {r['returned']:6d} {100 * r['success']:7.1f}% {100 * (r['share_of_gt'] or 0):5.0f}% "
                  f"{100 * (r['within_1mm'] or 0):5.1f}% {r['seconds_per_returned_grasp']:8.3f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"completion": completion, "grasps": grasps, "objects": names, "argv": sys.argv[1:],
                                         "checkpoint": str(args.checkpoint) if args.checkpoint else "shipped", "provenance": provenance()},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
