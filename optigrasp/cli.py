"""The ``optigrasp`` command.

Every failure caused by the user's input prints one line ``optigrasp: error: ...`` on stderr
and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import sys

__all__ = ["main"]

from optigrasp.errors import OptigraspError
from optigrasp.planner import COMPLETIONS, REFINERS

log = logging.getLogger("optigrasp")


class _Parser(argparse.ArgumentParser):
    """argparse with the command's one-line errors (``optigrasp: error: ...``, exit status 2)."""

    def error(self, message):
        self.exit(2, f"optigrasp: error: {self.prog.removeprefix('optigrasp ')}: {message}\n")


class _UsageError(OptigraspError):
    """A command given without what it needs (reported like every input error: one line, status 2)."""


def _cmd_demo(args) -> int:
    import numpy as np
    import trimesh

    from optigrasp.evaluation.judge import judge
    from optigrasp.evaluation.render import render_grid, save_png
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object, object_info, object_names, object_path
    from optigrasp.planner import plan_grasp
    from optigrasp.views import partial_view

    name = args.object or object_names("validation")[0]
    object_info(name)  # an unknown name fails here, before any work
    mesh = trimesh.load(object_path(name), force="mesh")
    if args.view == "single":
        view = partial_view(mesh, seed=args.seed)
        cloud, to_mesh = view.points, view.cloud_to_object
        what = f"one depth view ({len(cloud)} points, camera frame)"
    else:
        cloud, to_mesh = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=args.seed)[0]), np.eye(4)
        what = "2048 surface samples"
    hand = load_hand(args.hand)
    print(f"planning {args.num} {hand.name} grasps for {name} from {what}")
    say = lambda line: print(f"  {line}", file=sys.stderr, flush=True)  # noqa: E731
    grasps = plan_grasp(cloud, hand=hand, num_grasps=args.num, view="partial" if args.view == "single" else "complete",
                        completion=args.completion, seed=args.seed, workers=args.workers, progress=say)
    on_mesh = grasps.transformed(to_mesh)  # from the cloud's frame to the mesh's
    obj = load_object(name)
    verdict = judge(hand, obj, on_mesh, workers=args.workers)
    print(f"{'#':>3} {'planner says':>22} {'true mesh':>10} {'pen mm':>7} {'grip':>6}")
    for i in range(len(grasps)):
        print(f"{i:3d} {grasps.status[i]:>22} {'success' if verdict.success[i] else verdict.failure[i]:>10} "
              f"{verdict.penetration_depth_mm[i]:7.2f} {-grasps.score[i]:6.3f}")
    seconds = grasps.meta["seconds"]
    print(f"judged on the true mesh: {int(verdict.success.sum())}/{len(grasps)} succeed; planning took {seconds['total']:.1f} s "
          f"({', '.join(f'{k} {v:.2f}' for k, v in seconds.items() if k != 'total')})")
    if len(grasps):
        image = render_grid(hand, obj, on_mesh, 4, 2, args.width, args.height)
        print(f"picture of the best {min(len(grasps), 4)}: {save_png(image, pathlib.Path(args.out) / f'{name}.png')}")
    return 0


def _cmd_hands(args) -> int:
    from optigrasp.hands import known_hands, load_hand

    if args.action == "list":
        for name in known_hands():
            print(name)
        return 0
    if args.name is None:
        raise _UsageError(f"hands {args.action}: give a hand name: " + ", ".join(known_hands()))
    hand = load_hand(args.name)
    if args.action == "show":
        print(hand.summary())
        return 0
    from optigrasp.contacts import generate_contact_candidates
    from optigrasp.hands import metadata_path

    points = generate_contact_candidates(hand, n_points=args.n_points, seed=args.seed)
    if args.write:
        path = metadata_path(args.name)
        md = json.loads(path.read_text())
        md["contact_points"] = {
            "generator": {"command": f"optigrasp hands contacts {args.name} --n-points {args.n_points} --seed {args.seed} --write"},
            "points": points,
        }
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(_dump_metadata(md))
        os.replace(tmp, path)
        print(f"wrote {len(points)} contact points to {path}")
    else:
        print(json.dumps(points, indent=1))
    return 0


