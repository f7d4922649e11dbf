"""Grasp dataset generation in MuJoCo, DVGG's annotation procedure; also the sampling baseline.

One **attempt**: sample a surface point p (normal n) of the object, an in-plane rotation and a
grasp taxonomy; put the palm facing the object (palm normal = −n) at the first standoff of
``standoffs_m`` at which the open hand (the taxonomy's start posture) is free of the object;
close each finger along the taxonomy's synergy until it touches (within
``contact_tolerance_m``) or reaches the synergy's end; keep the candidate if the thumb and at
least ``min_fingers_in_contact`` − 1 other fingers touch; then judge it with the judge's
``seed`` setting (gravity and shaking). Accepted grasps carry the hand's pregrasp and squeeze
postures and their taxonomy.

A **job** (``run_datagen``) splits every object's attempts into shards of
``attempts_per_shard`` with their own seed (from the job seed, the object name and the shard
index), written atomically: a restarted job skips the shards that exist, so it loses nothing
and duplicates nothing, and its result does not depend on the number of workers. An object is
done when it has ``per_object`` accepted grasps or ``max_shards_per_object`` shards.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import pathlib
import time
import zlib

import numpy as np

from optigrasp.dataset import FORMAT, GraspDataset, shard_chain, write_json_atomic, write_shard
from optigrasp.errors import InvalidConfig, InvalidDataset
from optigrasp.grasps import GraspSet
from optigrasp.provenance import provenance
from optigrasp.rotations import matrix_to_quat, rotvec_to_matrix

from optigrasp.checks import check_workers, worker_ignores_interrupt
from optigrasp.evaluation.judge import Judge, JudgeConfig

__all__ = ["DatagenConfig", "GraspSampler", "run_datagen", "sample_grasps", "object_seed"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DatagenConfig:
    """Settings of the annotation procedure.

    Attributes:
        standoffs_m: palm-to-surface distances tried along the normal, nearest first, m.
        in_plane_rotations: number of rotations about the approach axis to choose from.
        close_steps: grid steps along a finger's synergy before bisection.
        contact_tolerance_m: a finger touches when its geoms are this close to the object, m.
        min_fingers_in_contact: fingers touching (the thumb among them) to keep a candidate.
        attempts_per_shard: attempts in one shard (the unit of work and of resumption).
        max_shards_per_object: give up on an object after this many shards.
        max_self_penetration_m: a candidate whose fingers lie deeper in one another is rejected
            before the acceptance test (the judge measures self penetration the same way), m.
        judge: the acceptance test (the judge's ``seed`` setting by default).
    """

    standoffs_m: tuple[float, ...] = (0.0, 0.01, 0.02, 0.03, 0.045, 0.06, 0.075, 0.09)
    in_plane_rotations: int = 8
    close_steps: int = 12
    contact_tolerance_m: float = 0.0005
    min_fingers_in_contact: int = 2
    attempts_per_shard: int = 40
    max_shards_per_object: int = 25
    max_self_penetration_m: float = 0.001
    judge: JudgeConfig = dataclasses.field(default_factory=lambda: JudgeConfig(setting="seed"))

    def __post_init__(self):
        if not self.standoffs_m or min(self.standoffs_m) < 0:
            raise InvalidConfig("standoffs_m must be non-negative distances")
        if self.in_plane_rotations < 1 or self.close_steps < 2 or self.attempts_per_shard < 1 or self.max_shards_per_object < 1:
            raise InvalidConfig("in_plane_rotations, attempts_per_shard, max_shards_per_object must be >= 1 and close_steps >= 2")
        if self.min_fingers_in_contact < 1:
            raise InvalidConfig("min_fingers_in_contact must be >= 1")
        if not self.max_self_penetration_m >= 0:
            raise InvalidConfig("max_self_penetration_m must be >= 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["judge"] = self.judge.to_dict()
        return d


def object_seed(seed: int, obj: str, shard: int) -> np.random.SeedSequence:
    """The seed of one shard: independent of worker count and of the other objects."""
    return np.random.SeedSequence([int(seed), zlib.crc32(obj.encode()), int(shard)])


class GraspSampler:
    """Candidate grasps of one hand on one object (kinematic placement and finger closing)."""

    def __init__(self, hand, obj, config: DatagenConfig | None = None):
        self.hand, self.obj = hand, obj
        self.config = config or DatagenConfig()
        if not hand.taxonomies:
            raise InvalidConfig(f"hand {hand.name!r} defines no grasp taxonomies in its metadata file")
        c = hand.contact_candidates
        open_poses = hand.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.clip_joints(hand.taxonomies[0].start))
        palm = c.body == hand.palm_body
        T_palm = open_poses[hand.palm_body]
        self.palm_centre = (T_palm[:3, :3] @ c.pos[palm].T).T.mean(0) + T_palm[:3, 3]
        self.palm_normal = T_palm[:3, :3] @ hand.palm_normal
        # per taxonomy: the point of the hand (wrist frame) put on the object, and how deep
        self.aims = []
        for tax in hand.taxonomies:
            if not tax.aim_bodies:
                self.aims.append((self.palm_centre, 0.0))
                continue
            poses = hand.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.clip_joints(tax.end))
            pts = [poses[b][:3, :3] @ c.pos[c.body == b].mean(0) + poses[b][:3, 3] for b in tax.aim_bodies]
            self.aims.append((np.mean(pts, axis=0), tax.aim_depth_m))
        self.reach = np.array([float(np.max(np.linalg.norm(g.key_points, axis=1)) + g.radius) for g in hand.geoms])
        self.thumb = max(range(len(hand.fingers)), key=lambda f: "th" in hand.fingers[f].name.lower())

    def wrist_pose(self, p: np.ndarray, n: np.ndarray, angle: float, standoff: float, aim: np.ndarray | None = None):
        """Wrist pose putting the palm centre (or ``aim``, a wrist-frame point) at p + standoff·n,
        palm normal −n, turned by ``angle`` about n."""
        a = -n / np.linalg.norm(n)
        b = self.palm_normal
        v = np.cross(b, a)
        s, c = np.linalg.norm(v), float(np.dot(b, a))
        if s < 1e-9:
            R0 = np.eye(3) if c > 0 else rotvec_to_matrix(np.pi * _perpendicular(b))
        else:
            R0 = rotvec_to_matrix(v / s * np.arctan2(s, c))
        R = rotvec_to_matrix(a * angle) @ R0
        t = p + standoff * n - R @ (self.palm_centre if aim is None else aim)
        return t, matrix_to_quat(R), R

    def _min_distance(self, geom_ids, poses, cutoff: float) -> float:
        best = np.inf
        for g in geom_ids:
            d = self.obj.shape_distance(self.hand.geoms[g].shape, poses[g], self.reach[g], cutoff)[0]
            best = min(best, d)
        return best

    def close(self, t, q, taxonomy) -> tuple[np.ndarray, list[bool]] | None:
        """Close every finger along the taxonomy until contact; None if the open hand collides."""
        hand, cfg = self.hand, self.config
        joints = hand.clip_joints(taxonomy.start.copy())
        poses = hand.geom_poses(t, q, joints)
        if self._min_distance(range(len(hand.geoms)), poses, cutoff=0.0) < 0:
            return None
        touched = []
        for finger in hand.fingers:
            idx = list(finger.joints)
            start, end = taxonomy.start[idx], taxonomy.end[idx]
            if np.allclose(start, end):
                touched.append(False)
                continue

            def dist_at(s):
                trial = joints.copy()
                trial[idx] = start + s * (end - start)
                trial = hand.clip_joints(trial)
                return self._min_distance(finger.geoms, hand.geom_poses(t, q, trial), cutoff=0.03), trial

            s_prev, hit = 0.0, None
            for s in np.linspace(0, 1, cfg.close_steps + 1)[1:]:
                d, _ = dist_at(s)
                if d <= cfg.contact_tolerance_m:
                    hit = s
                    break
                s_prev = s
            if hit is None:  # the finger reaches the synergy's end without touching
                joints[idx] = end
                joints = hand.clip_joints(joints)
                touched.append(False)
                continue
            lo, hi = s_prev, hit
            for _ in range(8):  # bisection to within a fraction of a millimetre of contact
                mid = 0.5 * (lo + hi)
                d, _ = dist_at(mid)
                if d > cfg.contact_tolerance_m:
                    lo = mid
                else:
                    hi = mid
            _, joints = dist_at(lo)
            touched.append(True)
        return joints, touched

    def attempt(self, rng: np.random.Generator):
        """One attempt: (wrist_pos, wrist_quat, joints, taxonomy index) or None."""
        hand, cfg, obj = self.hand, self.config, self.obj
        i = int(rng.integers(len(obj.surface_points)))
        p, n = obj.surface_points[i], obj.surface_normals[i]
        angle = 2 * np.pi * int(rng.integers(cfg.in_plane_rotations)) / cfg.in_plane_rotations
        tax = int(rng.integers(len(hand.taxonomies)))
        aim, depth = self.aims[tax]
        for standoff in cfg.standoffs_m:
            t, q, _ = self.wrist_pose(p, n, angle, standoff - depth, aim)
            closed = self.close(t, q, hand.taxonomies[tax])
            if closed is None:
                continue
            joints, touched = closed
            if touched[self.thumb] and sum(touched) >= cfg.min_fingers_in_contact:
                return t, q, joints, tax
            return None
        return None


def _perpendicular(v: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0, 0]) if abs(v[0]) < 0.9 else np.array([0, 1.0, 0])
    w = np.cross(v, a)
    return w / np.linalg.norm(w)


def generate_shard(sampler: GraspSampler, judge: Judge, seed: np.random.SeedSequence, attempts: int):
    """Run ``attempts`` attempts; returns (GraspSet of accepted, taxonomy indices, attempts per taxonomy)."""
    hand = sampler.hand
    rng = np.random.default_rng(seed)
    accepted, taxes = [], []
    per_tax = np.zeros(len(hand.taxonomies), dtype=int)
    for _ in range(attempts):
        # every attempt draws its own generator, so one attempt's draws never shift another's
        sub = np.random.default_rng(rng.integers(2**63))
        cand = sampler.attempt(sub)
        if cand is None:
            continue
        t, q, joints, tax = cand
        per_tax[tax] += 1
        g = GraspSet.from_grasps(hand, t, q, joints)
        if judge.self_penetration(t, q, joints) > sampler.config.max_self_penetration_m:
            continue  # fingers inside one another: no grasp, whatever the simulation says
        if judge.simulate(g, 0, measure=False)["success"]:
            accepted.append(g)
            taxes.append(tax)
    grasps = GraspSet.concatenate(accepted) if accepted else GraspSet.from_grasps(hand, np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, hand.n_joints)))
    if accepted:
        grasps = dataclasses.replace(grasps, status=np.full(len(grasps), "seed_ok"), score=np.ones(len(grasps)))
    return grasps, np.array(taxes, dtype=int), per_tax


# ---------------------------------------------------------------------- jobs


def _object_job(args) -> dict:
    """Generate the missing shards of one object; returns its summary. Runs in a worker."""
    hand_name, obj_name, out_dir, per_object, seed, config = args
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    out_dir = pathlib.Path(out_dir)
    hand = load_hand(hand_name)
    chain = shard_chain(out_dir, obj_name)
    total = sum(n for _, _, n, _ in chain)
    attempts = sum(a for *_, a in chain)
    k = sum(u for _, u, _, _ in chain)  # the next unit of work
    sampler = judge = None
    while total < per_object and k < config.max_shards_per_object:  # k counts units of work
        if sampler is None:
            obj = load_object(obj_name)
            sampler, judge = GraspSampler(hand, obj, config), Judge(hand, obj, config.judge)
        t0 = time.perf_counter()
        grasps, taxes, per_tax = generate_shard(sampler, judge, object_seed(seed, obj_name, k), config.attempts_per_shard)
        write_shard(out_dir, obj_name, k, grasps, taxes, config.attempts_per_shard, per_tax, {"seed": seed, "seconds": time.perf_counter() - t0, "object": obj_name})
        total += len(grasps)
        attempts += config.attempts_per_shard
        k += 1
    return {"object": obj_name, "units": k, "grasps": total, "attempts": attempts}


def _write_index(out_dir: pathlib.Path, hand, config: DatagenConfig, seed: int, objects: dict, command: str | None) -> None:
    grasps = sum(o["grasps"] for o in objects.values())
    attempts = sum(o["attempts"] for o in objects.values())
    write_json_atomic(
        out_dir / "index.json",
        {
            "format": FORMAT,
            "hand": hand.name,
            "joint_names": list(hand.joint_names),
            "taxonomies": [t.name for t in hand.taxonomies],
            "seed": seed,
            "config": config.to_dict(),
            "command": command,
            "objects": {name: {k: v for k, v in o.items() if k != "object"} for name, o in sorted(objects.items())},
            "totals": {"grasps": grasps, "attempts": attempts, "objects": len(objects)},
            "provenance": provenance(),
        },
    )


def run_datagen(
    hand_name: str,
    object_names: list[str],
    out_dir,
    per_object: int,
    seed: int = 0,
    workers: int = 1,
    backend: str = "local",
    config: DatagenConfig | None = None,
    progress: bool = False,
    command: str | None = None,
) -> dict:
    """Generate (or continue) a dataset; returns the summary of the whole dataset folder.

    ``workers``: processes, at least 1 (1: objects run one after another in this process); with
    ``backend="ray"`` the CPUs Ray may use."""
    from optigrasp.hands import load_hand

    check_workers(workers)
    config = config or DatagenConfig()
    out_dir = pathlib.Path(out_dir)
    hand = load_hand(hand_name)
    index_path = out_dir / "index.json"
    objects: dict = {}
    if index_path.is_file():
        ds = GraspDataset(out_dir)
        same_config = ds.index.get("config") == json.loads(json.dumps(config.to_dict()))
        if ds.hand != hand.name or ds.index.get("seed") != seed or not same_config:
            raise InvalidDataset(
                f"{out_dir} holds a dataset made with other settings (hand {ds.hand}, seed {ds.index.get('seed')}); "
                "continue it with the same --hand, --seed and settings, or write to a new folder"
            )
        objects = {name: dict(entry, object=name) for name, entry in ds.index["objects"].items()}
    jobs = [(hand.name, name, str(out_dir), per_object, seed, config) for name in object_names]
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"datagen {hand.name}", unit="object")
    try:
        for summary in _map(jobs, workers, backend):
            objects[summary["object"]] = summary
            _write_index(out_dir, hand, config, seed, objects, command)
            if bar is not None:
                accepted = sum(o["grasps"] for o in objects.values())
                bar.set_postfix(grasps=accepted)
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    _write_index(out_dir, hand, config, seed, objects, command)
    info = GraspDataset(out_dir).validate()
    info["seconds"] = time.perf_counter() - t0
    return info


def _map(jobs, workers: int, backend: str):
    if backend == "ray":
        try:
            import ray
        except ImportError:
            raise InvalidConfig("--backend ray needs the ray extra: pip install 'optigrasp[ray]'") from None
        if not ray.is_initialized():
            ray.init(num_cpus=workers, include_dashboard=False)
        remote = ray.remote(_object_job)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
        return
    if backend != "local":
        raise InvalidConfig(f"unknown backend {backend!r}; backends: local, ray")
    if workers <= 1:
        for j in jobs:
            yield _object_job(j)
        return
    with multiprocessing.get_context("fork").Pool(workers, initializer=worker_ignores_interrupt) as pool:
        yield from pool.imap_unordered(_object_job, jobs)


# ---------------------------------------------------------------------- the sampling planner


def sample_grasps(hand, obj, k: int, attempts: int, seed: int = 0, config: DatagenConfig | None = None, judge_config: JudgeConfig | None = None):
    """The sampling baseline: ``attempts`` annotation attempts, the best ``k`` kept.

    Candidates that pass the acceptance test are ranked by ε (Q1) at the grasp posture under
    ``judge_config`` (the fc setting by default); the result's ``score`` is that ε and its
    ``meta`` records attempts and accepted.

    Returns:
        (grasps, info): the GraspSet (possibly empty) and a dict with ``attempts``, ``accepted``
        (how many passed, before keeping ``k``), ``seconds`` and ``taxonomy`` (the taxonomy index
        of each grasp returned; empty when none was accepted).
    """
    config = config or DatagenConfig()
    t0 = time.perf_counter()
    sampler = GraspSampler(hand, obj, config)
    grasps, taxes, _ = generate_shard(sampler, Judge(hand, obj, config.judge), np.random.SeedSequence([seed]), attempts)
    if len(grasps) == 0:
        return grasps, {"attempts": attempts, "accepted": 0, "seconds": time.perf_counter() - t0, "taxonomy": []}
    ranker = Judge(hand, obj, judge_config or JudgeConfig())
    eps = np.array([ranker.static_metrics(grasps, i)["epsilon"] for i in range(len(grasps))])
    order = np.argsort(-eps, kind="stable")[:k]
    best = grasps.subset(order)
    best = dataclasses.replace(best, score=eps[order], meta={"producer": "sampling", "attempts": attempts, "accepted": len(grasps)})
    return best, {"attempts": attempts, "accepted": int(len(grasps)), "seconds": time.perf_counter() - t0, "taxonomy": taxes[order].tolist()}
