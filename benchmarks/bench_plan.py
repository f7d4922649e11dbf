"""Planner benchmark: plan_grasp(cloud) end to end, judged on the true mesh.

    python benchmarks/bench_plan.py [--objects validation] [--stride 4] [--num 4] [--rows complete,complete_told,complete_noverify,single,complete_w2]
                                    [--seed 0] [--judge-workers 2] [--refine-set NAME=JSON] [--plan-set NAME=JSON] [--json OUT.json]
                                    [--depth-noise M] [--cloud-noise M] [--stray F] [--flying F] [--object-scale S]
                                    [--support] [--save-grasps DIR]

For every ``--stride``-th object of ``--objects``: a **complete** cloud (2048 surface samples of
the mesh, moved to a random rigid frame, seeded per object) and a **single** depth view
(``partial_view``, camera frame, origin at the view's centroid). What a sensor adds, each seeded
per object: ``--depth-noise M`` Gaussian depth noise of σ M (m) on the views, ``--cloud-noise M``
isotropic noise of σ M on the complete clouds' points (as a cloud fused from several views),
``--stray F`` F × N stray points on every cloud, uniform in its box grown by 2 cm, ``--flying F``
mixed pixels at each view's outline (F of the background pixels beside it return a depth up to
10 cm behind it). ``--object-scale S`` makes every object S times as large (its mesh, clouds, views
and the convex pieces it is judged on) to see how the planner fares on smaller or larger objects
than the sets hold. ``--support`` stands every object on a table, in one of its stable poses
(trimesh's ``compute_stable_poses``, drawn by their probability, seeded per object), sees the
single views from cameras 20–70° above the table, and gives each row the table as
``support_plane`` (in the cloud's frame) except the ``_blind`` rows, which plan as if there were
none; every row then also reports the share of its grasps whose motion as the judge plays it
(pregrasp, the way, grasp, squeeze) stays within 1 mm above the true table. Each row plans ``--num`` grasps with ``plan_grasp`` (the shipped CVAE, the NLP)
and a row's own settings:

- ``complete``: complete clouds, verified in MuJoCo, one worker;
- ``complete_told``: the same, told that the cloud is complete (``view="complete"``) instead of
  deciding it (``view="auto"``): what a wrong decision costs;
- ``complete_noverify``: the same without verification;
- ``complete_w2``: verified, two workers;
- ``single``: single views, verified, one worker;
- ``complete_blind``, ``single_blind`` (with ``--support`` only): ``complete`` and ``single`` not
  told of the table.

The returned grasps are taken to the mesh frame and judged there (fc setting, the object's own
convex pieces). Figures per row: judged success of the returned grasps (and of those the
planner calls verified), the share within 1 mm of the true mesh (coal penetration depth), seconds
per stage (summed over objects) and per returned grasp, IPOPT iterations per refined grasp,
candidates processed (refined, and replayed if ok) per returned grasp.
``--json`` also records every returned grasp's verdict on the true mesh, by object;
``--save-grasps DIR`` writes the returned grasps of each row and object, in the mesh frame, as
``DIR/ROW/OBJECT.npz``.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROWS = {
    "complete": {"input": "complete", "verify": "mujoco", "workers": 1},
    "complete_told": {"input": "complete", "verify": "mujoco", "workers": 1, "view": "complete"},
    "complete_noverify": {"input": "complete", "verify": None, "workers": 1},
    "complete_w2": {"input": "complete", "verify": "mujoco", "workers": 2},
    "single": {"input": "single", "verify": "mujoco", "workers": 1},
    "complete_blind": {"input": "complete", "verify": "mujoco", "workers": 1, "blind": True},
    "single_blind": {"input": "single", "verify": "mujoco", "workers": 1, "blind": True},
}
DEFAULT_ROWS = ("complete", "complete_told", "complete_noverify", "single", "complete_w2")


def random_rigid(rng):
    from optigrasp.rotations import quat_to_matrix, random_quat

    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(random_quat(rng))
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def flying_pixels(view, camera, share: float, rng) -> np.ndarray:
    """Mixed pixels at the view's outline: ``share`` of the background pixels beside a seen one
    return a depth between that one's and 10 cm behind it (cloud frame, as ``view.points``)."""
    f = camera.focal_px
    cam = view.points + view.centroid  # the camera frame
    u = np.floor(f * cam[:, 0] / cam[:, 2] + camera.width / 2).astype(int)
    v = np.floor(f * cam[:, 1] / cam[:, 2] + camera.height / 2).astype(int)
    depth = np.full((camera.height + 2, camera.width + 2), np.nan)
    depth[v + 1, u + 1] = cam[:, 2]
    rows, cols, edge = [], [], []
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):  # background pixels beside a seen one
        nb = depth[1 + dv : camera.height + 1 + dv, 1 + du : camera.width + 1 + du]
        r, c = np.nonzero(np.isnan(depth[1:-1, 1:-1]) & ~np.isnan(nb))
        rows.append(r), cols.append(c), edge.append(nb[r, c])
    r, c, z_edge = np.concatenate(rows), np.concatenate(cols), np.concatenate(edge)
    _, first = np.unique(r * camera.width + c, return_index=True)
    pick = rng.permutation(first)[: round(share * len(first))]
    z = z_edge[pick] + rng.uniform(0.0, 0.10, len(pick))
    return camera.pixel_rays()[r[pick] * camera.width + c[pick]] * z[:, None] - view.centroid


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--objects", default="validation")
    parser.add_argument("--stride", type=int, default=4, help="every k-th object of the set")
    parser.add_argument("--num", type=int, default=4, help="grasps per plan_grasp call")
    parser.add_argument("--rows", default=",".join(DEFAULT_ROWS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--judge-workers", type=int, default=2, help="processes for judging on the true mesh (not timed)")
    parser.add_argument("--refine-set", action="append", default=[], metavar="NAME=JSON", help="a RefineConfig field for every row, over PlanConfig's default refine_fields")
    parser.add_argument("--plan-set", action="append", default=[], metavar="NAME=JSON", help="a PlanConfig field (not refine_fields) for every row")
    parser.add_argument("--depth-noise", type=float, default=0.0, metavar="M", help="standard deviation of the single views' depth noise, m")
    parser.add_argument("--cloud-noise", type=float, default=0.0, metavar="M", help="standard deviation of isotropic noise on the complete clouds' points, m")
    parser.add_argument("--stray", type=float, default=0.0, metavar="F",
                        help="add F × N stray points to every cloud, uniform in its bounding box grown by 2 cm")
    parser.add_argument("--flying", type=float, default=0.0, metavar="F",
                        help="share of the background pixels beside each single view's outline that return a depth up to 10 cm behind it")
    parser.add_argument("--object-scale", type=float, default=1.0, metavar="S", help="make every object S times as large (clouds, views and the judged geometry)")
    parser.add_argument("--support", action="store_true", help="every object on a table in a stable pose; the rows are told of it (but the _blind ones)")
    parser.add_argument("--json", type=pathlib.Path)
    parser.add_argument("--save-grasps", type=pathlib.Path, metavar="DIR", help="write each row's returned grasps (mesh frame) as DIR/ROW/OBJECT.npz")
    args = parser.parse_args()
    for flag, value, high in (("--depth-noise", args.depth_noise, 0.02), ("--cloud-noise", args.cloud_noise, 0.02),
                              ("--stray", args.stray, 1.0), ("--flying", args.flying, 1.0)):
        if not 0 <= value <= high:
            parser.error(f"{flag} must be in [0, {high:g}]; got {value:g}")
    if not 0.3 <= args.object_scale <= 3:
        parser.error(f"--object-scale must be in [0.3, 3]; got {args.object_scale:g}")
    rows = [r for r in args.rows.split(",") if r]
    unknown = sorted(set(rows) - set(ROWS))
    if unknown:
        parser.error(f"unknown rows {unknown}; rows: {', '.join(ROWS)}")
    if not args.support and any(ROWS[r].get("blind") for r in rows):
        parser.error("the _blind rows need --support (without a table every row is blind)")

    import torch

    torch.set_num_threads(1)
    import trimesh

    from optigrasp import PlanConfig, load_hand, plan_grasp
    from optigrasp.evaluation.judge import judge
    from optigrasp.objects import load_object, object_path, resolve_object_names
    from optigrasp.provenance import provenance
    from optigrasp.support import SupportPlane
    from optigrasp.views import CameraConfig, partial_view

    hand = load_hand(args.hand)
    def fields(items):  # NAME=JSON items as a dict
        return {name: json.loads(value) for name, _, value in (item.partition("=") for item in items)}

    # the defaults, --refine-set and --plan-set over them
    refine_fields = {**dict(PlanConfig().refine_fields), **fields(args.refine_set)}
    plan_config = PlanConfig(refine_fields=tuple(refine_fields.items()), **fields(args.plan_set))
    names = resolve_object_names(args.objects)[:: args.stride]
    inputs = {}
    for i, name in enumerate(names):
        rng = np.random.default_rng([args.seed, i])
        mesh = trimesh.load(object_path(name), force="mesh")
        mesh.apply_scale(args.object_scale)
        points = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=int(rng.integers(2**31)))[0])
        M = random_rigid(rng)
        camera = CameraConfig(depth_noise_m=args.depth_noise)
        table, up = None, None
        if args.support:  # a stable pose on a table (z = 0 after its transform), seeded per object
            table_rng = np.random.default_rng([args.seed, i, 5])
            poses, probability = mesh.compute_stable_poses()
            pose = poses[table_rng.choice(len(poses), p=probability / probability.sum())]
            table = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0).transformed(np.linalg.inv(pose))  # in the mesh frame
            elevation, azimuth = np.radians(table_rng.uniform(20, 70)), table_rng.uniform(0, 2 * np.pi)
            up = pose[:3, :3].T @ [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        view = partial_view(mesh, seed=int(rng.integers(2**31)), config=camera, direction=up)
        clouds = {"complete": points @ M[:3, :3].T + M[:3, 3], "single": view.points}
        if args.cloud_noise > 0:  # as a cloud fused from several views
            clouds["complete"] = clouds["complete"] + np.random.default_rng([args.seed, i, 4]).normal(scale=args.cloud_noise, size=points.shape)
        if args.flying > 0:
            clouds["single"] = np.concatenate([view.points, flying_pixels(view, camera, args.flying, np.random.default_rng([args.seed, i, 3]))])
        if args.stray > 0:  # stray points (segmentation leftovers, flying pixels), seeded per object and input
            for k, (kind, pts) in enumerate(clouds.items()):
                stray_rng = np.random.default_rng([args.seed, i, k + 1])
                lo, hi = pts.min(axis=0) - 0.02, pts.max(axis=0) + 0.02
                clouds[kind] = np.concatenate([pts, stray_rng.uniform(lo, hi, (round(args.stray * len(pts)), 3))])
        inputs[name] = {"complete": (clouds["complete"], np.linalg.inv(M)), "single": (clouds["single"], view.cloud_to_object), "table": table}
    # warm-up: load the prior and build the refinement problem outside every row's time
    plan_grasp(inputs[names[0]]["complete"][0], hand=hand, num_grasps=1, verify=None, seed=args.seed)
    results = {}
    for row in rows:
        spec = ROWS[row]
        rec = {"success": [], "verified": [], "pen_mm": [], "failure": [], "contacts": [], "seconds": {}, "returned": 0, "ipopt": [], "decided_partial": 0, "by_object": {}, "processed": 0,
               "table_mm": [], "rejected": 0}
        t_row = time.perf_counter()
        for name in names:
            cloud, to_mesh = inputs[name][spec["input"]]
            table = inputs[name]["table"]
            told = table.transformed(np.linalg.inv(to_mesh)).coefficients if table is not None and not spec.get("blind") else None
            g = plan_grasp(cloud, hand=hand, num_grasps=args.num, verify=spec["verify"], workers=spec["workers"], seed=args.seed,
                           view=spec.get("view", "auto"), config=plan_config, support_plane=told)
            rec["rejected"] += g.meta["support_rejected"]
            for k, v in g.meta["seconds"].items():
                rec["seconds"][k] = rec["seconds"].get(k, 0.0) + v
            if g.meta["ipopt_iterations_mean"] is not None:
                rec["ipopt"].append(g.meta["ipopt_iterations_mean"])
            rec["decided_partial"] += g.meta["view"]["decided"] == "partial"
            rec["processed"] += g.meta["candidates_processed"]
            rec["returned"] += len(g)
            if len(g):
                in_mesh = g.transformed(to_mesh)
                if args.save_grasps:
                    (args.save_grasps / row).mkdir(parents=True, exist_ok=True)
                    in_mesh.save(args.save_grasps / row / f"{name}.npz")
                truth = load_object(name) if args.object_scale == 1 else load_object(name).scaled(args.object_scale)
                v = judge(hand, truth, in_mesh, workers=args.judge_workers)
                rec["success"].extend(v.success.tolist())
                rec["verified"].extend((g.status == "verified").tolist())
                rec["pen_mm"].extend(v.penetration_depth_mm.tolist())
                rec["failure"].extend(v.failure.tolist())
                rec["contacts"].extend(v.contact_count_squeezed.tolist())
                if table is not None:
                    rec["table_mm"].extend((1000 * table.motion_clearance(hand, in_mesh)).tolist())
                rec["by_object"][name] = {"status": g.status.tolist(), "success": v.success.tolist(), "failure": v.failure.tolist(),
                                          "pen_mm": v.penetration_depth_mm.tolist(), "table_mm": rec["table_mm"][-len(g):] if table is not None else None}
            print(f"{row:18s} {name:14s} {len(g)} grasps, true-mesh success {np.mean(v.success) if len(g) else 0:4.0%}, "
                  f"{g.meta['seconds']['total']:.2f} s", flush=True)
        success, verified, pen = np.array(rec["success"]), np.array(rec["verified"]), np.array(rec["pen_mm"])
        failure, contacts = np.array(rec["failure"], dtype=str), np.array(rec["contacts"], dtype=float)
        lost = verified & ~success  # verified on the cloud's geometry, failed on the true mesh
        results[row] = {
            **spec, "objects": len(names), "returned": rec["returned"],
            "success": float(success.mean()) if len(success) else None,
            "success_of_verified": float(success[verified].mean()) if verified.any() else None,
            "verified_share": float(verified.mean()) if len(verified) else None,
            "within_1mm": float(np.mean(pen <= 1.0)) if len(pen) else None,
            "seconds": rec["seconds"], "seconds_per_returned_grasp": rec["seconds"].get("total", 0.0) / max(1, rec["returned"]),
            "ipopt_iterations_mean": float(np.mean(rec["ipopt"])) if rec["ipopt"] else None,
            # candidates refined (and replayed if ok) per grasp returned: the work, whatever the machine's speed
            "candidates_per_returned_grasp": rec["processed"] / max(1, rec["returned"]),
            "decided_partial": rec["decided_partial"], "wall_seconds": time.perf_counter() - t_row,
            # why verified grasps fail on the true mesh, and how many bodies touch it after the squeeze
            "verified_failures": {str(k): int(n) for k, n in zip(*np.unique(failure[lost], return_counts=True))},
            "contacts_squeezed_verified_success": float(np.nanmean(contacts[verified & success])) if (verified & success).any() else None,
            "contacts_squeezed_verified_failed": float(np.nanmean(contacts[lost])) if lost.any() else None,
            "by_object": rec["by_object"],
            # with --support: the grasps whose motion stays within 1 mm above the true table, and the candidates dropped below it
            "above_table": float(np.mean(np.array(rec["table_mm"]) >= -1.0)) if rec["table_mm"] else None,
            "support_rejected": rec["rejected"],
        }
    print()
    print(f"{'row':18s} {'grasps':>6s} {'success':>8s} {'of verified':>11s} {'≤1 mm':>6s} {'s/grasp':>8s} {'ipopt':>6s} {'cand/g':>6s}  seconds per stage (all objects)")
    fmt = lambda v, f: (f % v) if v is not None else "—"  # noqa: E731
    for row, r in results.items():
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["seconds"].items() if k != "total")
        print(f"{row:18s} {r['returned']:6d} {fmt(r['success'] and 100 * r['success'], '%7.1f%%')} {fmt(r['success_of_verified'] and 100 * r['success_of_verified'], '%10.1f%%')} "
              f"{fmt(r['within_1mm'] and 100 * r['within_1mm'], '%5.1f%%')} {r['seconds_per_returned_grasp']:8.3f} {fmt(r['ipopt_iterations_mean'], '%6.1f')} {r['candidates_per_returned_grasp']:6.2f}  {stages}")
    print()
    if args.support:
        print("with the table: grasps whose motion stays within 1 mm above it; candidates dropped below it")
        for row, r in results.items():
            print(f"{row:18s} {fmt(r['above_table'] is not None and 100 * r['above_table'], '%5.1f%%')} above; {r['support_rejected']} dropped")
        print()
    print("verified grasps that fail on the true mesh, by reason; bodies touching the true mesh after the squeeze (held / failed):")
    for row, r in results.items():
        reasons = ", ".join(f"{k} {n}" for k, n in r["verified_failures"].items()) or "none"
        print(f"{row:18s} {reasons}; contacts {fmt(r['contacts_squeezed_verified_success'], '%.1f')} / {fmt(r['contacts_squeezed_verified_failed'], '%.1f')}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": results, "objects": names, "argv": sys.argv[1:], "provenance": provenance()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