def _dump_metadata(md: dict) -> str:
    # One contact point per line keeps the metadata files readable and their diffs small.
    points = md.get("contact_points", {}).get("points")
    if points is None:
        return json.dumps(md, indent=2) + "\n"
    body = dict(md)
    body["contact_points"] = dict(md["contact_points"], points="@POINTS@")
    text = json.dumps(body, indent=2)
    rows = ",\n".join("      " + json.dumps(p) for p in points)
    return text.replace('"@POINTS@"', "[\n" + rows + "\n    ]") + "\n"


def _cmd_objects(args) -> int:
    from optigrasp.objects import SET_NAMES, object_names, object_path

    if args.action == "list":
        sets = {name: object_names(name) for name in SET_NAMES}
        if args.json:
            print(json.dumps(sets))
        else:
            for name, members in sets.items():
                print(f"{name} ({len(members)}): {' '.join(members)}")
        return 0
    if not args.name:
        raise _UsageError("objects path: give an object name (`optigrasp objects list` prints them)")
    print(object_path(args.name))
    return 0


def _object_geometry(spec: str):
    """An ObjectGeometry from a mesh path or the name of a bundled object."""
    from optigrasp.geometry import ObjectGeometry
    from optigrasp.objects import load_object, object_sets

    if spec in object_sets()["objects"]:
        return load_object(spec), spec
    return ObjectGeometry.from_mesh(spec), spec


def _load_grasps(path: str, hand_name: str | None):
    from optigrasp.errors import InvalidGraspFile
    from optigrasp.grasps import GraspSet
    from optigrasp.hands import load_hand

    grasps = GraspSet.load(path)
    hand = load_hand(hand_name or grasps.hand)
    if grasps.hand != hand.name:
        raise InvalidGraspFile(f"{path} holds grasps of hand {grasps.hand!r}, not {hand.name!r}")
    return grasps, hand


def _cmd_eval(args) -> int:
    import numpy as np

    from optigrasp.evaluation.judge import JudgeConfig, judge

    grasps, hand = _load_grasps(args.grasps, args.hand)
    obj, obj_spec = _object_geometry(args.object)
    result = judge(hand, obj, grasps, JudgeConfig(setting=args.setting), workers=args.workers, progress=not args.json and sys.stderr.isatty())
    src = pathlib.Path(args.grasps).with_suffix("")
    out_path = result.save(args.out or src.parent / f"{src.name}.{obj.name}.judge.npz")  # one file per object judged on
    summary = result.summary()
    if args.json:
        print(json.dumps(dict(summary, results=str(out_path))))
        return 0
    print(f"{len(grasps)} grasps of {hand.name} on {obj_spec} ({args.setting} setting)")
    print(f"{'#':>4} {'ok':>3} {'fail':>20} {'move mm':>8} {'turn °':>7} {'pen mm':>7} {'vol cm³':>8} {'self mm':>8} {'eps*':>6} {'links*':>6}")
    for i in range(len(result)):
        links = result.contact_count_squeezed[i]
        print(
            f"{i:4d} {'yes' if result.success[i] else 'no':>3} {result.failure[i]:>20} {1e3 * result.object_translation_m[i]:8.1f} "
            f"{result.object_rotation_deg[i]:7.1f} {result.penetration_depth_mm[i]:7.2f} {result.penetration_volume_cm3[i, 0]:8.3f} "
            f"{result.self_penetration_mm[i]:8.2f} {result.epsilon_squeezed[i]:6.3f} {'—' if np.isnan(links) else int(links):>6}"
        )
    print("* at the squeezed posture the simulation reached (before the first push); pen, vol and self at the grasp posture")
    print(
        f"success {100 * summary['success_rate']:.1f} %; penetration max {summary['penetration_depth_mm_max']:.2f} mm, "
        f"mean {summary['penetration_depth_mm_mean']:.2f} mm; ε* mean {summary['epsilon_squeezed_mean']:.3f}; "
        f"{summary['seconds_per_grasp']:.2f} s per grasp"
    )
    print(f"per-grasp results: {out_path}")
    return 0


