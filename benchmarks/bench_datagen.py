"""Dataset generation benchmark: accepted grasps per minute on one core, acceptance per taxonomy.

    python benchmarks/bench_datagen.py [--objects N] [--attempts A] [--fc-sample F] [--json]

Runs the annotation procedure (``optigrasp.evaluation.datagen``) for A attempts on each of the
first N training objects, in one process, and also reports the bundled dataset's counts and how
many of a sample of its grasps (accepted by the seed's test) pass the fc test.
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


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--objects", type=int, default=6)
    parser.add_argument("--attempts", type=int, default=80)
    parser.add_argument("--hand", default="allegro")
    parser.add_argument("--fc-sample", type=int, default=6, help="judge the first F grasps of every 8th object of the bundled dataset with the fc test (0: skip)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    from optigrasp import load_hand
    from optigrasp.dataset import GraspDataset
    from optigrasp.evaluation.datagen import DatagenConfig, GraspSampler, generate_shard
    from optigrasp.evaluation.judge import Judge
    from optigrasp.objects import load_object, object_names
    from optigrasp.provenance import provenance

    hand = load_hand(args.hand)
    cfg = DatagenConfig()
    names = [n for n in object_names("train")][:: max(1, 315 // args.objects)][: args.objects]
    tax_attempts = np.zeros(len(hand.taxonomies), dtype=int)
    tax_accepted = np.zeros(len(hand.taxonomies), dtype=int)
    accepted = 0
    t0 = time.perf_counter()
    for k, name in enumerate(names):
        obj = load_object(name)
        g, taxes, per_tax = generate_shard(GraspSampler(hand, obj, cfg), Judge(hand, obj, cfg.judge), np.random.SeedSequence([99, k]), args.attempts)
        accepted += len(g)
        tax_attempts += per_tax
        np.add.at(tax_accepted, taxes, 1)
    wall = time.perf_counter() - t0
    out = {
        "objects": names,
        "attempts": args.attempts * len(names),
        "accepted": int(accepted),
        "accepted_per_minute": 60.0 * accepted / wall,
        "acceptance_rate": accepted / (args.attempts * len(names)),
        "per_taxonomy": {t.name: {"candidates": int(a), "accepted": int(b), "accepted_of_candidates": float(b / a) if a else 0.0}
                         for t, a, b in zip(hand.taxonomies, tax_attempts, tax_accepted)},
        "provenance": provenance(),
    }
    bundled = ROOT / "assets" / "datasets" / args.hand
    if (bundled / "index.json").is_file():
        info = GraspDataset(bundled).validate()
        out["bundled"] = {k: info[k] for k in ("grasps", "objects", "attempts", "acceptance_rate", "per_taxonomy")}
        if args.fc_sample > 0:  # how many of the accepted grasps also pass DexGraspBench's force test
            ds = GraspDataset(bundled)
            passed = []
            for name in ds.objects[::8]:
                shards = [ds.load_shard(name, k) for k in ds.shard_indices(name)]
                grasps = [s.grasps for s in shards if len(s.grasps)]
                if grasps:
                    g = grasps[0].subset(slice(0, args.fc_sample))
                    passed += Judge(hand, load_object(name))(g).success.tolist()
            out["bundled"]["fc_sample"] = {"grasps": len(passed), "fc_success_rate": float(np.mean(passed)) if passed else 0.0}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{args.hand}: {accepted} accepted of {out['attempts']} attempts on {len(names)} training objects in {wall:.0f} s, one process")
    print(f"  {out['accepted_per_minute']:.1f} accepted grasps per minute; acceptance {100 * out['acceptance_rate']:.1f} % of attempts")
    for name, row in out["per_taxonomy"].items():
        print(f"  {name:16s} candidates {row['candidates']:4d}, accepted {row['accepted']:4d} ({100 * row['accepted_of_candidates']:.0f} % of candidates)")
    if "bundled" in out:
        b = out["bundled"]
        print(f"bundled dataset: {b['grasps']} grasps on {b['objects']} objects, acceptance {100 * b['acceptance_rate']:.1f} %; per taxonomy {b['per_taxonomy']}")
        if "fc_sample" in b:
            print(f"  of a sample of {b['fc_sample']['grasps']} of its grasps, {100 * b['fc_sample']['fc_success_rate']:.1f} % pass the fc test (docs/protocol.md §1)")
    print(f"commit {out['provenance']['commit']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
