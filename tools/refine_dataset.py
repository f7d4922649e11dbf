"""A refined grasp dataset: each grasp of a dataset passed through the NLP and kept if the fc judge accepts it.

    python tools/refine_dataset.py --hand allegro --fraction 0.5 --out RUN/allegro_refined [--workers 2]

For every object of the source dataset (default: the hand's bundled one), a seeded ``fraction``
of its grasps is refined by ``refine()`` at the hand's defaults, the refined grasps the NLP
calls ``ok`` are judged (fc setting, on the object's convex pieces, pushes ended once the object
has settled: 0.5 mm / 0.5°, the verdicts of the protocol on 99.6 % of the calibration grasps,
docs/judge.md), and those judged successful are written as the object's shard, with their
taxonomy. A shard's ``attempts`` is the number of grasps refined, so ``optigrasp dataset info``
prints the share kept. Resumable: an object whose shard exists is skipped; shards and the index
are written atomically. ``--extend EARLIER`` grows an earlier run of the same source and seed to a
larger fraction: the seeded shares nest, so its kept grasps are taken over and only the rest of
the new share is refined (the result equals a fresh run's, up to the order of the grasps). The
result trains the CVAE like any dataset (``optigrasp train cvae
--dataset OUT``).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--dataset", type=pathlib.Path, help="source dataset (default: the hand's bundled one)")
    parser.add_argument("--fraction", type=float, default=1.0, help="share of each object's grasps to refine")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=pathlib.Path, required=True)
    parser.add_argument("--workers", type=int, default=1, help="processes for refinement and judging")
    parser.add_argument("--extend", type=pathlib.Path, help="an earlier run (same source and seed, smaller fraction) whose refined share is taken over")
    parser.add_argument("--max-objects", type=int, help="only the first this many objects (a trial run)")
    args = parser.parse_args()
    if not 0 < args.fraction <= 1:
        print(f"refine_dataset: error: --fraction must be in (0, 1]; got {args.fraction}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from optigrasp import load_hand
    from optigrasp.dataset import FORMAT, GraspDataset, shard_chain, write_json_atomic, write_shard
    from optigrasp.evaluation.judge import verdicts
    from optigrasp.grasps import GraspSet
    from optigrasp.objects import load_object
    from optigrasp.planner import PlanConfig
    from optigrasp.provenance import provenance
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import refine

    hand = load_hand(args.hand)
    source = GraspDataset(args.dataset or ROOT / "assets" / "datasets" / hand.name)
    if source.hand != hand.name:
        print(f"refine_dataset: error: {source.root} holds {source.hand} grasps, not {hand.name}", file=sys.stderr)
        return 2
    config = RefineConfig.for_hand(hand)
    plan = PlanConfig()  # pushes ended once settled, as plan_grasp's verification
    judge_config = plan.settled_judge_config()
    objects = {}

    def totals() -> tuple[int, int]:  # grasps kept, grasps refined
        return sum(o["grasps"] for o in objects.values()), sum(o["attempts"] for o in objects.values())

    index = args.out / "index.json"
    if index.is_file():
        earlier = GraspDataset(args.out).index
        if earlier.get("seed") != args.seed or earlier.get("source") != {"root": str(source.root), "fraction": args.fraction} or earlier.get("hand") != hand.name:
            print(f"refine_dataset: error: {args.out} was made from other settings ({earlier.get('source')}, seed {earlier.get('seed')}); "
                  "continue it with the same ones or write to a new folder", file=sys.stderr)
            return 2
    earlier_run, earlier_fraction = None, 0.0
    if args.extend is not None:
        earlier_run = GraspDataset(args.extend)
        source_of = earlier_run.index.get("source") or {}
        earlier_fraction = float(source_of.get("fraction", 0.0))
        if source_of.get("root") != str(source.root) or earlier_run.index.get("seed") != args.seed or earlier_run.hand != hand.name \
                or not 0 < earlier_fraction < args.fraction:
            print(f"refine_dataset: error: --extend {args.extend} was made from {source_of}, seed {earlier_run.index.get('seed')}; "
                  f"it must come from {source.root} with seed {args.seed} and a fraction below {args.fraction}", file=sys.stderr)
            return 2
    for n_obj, name in enumerate(tqdm(source.objects[: args.max_objects], desc=f"refine {hand.name} dataset", unit="object")):
        chain = shard_chain(args.out, name)
        if chain:  # done in an earlier sitting
            _, _, kept, refined = chain[0]
            objects[name] = {"grasps": kept, "attempts": refined, "units": 1}
            continue
        shards = [source.load_shard(name, k) for k in source.shard_indices(name)]
        if not shards:
            continue
        grasps = GraspSet.concatenate([s.grasps for s in shards])
        taxonomy = np.concatenate([s.taxonomy for s in shards])
        rng = np.random.default_rng([args.seed, n_obj])
        order = rng.permutation(len(grasps))
        share = lambda fraction: max(1, int(round(fraction * len(grasps))))  # noqa: E731
        pick = np.sort(order[: share(args.fraction)])
        t0 = time.perf_counter()
        taken, taken_taxonomy, taken_ok, new = [], [], 0, pick
        if earlier_run is not None and earlier_run.shard_indices(name):
            earlier = earlier_run.load_shard(name, 0)
            taken, taken_taxonomy = [earlier.grasps], [earlier.taxonomy]
            taken_ok = int(earlier.meta.get("status_ok", 0))
            new = np.sort(order[share(earlier_fraction): share(args.fraction)])
        obj = load_object(name)
        res = refine(hand, obj, grasps.subset(new), config, workers=args.workers) if len(new) else None
        ok = np.flatnonzero(res.status == "ok") if res is not None else np.zeros(0, int)
        success = np.zeros(len(new), bool)
        if len(ok):
            success[ok], _ = verdicts(hand, obj, res.grasps.subset(ok), judge_config, workers=args.workers)
        keep = np.flatnonzero(success)
        kept_grasps = GraspSet.concatenate(taken + ([res.grasps.subset(keep)] if res is not None else []))
        kept_taxonomy = np.concatenate(taken_taxonomy + [taxonomy[new][keep]])
        per_tax = np.bincount(taxonomy[pick], minlength=len(source.taxonomies))
        meta = {"source": str(source.root), "fraction": args.fraction, "seed": args.seed, "refined": int(len(pick)),
                "status_ok": int(len(ok)) + taken_ok, "kept": int(len(kept_grasps)), "seconds": time.perf_counter() - t0, "object": name}
        write_shard(args.out, name, 0, kept_grasps, kept_taxonomy, len(pick), per_tax, meta)
        objects[name] = {"grasps": int(len(kept_grasps)), "attempts": int(len(pick)), "units": 1}
        kept, refined = totals()
        write_json_atomic(args.out / "index.json", {
            "format": FORMAT, "hand": hand.name, "joint_names": list(hand.joint_names), "taxonomies": list(source.taxonomies),
            "seed": args.seed, "command": "python tools/refine_dataset.py " + " ".join(sys.argv[1:]),
            "source": {"root": str(source.root), "fraction": args.fraction},
            "objects": dict(sorted(objects.items())), "totals": {"grasps": kept, "attempts": refined, "objects": len(objects)},
            "provenance": provenance(),
        })
    kept, refined = totals()
    print(f"{kept} of {refined} refined grasps kept ({100 * kept / max(refined, 1):.1f} %) on {len(objects)} objects -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