def _refine_fields(args) -> dict:
    """The RefineConfig fields of ``--config FILE`` (JSON of RefineConfig fields) and ``--set
    NAME=VALUE``, checked (a bad field or value raises InvalidConfig before any file is read)."""
    from optigrasp.errors import InvalidConfig
    from optigrasp.solvers.config import RefineConfig

    fields = {}
    if args.config:
        try:
            fields = json.loads(pathlib.Path(args.config).read_text())
        except OSError as e:
            raise InvalidConfig(f"cannot read the config file {args.config}: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise InvalidConfig(f"the config file {args.config} is not JSON: {e}") from None
        if not isinstance(fields, dict):
            raise InvalidConfig(f"the config file {args.config} must hold a JSON object of RefineConfig fields")
    for item in args.set:
        name, eq, value = item.partition("=")
        if not eq or not name:
            raise InvalidConfig(f"--set takes NAME=VALUE; got {item!r}")
        try:
            fields[name] = json.loads(value)
        except json.JSONDecodeError:
            fields[name] = value  # a bare word, e.g. squeeze=delta
    RefineConfig.from_dict(fields)
    return fields


def _cmd_refine(args) -> int:
    import numpy as np

    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import refine

    fields = _refine_fields(args)
    grasps, hand = _load_grasps(args.grasps, args.hand)
    config = RefineConfig.for_hand(hand, fields)  # the hand's defaults, the given fields over them
    obj, obj_spec = _object_geometry(args.object)
    result = refine(hand, obj, grasps, config, workers=args.workers, progress=not args.json and sys.stderr.isatty())
    src = pathlib.Path(args.grasps).with_suffix("")
    out_path = result.grasps.save(args.out or src.parent / f"{src.name}.refined.npz")
    summary = dict(result.summary(), output=str(out_path))
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"{len(result)} grasps of {hand.name} on {obj_spec} refined")
    print(f"{'#':>4} {'status':>13} {'pen before':>10} {'pen mm':>7} {'self mm':>8} {'grip':>6} {'outer':>5} {'ipopt':>5} {'s':>6}")
    for i in range(len(result)):
        print(
            f"{i:4d} {result.status[i]:>13} {1e3 * result.penetration_before[i]:10.2f} {1e3 * result.penetration[i]:7.2f} "
            f"{1e3 * result.self_penetration[i]:8.2f} {result.grip_residual[i]:6.3f} {result.outer_iterations[i]:5d} "
            f"{result.inner_iterations[i]:5d} {result.seconds[i]:6.3f}"
        )
    print(f"ok {100 * summary['ok_rate']:.1f} %; penetration max {summary['penetration_mm_max']:.2f} mm; "
          f"{summary['seconds_median']:.3f} s per grasp (median), {np.mean(result.inner_iterations):.1f} IPOPT iterations")
    print(f"refined grasps: {out_path}")
    return 0


def _cmd_render(args) -> int:
    from optigrasp.errors import InvalidGraspFile
    from optigrasp.evaluation.render import RenderConfig, render_grasp, render_grid, save_png

    grasps, hand = _load_grasps(args.grasps, args.hand)
    if len(grasps) == 0:
        raise InvalidGraspFile(f"{args.grasps} holds no grasps: nothing to render")
    obj, _ = _object_geometry(args.object)
    if args.grid:
        image = render_grid(hand, obj, grasps, args.grid, 4, args.width, args.height)  # the grid fills WIDTH×HEIGHT
    else:
        if not 0 <= args.index < len(grasps):
            raise InvalidGraspFile(f"--index {args.index} is out of range: the file holds {len(grasps)} grasps")
        image = render_grasp(hand, obj, grasps, args.index, RenderConfig(width=args.width, height=args.height))
    print(save_png(image, args.out))
    return 0


