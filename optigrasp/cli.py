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

log = logging.getLogger("optigrasp")


def _cmd_demo(args) -> int:
    import numpy as np

    from optigrasp.evaluation.render import RenderConfig, render_hand, save_png
    from optigrasp.hands import known_hands, load_hand

    out = pathlib.Path(args.out)
    names = [args.hand] if args.hand else known_hands()
    for name in names:
        hand = load_hand(name)
        print(hand.summary())
        joints = hand.clip_joints(hand.open_posture + 0.35 * hand.closing)
        image = render_hand(hand, np.zeros(3), np.array([1.0, 0, 0, 0]), joints, RenderConfig(width=args.width, height=args.height))
        path = save_png(image, out / f"{name}.png")
        print(f"  picture    {path}")
    return 0


def _cmd_hands(args) -> int:
    from optigrasp.hands import known_hands, load_hand

    if args.action == "list":
        for name in known_hands():
            print(name)
        return 0
    if args.name is None:
        raise SystemExit("optigrasp: error: give a hand name: " + ", ".join(known_hands()))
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
        raise SystemExit("optigrasp: error: give an object name (`optigrasp objects list` prints them)")
    print(object_path(args.name))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="optigrasp", description="Dexterous grasp planning for multi-finger hands.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="load each hand, print its summary and write a picture of it")
    p.add_argument("--hand", help="only this hand")
    p.add_argument("--out", default="optigrasp-demo", help="folder for the PNG files (default: optigrasp-demo)")
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--height", type=int, default=600)
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("hands", help="list hands, show one, or generate its contact candidate points")
    p.add_argument("action", choices=["list", "show", "contacts"])
    p.add_argument("name", nargs="?")
    p.add_argument("--n-points", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--write", action="store_true", help="store the points in assets/hands/NAME.json")
    p.set_defaults(func=_cmd_hands)

    p = sub.add_parser("objects", help="list the object sets, or print the mesh file of one object")
    p.add_argument("action", choices=["list", "path"])
    p.add_argument("name", nargs="?")
    p.add_argument("--json", action="store_true", help='with list: {"train": [...], "validation": [...]}')
    p.set_defaults(func=_cmd_objects)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Offscreen rendering needs a GL backend chosen before MuJoCo is imported; EGL works on
    # machines without a display. A user's own MUJOCO_GL is kept.
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s: %(message)s")
    from optigrasp.errors import OptigraspError

    try:
        return args.func(args)
    except OptigraspError as e:
        print(f"optigrasp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("optigrasp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
