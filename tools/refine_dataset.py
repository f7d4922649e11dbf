"""A refined grasp dataset: each grasp of a dataset passed through the NLP and kept if the fc judge accepts it.

    python tools/refine_dataset.py --hand allegro --fraction 0.5 --out RUN/allegro_refined [--workers 2]

For every object of the source dataset (default: the hand's bundled one), a seeded ``fraction``
of its grasps is refined by ``refine()`` at the hand's defaults, the refined grasps the NLP
calls ``ok`` are judged (fc setting, on the object's convex pieces, pushes ended once the object
has settled: 0.5 mm / 0.5°, the verdicts of the protocol on 99.6 % of the calibration grasps,
docs/judge.md), and those judged successful are written as the object's shard, with their
taxonomy. A shard's ``attempts`` is the number of grasps refined, so ``optigrasp dataset info``
prints the share kept. Resumable: an object whose shard exists is skipped; shards and the index
are written atomically. The result trains the CVAE like any dataset (``optigrasp train cvae
--dataset OUT``).
"""

from __future__ import annotations

import argparse
import dataclasses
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
    parser.add_argument("--max-objects", type=int, help="only the first this many objects (a trial run)")
    args = parser.parse_args()
    if not 0 < args.fraction <= 1:
        print(f"refine_dataset: error: --fraction must be in (0, 1]; got {args.fraction}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from optigrasp import load_hand
    from optigrasp.dataset import FORMAT, GraspDataset, shard_chain, write_json_atomic, write_shard
    from optigrasp.evaluation.judge import JudgeConfig, verdicts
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
    judge_config = dataclasses.replace(JudgeConfig(), settle_m=plan.verify_settle_m, settle_deg=plan.verify_settle_deg)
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
        pick = np.sort(rng.permutation(len(grasps))[: max(1, int(round(args.fraction * len(grasps))))])
        t0 = time.perf_counter()
        obj = load_object(name)
        res = refine(hand, obj, grasps.subset(pick), config, workers=args.workers)
        ok = np.flatnonzero(res.status == "ok")
        success = np.zeros(len(pick), bool)
        if len(ok):
            success[ok], _ = verdicts(hand, obj, res.grasps.subset(ok), judge_config, workers=args.workers)
        keep = np.flatnonzero(success)
        per_tax = np.bincount(taxonomy[pick], minlength=len(source.taxonomies))
        meta = {"source": str(source.root), "fraction": args.fraction, "seed": args.seed, "refined": int(len(pick)),
                "status_ok": int(len(ok)), "kept": int(len(keep)), "seconds": time.perf_counter() - t0, "object": name}
        write_shard(args.out, name, 0, res.grasps.subset(keep), taxonomy[pick][keep], len(pick), per_tax, meta)
        objects[name] = {"grasps": int(len(keep)), "attempts": int(len(pick)), "units": 1}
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