def _cmd_export(args) -> int:
    from optigrasp.evaluation.export import export_dexgraspbench

    grasps, _ = _load_grasps(args.grasps, None)
    paths = export_dexgraspbench(grasps, args.object, args.out, obj_scale=args.scale)
    print(f"wrote {len(paths)} grasp files to {args.out}")
    return 0


def _command_line() -> str | None:
    """The command as typed (recorded with what it makes), when run as ``optigrasp``."""
    import shlex

    return "optigrasp " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv and sys.argv[0].endswith("optigrasp") else None


def _cmd_ablation(args) -> int:
    from optigrasp.evaluation.ablation import QUICK, AblationConfig, run_ablation
    from optigrasp.objects import resolve_object_names

    names = resolve_object_names(args.objects or "validation")
    if args.quick and not args.objects:
        names = names[: QUICK["n_objects"]]
    per_object = args.per_object or (QUICK["per_object"] if args.quick else 8)
    attempts = args.sampling_attempts or (QUICK["sampling_attempts"] if args.quick else 150)
    config = AblationConfig(objects=tuple(names), hand=args.hand, per_object=per_object, sampling_attempts=attempts,
                            seed=args.seed, judge_workers=args.workers)
    say = (lambda line: print(line, file=sys.stderr, flush=True))
    rows = run_ablation(config, args.out, progress=say, command=_command_line())
    for r in rows:
        if r["refine"] in ("none", "learned x2", "nlp", "learned+nlp"):
            fc = "—" if r["fc_success"] is None else f"{100 * r['fc_success']:.1f} %"
            print(f"{r['input']:3s} {r['prior']:9s} {r['refine']:12s} fc {fc:>8s}  ({r['n_grasps']} grasps)")
    print(f"report: {args.out}/ablation.md, ablation.json, success_vs_seconds.png, penetration.png")
    return 0


def _cmd_datagen(args) -> int:
    from optigrasp.evaluation.datagen import run_datagen
    from optigrasp.objects import resolve_object_names

    names = resolve_object_names(args.objects)
    command = _command_line()
    info = run_datagen(
        args.hand, names, args.out, per_object=args.per_object, seed=args.seed, workers=args.workers,
        backend=args.backend, progress=sys.stderr.isatty(), command=command,
    )
    _print_dataset_info(info, json_out=False)
    print(f"wall time {info['seconds']:.0f} s")
    return 0


def _print_dataset_info(info: dict, json_out: bool) -> None:
    import numpy as np

    if json_out:
        print(json.dumps({k: v for k, v in info.items()}))
        return
    print(f"hand {info['hand']}: {info['grasps']} grasps on {info['objects']} objects from {info['attempts']} attempts "
          f"(acceptance {100 * info['acceptance_rate']:.1f} %)")
    print("per taxonomy: " + ", ".join(f"{k} {v}" for k, v in info["per_taxonomy"].items()))
    per_object = sorted(info["per_object"].items(), key=lambda kv: kv[1])
    if per_object:
        counts = np.array([v for _, v in per_object])
        print(f"per object: min {counts.min()} ({per_object[0][0]}), median {int(np.median(counts))}, max {counts.max()} ({per_object[-1][0]})")


def _cmd_dataset(args) -> int:
    from optigrasp.dataset import GraspDataset, pack_dataset

    if args.action == "pack":
        merged = pack_dataset(args.dir)
        print(f"packed {sum(merged.values())} shards of {len(merged)} objects into one shard each")
    info = GraspDataset(args.dir).validate()
    _print_dataset_info(info, args.json)
    return 0


