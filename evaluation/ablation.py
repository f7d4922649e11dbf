"""The ablation: learned against optimized refinement, for both priors and three kinds of input.

    optigrasp ablation [--quick] [--objects SET_OR_NAMES] [--hand H] --out DIR

For every object and input — ``GT`` (surface samples of the true mesh, its frame), ``PO`` (one
synthetic depth view, ``partial_view``: camera frame, origin at the view's centroid), ``PC`` (that
view completed by the shipped network, ``complete_view``) — the cloud's geometry is built as
``plan_grasp`` builds it (``ObjectGeometry.from_cloud``), and each prior proposes ``per_object``
grasps on it: the CVAE (``prior="cvae"``) and the sampling baseline (``"sampling"``, DVGG's
annotation procedure as a planner, ``sampling_attempts`` attempts). The *same* grasps then go
through every refinement: ``none``, ``learned x1``/``x2``/``x3`` (the learned network applied 1–3
times), ``nlp`` (the NLP with ``plan_grasp``'s settings) and ``learned+nlp`` (the NLP started from
``learned x{learned_steps}``). Every grasp is taken to the mesh frame and judged on the true
mesh, in the fc setting and in the seed's setting.

Figures per row (prior × refinement × input): fc success, seed-protocol success, penetration depth
(mean, and the share within 1 mm) and volume (2 mm voxels), self penetration, ε (Q1 at the squeezed
posture), coverage, diversity, seconds and IPOPT iterations per grasp. Coverage: the share of the
object's positive grasps G* whose wrist lies within 2 cm of one of the row's grasps, G* being every
grasp of the run judged successful (fc) on that object and input (the validation objects have no
dataset grasps to serve as G*). Diversity: the mean joint standard deviation of the successful
grasps, per object, averaged. Seconds per grasp: the prior's time per grasp plus the refinement's.

Outputs in ``out``: ``units/<object>__<input>.json`` (each unit's per-grasp figures, written
atomically when it is done: a killed run does only the missing units again; a folder holding
another configuration is refused; an input no method can plan on, such as a flat view of one
face of a box, is recorded as skipped, with the reason), ``ablation.json`` (the rows, with versions, commit, CPU and
configuration), ``ablation.md`` (the tables), ``success_vs_seconds.png`` and ``penetration.png``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import time

import numpy as np

from optigrasp.checks import check_count, check_workers
from optigrasp.errors import InvalidConfig

__all__ = ["AblationConfig", "run_ablation", "REFINEMENTS", "INPUTS", "PRIORS", "summarize", "write_report", "QUICK"]

log = logging.getLogger(__name__)

INPUTS = ("GT", "PC", "PO")
PRIORS = ("cvae", "sampling")
REFINEMENTS = ("none", "learned x1", "learned x2", "learned x3", "nlp", "learned+nlp")
PER_GRASP = ("fc", "seed", "penetration_mm", "volume_cm3", "self_mm", "epsilon", "seconds", "ipopt")


@dataclasses.dataclass(frozen=True)
class AblationConfig:
    """What the ablation runs.

    Attributes:
        objects: object names.
        hand: the hand's name.
        per_object: grasps each prior proposes per object and input.
        sampling_attempts: annotation attempts of the sampling baseline per object and input.
        learned_steps: the learned steps ``learned+nlp`` starts the NLP from.
        seed: seeds the clouds, views, priors and completion.
        judge_workers: processes for the judge.
        priors, refinements, inputs: the rows' factors.
        refine_checkpoint: the learned refinement's checkpoint (None: the shipped one).
    """

    objects: tuple[str, ...]
    hand: str = "allegro"
    per_object: int = 8
    sampling_attempts: int = 150
    learned_steps: int = 2
    seed: int = 0
    judge_workers: int = 1
    priors: tuple[str, ...] = PRIORS
    refinements: tuple[str, ...] = REFINEMENTS
    inputs: tuple[str, ...] = INPUTS
    refine_checkpoint: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "objects", tuple(self.objects))
        if self.refine_checkpoint is not None:
            object.__setattr__(self, "refine_checkpoint", str(self.refine_checkpoint))
        if not self.objects:
            raise InvalidConfig("the ablation needs at least one object")
        for name in ("per_object", "sampling_attempts"):
            check_count(name, getattr(self, name))
        check_workers(self.judge_workers)
        if self.learned_steps not in (1, 2, 3):
            raise InvalidConfig(f"learned_steps must be 1, 2 or 3; got {self.learned_steps!r}")
        for name, allowed in (("priors", PRIORS), ("refinements", REFINEMENTS), ("inputs", INPUTS)):
            value = tuple(getattr(self, name))
            object.__setattr__(self, name, value)
            bad = [v for v in value if v not in allowed]
            if bad or not value:
                raise InvalidConfig(f"{name} must be a non-empty selection of {', '.join(allowed)}; got {list(value)}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ``--quick``: three validation objects, 4 grasps each (measured: see docs/ablation/README.md)
QUICK = {"n_objects": 3, "per_object": 4, "sampling_attempts": 60}


def _input_cloud(name: str, kind: str, config: AblationConfig):
    """(points planned on, cloud → mesh transform, completed?) of object ``name`` for input ``kind``.

    Seeded by (seed, the object's name): an object's clouds and views do not depend on which
    other objects the run holds."""
    import zlib

    import trimesh

    from optigrasp.geometry import load_mesh
    from optigrasp.objects import object_path

    mesh = load_mesh(object_path(name))
    rng = np.random.default_rng([config.seed, zlib.crc32(name.encode())])
    if kind == "GT":
        points, _ = trimesh.sample.sample_surface(mesh, 2048, seed=int(rng.integers(2**31)))
        return np.asarray(points, dtype=float), np.eye(4), False
    from optigrasp.prior.completion import complete_view
    from optigrasp.views import partial_view

    rng.integers(2**31)  # the GT draw: PO and PC see the same view whatever the inputs chosen
    view = partial_view(mesh, seed=int(rng.integers(2**31)))
    if kind == "PO":
        return complete_view(view.points, "none"), view.cloud_to_object, False
    return complete_view(view.points, "learned", seed=config.seed), view.cloud_to_object, True


def _refine_config(hand, completed: bool):
    from optigrasp.planner import PlanConfig
    from optigrasp.solvers.config import RefineConfig

    plan = PlanConfig()
    fields = dict(plan.refine_fields)
    if completed:
        fields["grasp_clearance_m"] = plan.partial_clearance_m
    return RefineConfig.for_hand(hand, fields)


def run_unit(hand, name: str, kind: str, config: AblationConfig) -> dict:
    """Every row's per-grasp figures for one object and input (a JSON-ready dict)."""
    from optigrasp.evaluation.datagen import sample_grasps
    from optigrasp.evaluation.judge import JudgeConfig, judge
    from optigrasp.geometry import ObjectGeometry
    from optigrasp.grasps import GraspSet
    from optigrasp.objects import load_object
    from optigrasp.prior.refine_net import LearnedRefiner, shipped_refiner
    from optigrasp.prior.sampler import shipped_prior
    from optigrasp.solvers.refine import refine

    from optigrasp.errors import InvalidPointCloud

    points, to_mesh, completed = _input_cloud(name, kind, config)
    try:
        geometry = ObjectGeometry.from_cloud(points)
    except InvalidPointCloud as e:  # e.g. a view of one face of a box is flat: no method plans on it
        rows = [{"prior": p, "refine": r, "n": 0, **{key: [] for key in PER_GRASP}, "wrist_pos": [], "joints": []}
                for p in config.priors for r in config.refinements]
        return {"object": name, "input": kind, "rows": rows, "skipped": str(e)}
    refine_config = _refine_config(hand, completed)
    refiner = shipped_refiner(hand) if config.refine_checkpoint is None else LearnedRefiner.load(hand, config.refine_checkpoint)
    rows, sets = [], []
    for prior in config.priors:
        t0 = time.perf_counter()
        if prior == "cvae":
            coarse = shipped_prior(hand).sample(points, config.per_object, seed=config.seed)
        else:
            coarse, _ = sample_grasps(hand, geometry, config.per_object, config.sampling_attempts, seed=config.seed)
        prior_s = (time.perf_counter() - t0) / max(1, len(coarse))
        learned = {}
        for refinement in config.refinements:
            seconds = np.full(len(coarse), prior_s)
            ipopt = np.full(len(coarse), np.nan)
            if len(coarse) == 0:
                grasps = coarse
            elif refinement == "none":
                grasps = coarse
            elif refinement.startswith("learned x"):
                steps = int(refinement[-1])
                grasps = refiner.refine(geometry, coarse, steps=steps)
                seconds = seconds + grasps.meta["seconds"] / len(coarse)
                learned[steps] = grasps
            else:
                start = coarse
                if refinement == "learned+nlp":
                    start = learned.get(config.learned_steps)
                    if start is None:
                        start = refiner.refine(geometry, coarse, steps=config.learned_steps)
                    seconds = seconds + start.meta["seconds"] / len(coarse)
                result = refine(hand, geometry, start, refine_config)
                grasps = result.grasps
                seconds = seconds + result.seconds
                ipopt = result.inner_iterations.astype(float)
            rows.append({"prior": prior, "refine": refinement, "n": len(grasps), "seconds": seconds.tolist(),
                         "ipopt": [None if np.isnan(v) else float(v) for v in ipopt]})
            sets.append(grasps.transformed(to_mesh) if len(grasps) else grasps)
    obj = load_object(name)
    everything = [s for s in sets if len(s)]
    verdicts = {}
    if everything:
        allg = GraspSet.concatenate(everything, meta={})
        for setting in ("fc", "seed"):
            verdicts[setting] = judge(hand, obj, allg, JudgeConfig(setting=setting), workers=config.judge_workers)
    start = 0
    for row, grasps in zip(rows, sets):
        k = len(grasps)
        sl = slice(start, start + k)
        start += k
        if k == 0:
            row.update({key: [] for key in PER_GRASP if key not in row})
            row.update({"wrist_pos": [], "joints": []})
            continue
        fc, seed = verdicts["fc"], verdicts["seed"]
        row.update({
            "fc": fc.success[sl].tolist(), "seed": seed.success[sl].tolist(),
            "penetration_mm": fc.penetration_depth_mm[sl].tolist(), "volume_cm3": fc.penetration_volume_cm3[sl, 0].tolist(),
            "self_mm": fc.self_penetration_mm[sl].tolist(), "epsilon": np.nan_to_num(fc.epsilon_squeezed[sl], nan=0.0).tolist(),
            "wrist_pos": grasps.wrist_pos.tolist(), "joints": grasps.joints.tolist(),
        })
    return {"object": name, "input": kind, "rows": rows}


def _mean(values) -> float | None:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else None


def summarize(units: list[dict], config: AblationConfig) -> list[dict]:
    """One row per (prior, refinement, input), from the units' per-grasp figures."""
    from optigrasp.evaluation.metrics import coverage_rate

    positives = {}
    for u in units:
        pos = [np.asarray(r["wrist_pos"])[np.asarray(r["fc"], bool)] for r in u["rows"] if r["n"]]
        positives[(u["object"], u["input"])] = np.concatenate(pos) if pos else np.zeros((0, 3))
    out = []
    for kind in config.inputs:
        for prior in config.priors:
            for refinement in config.refinements:
                cols = {key: [] for key in PER_GRASP}
                coverage, joint_std = [], []
                for u in units:
                    if u["input"] != kind:
                        continue
                    for r in u["rows"]:
                        if r["prior"] != prior or r["refine"] != refinement:
                            continue
                        for key in PER_GRASP:
                            cols[key].extend(r[key])
                        G = positives[(u["object"], u["input"])]
                        if len(G):
                            wp = np.asarray(r["wrist_pos"]).reshape(-1, 3)
                            coverage.append(coverage_rate(wp, G, 0.02) if len(wp) else 0.0)
                        ok = np.asarray(r["fc"], bool)
                        if ok.sum() >= 2:
                            joint_std.append(float(np.asarray(r["joints"])[ok].std(axis=0).mean()))
                n = len(cols["fc"])
                pen = np.asarray(cols["penetration_mm"], dtype=float)
                out.append({
                    "prior": prior, "refine": refinement, "input": kind, "n_grasps": n,
                    "fc_success": _mean(cols["fc"]), "seed_success": _mean(cols["seed"]),
                    "penetration_depth_mm": _mean(pen), "penetration_le_1mm": _mean(pen <= 1.0) if n else None,
                    "penetration_volume_cm3": _mean(cols["volume_cm3"]), "self_penetration_mm": _mean(cols["self_mm"]),
                    "epsilon": _mean(cols["epsilon"]), "coverage": _mean(coverage), "diversity_joint_std_rad": _mean(joint_std),
                    "seconds_per_grasp": _mean(cols["seconds"]), "ipopt_iterations_per_grasp": _mean(cols["ipopt"]),
                    "penetration_mm_all": pen.tolist(),
                })
    return out


def _fmt(v, spec: str, scale: float = 1.0) -> str:
    return "—" if v is None else format(v * scale, spec)


def _table(rows: list[dict], columns: list[tuple[str, str, str, float]]) -> list[str]:
    head = "| " + " | ".join(c[0] for c in columns) + " |"
    lines = [head, "|" + "|".join("---" for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(r[c[1]]) if c[2] == "s" else _fmt(r[c[1]], c[2], c[3]) for c in columns) + " |")
    return lines


def write_report(out: pathlib.Path, rows: list[dict], config: AblationConfig, info: dict) -> None:
    """ablation.md (the tables) and the two PNG plots, beside ablation.json."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from optigrasp.grasps import atomic_write

    pct = ("%", ".1f", 100.0)
    common = [("prior", "prior", "s", 1), ("refinement", "refine", "s", 1), ("input", "input", "s", 1), ("grasps", "n_grasps", "d", 1)]
    lines = [f"# Ablation: learned against optimized refinement ({config.hand}, {len(config.objects)} objects)", "",
             f"Command: `{info.get('command') or 'run_ablation'}`  ",
             f"Commit {info['provenance'].get('commit')}, {info['cpu']}, {info['seconds']:.0f} s. Configuration: `{json.dumps(config.to_dict())[:400]}`",
             "", "Judged on the true mesh: fc (DexGraspBench) and the seed's setting. Penetration in mm (mean; share ≤ 1 mm), "
             "volume in cm³ (2 mm voxels), ε at the squeezed posture, seconds and IPOPT iterations per grasp.", ""]
    skipped = info.get("skipped") or []
    if skipped:
        lines += ["Inputs no method could plan on (counted in no row): " + "; ".join(f"{o} {k} ({why})" for o, k, why in skipped), ""]
    lines += ["## Table I: effect of refinement (GT input)", ""]
    lines += _table([r for r in rows if r["input"] == "GT"], common + [
        ("fc success %", "fc_success", *pct[1:]), ("seed success %", "seed_success", *pct[1:]),
        ("pen. mm", "penetration_depth_mm", ".2f", 1), ("≤1 mm %", "penetration_le_1mm", *pct[1:]),
        ("vol. cm³", "penetration_volume_cm3", ".3f", 1), ("self mm", "self_penetration_mm", ".2f", 1)])
    lines += ["", "## Table II: learned against optimized refinement, both priors, on PO, PC and GT", ""]
    keep = ("none", "learned x2", "nlp", "learned+nlp")
    lines += _table([r for r in rows if r["refine"] in keep], common + [
        ("fc success %", "fc_success", *pct[1:]), ("ε", "epsilon", ".3f", 1), ("pen. mm", "penetration_depth_mm", ".2f", 1),
        ("≤1 mm %", "penetration_le_1mm", *pct[1:]), ("coverage %", "coverage", *pct[1:]), ("joint std rad", "diversity_joint_std_rad", ".3f", 1),
        ("s/grasp", "seconds_per_grasp", ".3f", 1)])
    lines += ["", "## Table III: the learned step as the NLP's warm start", ""]
    lines += _table([r for r in rows if r["refine"] in ("nlp", "learned+nlp")], common + [
        ("fc success %", "fc_success", *pct[1:]), ("IPOPT it./grasp", "ipopt_iterations_per_grasp", ".1f", 1),
        ("s/grasp", "seconds_per_grasp", ".3f", 1)])
    text = "\n".join(lines) + "\n"
    atomic_write(out / "ablation.md", lambda f: f.write(text.encode()))

    fig, axes = plt.subplots(1, len(config.inputs), figsize=(5 * len(config.inputs), 4), squeeze=False)
    for ax, kind in zip(axes[0], config.inputs):
        for r in rows:
            if r["input"] != kind or r["seconds_per_grasp"] is None or r["fc_success"] is None:
                continue
            marker = "o" if r["prior"] == "cvae" else "s"
            ax.scatter(r["seconds_per_grasp"], 100 * r["fc_success"], marker=marker)
            ax.annotate(f"{r['prior']}/{r['refine']}", (r["seconds_per_grasp"], 100 * r["fc_success"]), fontsize=6)
        ax.set_xscale("log")
        ax.set_xlabel("seconds per grasp")
        ax.set_ylabel("fc success %")
        ax.set_title(kind)
    fig.tight_layout()
    atomic_write(out / "success_vs_seconds.png", lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)

    fig, axes = plt.subplots(1, len(config.inputs), figsize=(5 * len(config.inputs), 4), squeeze=False)
    bins = np.geomspace(0.01, 100, 33)  # depths span 0 to several cm: logarithmic bins, 0 in the first
    for ax, kind in zip(axes[0], config.inputs):
        for r in rows:
            if r["input"] == kind and r["prior"] == config.priors[0] and r["n_grasps"]:
                ax.hist(np.clip(r["penetration_mm_all"], 0.01, 100), bins=bins, histtype="step", label=r["refine"])
        ax.set_xscale("log")
        ax.set_xlabel("penetration depth, mm (≤ 0.01 in the first bin)")
        ax.set_ylabel("grasps")
        ax.set_title(f"{kind}, prior {config.priors[0]}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(out / "penetration.png", lambda f: fig.savefig(f, format="png", dpi=120))
    plt.close(fig)


def run_ablation(config: AblationConfig, out, progress=None, command: str | None = None) -> list[dict]:
    """Run (or resume) the ablation into ``out``; returns the summary rows (also in ablation.json)."""
    from optigrasp.dataset import write_json_atomic
    from optigrasp.hands import load_hand
    from optigrasp.objects import resolve_object_names
    from optigrasp.prior.checkpoint import claim_run
    from optigrasp.provenance import provenance

    resolve_object_names(",".join(config.objects))  # an unknown object fails here, before any work
    hand = load_hand(config.hand)
    say = progress or (lambda line: None)
    out = claim_run(out, {"ablation": config.to_dict()})
    (out / "units").mkdir(exist_ok=True)
    units = []
    todo = [(name, kind) for name in config.objects for kind in config.inputs]
    for n, (name, kind) in enumerate(todo):
        path = out / "units" / f"{name}__{kind}.json"
        if path.is_file():
            units.append(json.loads(path.read_text()))
            continue
        t_unit = time.perf_counter()
        unit = run_unit(hand, name, kind, config)
        unit["seconds"] = time.perf_counter() - t_unit
        write_json_atomic(path, unit)
        units.append(unit)
        best = {f"{r['prior']}/{r['refine']}": np.mean(r["fc"]) if r["n"] else float("nan") for r in unit["rows"]}
        say(f"[{n + 1}/{len(todo)}] {name} {kind}: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in best.items() if k.endswith(("none", "x2", "/nlp")))
            + f" ({time.perf_counter() - t_unit:.0f} s)")
    rows = summarize(units, config)
    prov = provenance()
    info = {"provenance": prov, "cpu": f"{prov['machine']['cpu']}, {prov['machine']['cpus']} cores",
            "seconds": float(sum(u.get("seconds", 0.0) for u in units)), "command": command,
            "skipped": [[u["object"], u["input"], u["skipped"]] for u in units if u.get("skipped")]}
    write_json_atomic(out / "ablation.json", {"rows": [{k: v for k, v in r.items() if k != "penetration_mm_all"} for r in rows],
                                              "config": config.to_dict(), **info})
    write_report(out, rows, config, info)
    return rows