def _cmd_plan(args) -> int:
    import numpy as np

    from optigrasp.planner import plan_grasp

    view = "partial" if args.partial else "complete" if args.complete else "auto"
    say = None if args.json else (lambda line: print(f"optigrasp plan: {line}", file=sys.stderr, flush=True))
    cloud = args.input
    if args.render:  # drawn on what the grasps were planned on (strays dropped, a single view completed): made once
        from optigrasp.planner import planning_cloud

        cloud = planning_cloud(args.input, view=view, completion=args.completion, seed=args.seed, progress=say, support_plane=args.support_plane)
    grasps = plan_grasp(cloud, hand=args.hand, num_grasps=args.num, view=view, completion=args.completion, prior=args.prior,
                        refine=args.refine, verify=None if args.no_verify else "mujoco", seed=args.seed,
                        time_budget_s=args.time_budget, workers=args.workers, progress=say, support_plane=args.support_plane)
    src = pathlib.Path(args.input)
    path = grasps.save(args.out or src.with_name(f"{src.stem}.grasps.npz"))
    if args.render and len(grasps):
        from optigrasp.evaluation.render import render_grid, save_png
        from optigrasp.hands import load_hand

        save_png(render_grid(load_hand(args.hand), cloud.geometry, grasps, 4, 2, 800, 600), args.render)
    meta = grasps.meta
    if args.json:
        print(json.dumps({"output": str(path), "status": grasps.status.tolist(), "score": grasps.score.tolist(),
                          "seconds": meta["seconds"], "view": meta["view"], "stray_points_dropped": meta["stray_points_dropped"],
                          "support_plane": meta["support_plane"], "render": args.render}))
        return 0
    print(f"{len(grasps)} grasps of {meta['hand']} ({meta['view']['decided']} view, prior {meta['prior']}, refine {meta['refine']}, "
          f"verify {meta['verify']}) in {meta['seconds']['total']:.2f} s")
    print(f"{'#':>3} {'status':>24} {'grip':>6}  wrist position (m)")
    for i in range(len(grasps)):
        print(f"{i:3d} {grasps.status[i]:>24} {-grasps.score[i]:6.3f}  {np.array2string(grasps.wrist_pos[i], precision=3)}")
    print("seconds: " + ", ".join(f"{k} {v:.2f}" for k, v in meta["seconds"].items()))
    print(f"grasps: {path}" + (f"; picture: {args.render}" if args.render else ""))
    return 0


def _cmd_train(args) -> int:
    command = _command_line()
    if args.what == "completion":
        return _train_completion(args, command)
    if args.what == "refine":
        return _train_refine(args, command)
    from optigrasp.hands import load_hand
    from optigrasp.prior.cvae import CVAEConfig
    from optigrasp.prior.train import TrainConfig, train_cvae

    hand = load_hand(args.hand)
    dataset = args.dataset or str(__import__("optigrasp.assets", fromlist=["path"]).path("datasets", hand.name))
    weights = _weights(CVAEConfig().weights, args.weight)
    config = CVAEConfig(encoder=args.encoder, latent=args.latent, width=args.width, origin=args.origin, support=args.support, weights=tuple(weights.items()))
    train = TrainConfig(epochs=args.epochs or 60, batch_size=args.batch_size or 128, lr=args.lr, seed=args.seed, fraction=args.fraction, threads=args.threads,
                        kl_warmup_epochs=args.kl_warmup_epochs)
    path = train_cvae(hand, dataset, args.out, config, train, progress=sys.stderr.isatty(), command=command, init=args.init)
    print(f"checkpoint {path} (sidecar {path.with_suffix('.json')})")
    return 0


def _weights(defaults, items) -> dict:
    """The loss weights ``defaults`` with the command line's NAME=NUMBER items over them."""
    weights = dict(defaults)
    for item in items:
        name, eq, value = item.partition("=")
        try:
            weights[name] = float(value) if eq else float("nan")
        except ValueError:
            weights[name] = float("nan")
        if weights[name] != weights[name]:
            raise _UsageError(f"train: --weight takes NAME=NUMBER; got {item!r}")
    return weights


def _train_refine(args, command: str | None) -> int:
    from optigrasp.hands import load_hand
    from optigrasp.prior.refine_net import RefineNetConfig
    from optigrasp.prior.refine_train import RefineTrainConfig, train_refine

    hand = load_hand(args.hand)
    dataset = args.dataset or str(__import__("optigrasp.assets", fromlist=["path"]).path("datasets", hand.name))
    config = RefineNetConfig(weights=tuple(_weights(RefineNetConfig().weights, args.weight).items()))
    train = RefineTrainConfig(epochs=args.epochs or 20, steps_per_epoch=args.steps_per_epoch, batch_size=args.batch_size or 64, lr=args.lr,
                              seed=args.seed, threads=args.threads)
    path = train_refine(hand, dataset, args.out, config, train, prior_checkpoint=args.prior, progress=sys.stderr.isatty(), command=command)
    print(f"checkpoint {path} (sidecar {path.with_suffix('.json')})")
    return 0


def _train_completion(args, command: str | None) -> int:
    from optigrasp.objects import resolve_object_names
    from optigrasp.prior.completion_train import CompletionTrainConfig, ViewConfig, train_completion

    objects = resolve_object_names(args.objects or "train")
    views = ViewConfig(views_per_object=args.views_per_object, seed=args.seed)
    train = CompletionTrainConfig(epochs=args.epochs or 25, batch_size=args.batch_size or 32, lr=args.lr, seed=args.seed, threads=args.threads)
    path = train_completion(args.out, objects, views=views, train=train, progress=sys.stderr.isatty(), command=command, init=args.init)
    print(f"checkpoint {path} (sidecar {path.with_suffix('.json')})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="optigrasp", description="Dexterous grasp planning for multi-finger hands.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="plan grasps for a bundled object from one depth view, judge them on its true mesh, draw the best")
    p.add_argument("--object", help="a bundled object (default: the first validation object)")
    p.add_argument("--hand", default="allegro")
    p.add_argument("--num", type=_positive_int, default=4, help="grasps to plan (default 4)")
    p.add_argument("--view", choices=["single", "complete"], default="single", help="one depth view (default) or the whole surface")
    p.add_argument("--completion", choices=COMPLETIONS, default="learned",
                   help="how the single view is completed (default: the learned network)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--out", default="optigrasp-demo", help="folder for the picture (default: optigrasp-demo)")
    p.add_argument("--width", type=_positive_int, default=800)
    p.add_argument("--height", type=_positive_int, default=600)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("hands", help="list hands, show one, or generate its contact candidate points")
    p.add_argument("action", choices=["list", "show", "contacts"])
    p.add_argument("name", nargs="?")
    p.add_argument("--n-points", type=_positive_int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", action="store_true", help="store the points in assets/hands/NAME.json")
    p.set_defaults(func=_cmd_hands)

    p = sub.add_parser("objects", help="list the object sets, or print the mesh file of one object")
    p.add_argument("action", choices=["list", "path"])
    p.add_argument("name", nargs="?")
    p.add_argument("--json", action="store_true", help='with list: {"train": [...], "validation": [...]}')
    p.set_defaults(func=_cmd_objects)

    p = sub.add_parser("eval", help="judge grasps in MuJoCo (docs/protocol.md) and print their metrics")
    p.add_argument("grasps", help="a grasp file (.npz)")
    p.add_argument("--object", required=True, help="the object's mesh file, or the name of a bundled object")
    p.add_argument("--hand", help="hand name (default: the one in the grasp file)")
    p.add_argument("--setting", choices=["fc", "seed"], default="fc")
    p.add_argument("--out", help="per-grasp results file (default: GRASPS.OBJECT.judge.npz beside the input)")
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--json", action="store_true", help="print one JSON line of aggregates")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("refine", help="refine grasps by the NLP (penetration-free, in contact, with pregrasp and squeeze)")
    p.add_argument("grasps", help="a grasp file (.npz), grasps in the object's frame")
    p.add_argument("--object", required=True, help="the object's mesh file, or the name of a bundled object")
    p.add_argument("--hand", help="hand name (default: the one in the grasp file)")
    p.add_argument("--out", help="grasp file to write (default: GRASPS.refined.npz beside the input)")
    p.add_argument("--config", help="JSON file of RefineConfig fields (the others keep the hand's defaults)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="one RefineConfig field (JSON value); repeatable, after --config")
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--json", action="store_true", help="print one JSON line of aggregates")
    p.set_defaults(func=_cmd_refine)

    p = sub.add_parser("render", help="picture of a grasp (or a grid of grasps) on its object")
    p.add_argument("grasps")
    p.add_argument("--object", required=True)
    p.add_argument("--hand")
    p.add_argument("--out", required=True, help="PNG file to write")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--index", type=int, default=0)
    group.add_argument("--grid", type=_positive_int, help="the first N grasps in a grid")
    p.add_argument("--width", type=_positive_int, default=800)
    p.add_argument("--height", type=_positive_int, default=600)
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("export", help="write grasps in DexGraspBench's format (one .npz per grasp)")
    p.add_argument("grasps")
    p.add_argument("--object", required=True, help="obj_path to record (DexGraspBench's object folder)")
    p.add_argument("--scale", type=float, default=1.0, help="obj_scale to record")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("datagen", help="generate (or continue) a grasp dataset in MuJoCo; resumable")
    p.add_argument("--hand", default="allegro")
    p.add_argument("--objects", required=True, help="a set name (train, validation) or comma-separated object names")
    p.add_argument("--per-object", type=_positive_int, required=True, help="accepted grasps wanted per object")
    p.add_argument("--out", required=True, help="dataset folder (created, or continued)")
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=["local", "ray"], default="local")
    p.set_defaults(func=_cmd_datagen)

    p = sub.add_parser("dataset", help="validate a grasp dataset and print its counts, or pack its shards")
    p.add_argument("action", choices=["info", "pack"])
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_dataset)

    p = sub.add_parser("plan", help="plan grasps for a point cloud (file: .npy, .ply, .pcd, .xyz, or a mesh's surface)")
    p.add_argument("input", help="the cloud file, in metres")
    p.add_argument("--hand", default="allegro")
    p.add_argument("--num", type=_positive_int, default=8, help="grasps to return (default 8)")
    p.add_argument("--out", help="grasp file to write (default: INPUT.grasps.npz beside the input)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--partial", action="store_true", help="the cloud is a single view")
    group.add_argument("--complete", action="store_true", help="the cloud covers the whole object")
    p.add_argument("--completion", choices=COMPLETIONS, default="learned",
                   help="how a single view (camera frame, z away from the camera) is completed (default: the learned network)")
    p.add_argument("--prior", choices=["cvae", "sampling"], default="cvae")
    p.add_argument("--refine", choices=list(REFINERS), default="nlp")
    p.add_argument("--no-verify", action="store_true", help="skip the MuJoCo check of each grasp")
    p.add_argument("--time-budget", type=_positive_float, help="seconds after which no new candidates are started")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--support-plane", type=_plane, metavar="A,B,C,D",
                   help="the table under the object, a x + b y + c z + d = 0 in the cloud's frame, (a, b, c) toward the object: "
                        "the hand stays above it")
    p.add_argument("--render", metavar="PNG", help="also write a picture of the best grasps on what they were planned on "
                   "(the cloud without its stray points; a single view completed)")
    p.add_argument("--json", action="store_true", help="print one JSON line (no progress)")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("ablation", help="learned against optimized refinement: both priors, every refinement, GT/PC/PO inputs; "
                       "judged on the true meshes; resumable")
    p.add_argument("--quick", action="store_true", help="three validation objects, 4 grasps each (about 10 minutes)")
    p.add_argument("--objects", help="a set name or comma-separated object names (default: validation)")
    p.add_argument("--hand", default="allegro")
    p.add_argument("--per-object", type=_positive_int, help="grasps per prior, object and input (default 8; --quick 4)")
    p.add_argument("--sampling-attempts", type=_positive_int, help="attempts of the sampling baseline per object and input (default 150; --quick 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=_positive_int, default=1, help="judge processes")
    p.add_argument("--out", required=True, help="report folder (created, or resumed)")
    p.set_defaults(func=_cmd_ablation)

    p = sub.add_parser("train", help="train a learned part (cvae: the grasp CVAE; completion: the point completion network; "
                       "refine: the learned refinement network); resumable")
    p.add_argument("what", choices=["cvae", "completion", "refine"])
    p.add_argument("--hand", default="allegro", help="cvae, refine: the hand")
    p.add_argument("--dataset", help="cvae: grasp dataset folder; refine: the dataset whose objects it trains on (default: the bundled one of the hand)")
    p.add_argument("--objects", help="completion: an object set or comma-separated names (default: train)")
    p.add_argument("--views-per-object", type=_positive_int, default=24, help="completion: depth views made of each object")
    p.add_argument("--out", required=True, help="run folder (created, or resumed)")
    p.add_argument("--epochs", type=_positive_int, help="default: 60 (cvae), 25 (completion), 20 (refine)")
    p.add_argument("--batch-size", type=_positive_int, help="default: 128 (cvae), 32 (completion), 64 (refine)")
    p.add_argument("--steps-per-epoch", type=_positive_int, default=100, help="refine: optimizer steps per epoch")
    p.add_argument("--prior", help="refine: the CVAE checkpoint whose samples it learns to refine (default: the shipped one)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fraction", type=float, default=1.0, help="share of each object's grasps to train on")
    p.add_argument("--encoder", choices=["bps", "pointnet"], default="bps")
    p.add_argument("--latent", type=_positive_int, default=4)
    p.add_argument("--width", type=_positive_int, default=256, help="cvae: hidden width of the grasp encoder and decoder")
    p.add_argument("--origin", choices=["wrist", "contacts"], default="wrist",
                   help="cvae: the point whose translation the grasp vector holds (contacts: the contact candidates' centre)")
    p.add_argument("--support", action="store_true",
                   help="cvae: the model also reads a support plane (a table under the object) and learns the grasps it leaves")
    p.add_argument("--threads", type=_positive_int, default=2)
    p.add_argument("--weight", action="append", default=[], metavar="LOSS=W", help="a loss weight (cvae: kl, hand, joint, contact_h2o, contact_o2h, penetration, sample_penetration, sample_contact, sample_support; "
                   "refine: contact, penetration, distance); repeatable")
    p.add_argument("--init", help="cvae, completion: start from the weights of this checkpoint of the same kind and sizes (fine-tuning)")
    p.add_argument("--kl-warmup-epochs", type=int, default=5, help="epochs over which the KL weight ramps up (0 when fine-tuning)")
    p.set_defaults(func=_cmd_train)
    return parser


def _positive(kind):
    """An argparse type: a number of ``kind`` (int or float) that must be positive."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'a whole number' if kind is int else 'a number'}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be at least 1, not {value}" if kind is int else f"must be > 0, not {text}")
        return value

    return parse


_positive_int, _positive_float = _positive(int), _positive(float)


def _plane(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not four numbers A,B,C,D") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"{text!r} is not four numbers A,B,C,D (a x + b y + c z + d = 0)")
    return values


def main(argv: list[str] | None = None) -> int:
    # Offscreen rendering needs a GL backend chosen before MuJoCo is imported; EGL works on
    # machines without a display. A user's own MUJOCO_GL is kept.
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    try:
        code = args.func(args)
        sys.stdout.flush()  # output still buffered meets a closed pipe here, not at exit (status 120)
        return code
    except OptigraspError as e:
        print(f"optigrasp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("optigrasp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into e.g. `head`, which stopped reading: not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
    except OSError as e:  # a file that cannot be read or written: the input's fault, named
        where = f": {e.filename}" if e.filename else ""
        print(f"optigrasp: error: {e.strerror or e}{where}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
