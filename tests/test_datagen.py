"""Dataset generation: atomic shards, resumption, determinism across workers, replayed verdicts."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from optigrasp import assets
from optigrasp.dataset import GraspDataset, shard_path
from optigrasp.errors import InvalidDataset
from optigrasp.evaluation import datagen
from optigrasp.evaluation.datagen import DatagenConfig, GraspSampler, object_seed, run_datagen, sample_grasps
from optigrasp.evaluation.judge import Judge, JudgeConfig

CFG = DatagenConfig(attempts_per_shard=10, max_shards_per_object=3)
OBJECTS = ["cylinder_v00", "box_v00"]


def shard_arrays(root):
    out = {}
    ds = GraspDataset(root)
    for s in ds.shards():
        out[(s.object, s.index)] = (s.grasps.wrist_pos.copy(), s.grasps.joints.copy(), s.taxonomy.copy(), s.attempts)
    return out


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        for x, y in zip(a[k], b[k]):
            np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref")
    info = run_datagen("allegro", OBJECTS, root, per_object=3, seed=7, workers=1, config=CFG)
    return root, info


def test_dataset_counts(reference):
    root, info = reference
    assert info["objects"] == 2 and info["grasps"] >= 3
    assert info["grasps"] == sum(info["per_taxonomy"].values())
    ds = GraspDataset(root)
    assert ds.hand == "allegro" and len(ds.taxonomies) == 5
    assert ds.validate()["grasps"] == info["grasps"]


def test_same_seed_same_grasps_with_two_workers(reference, tmp_path):
    root, _ = reference
    run_datagen("allegro", OBJECTS, tmp_path, per_object=3, seed=7, workers=2, config=CFG)
    assert_same(shard_arrays(root), shard_arrays(tmp_path))


def test_resumed_run_equals_uninterrupted_run(reference, tmp_path, monkeypatch):
    root, _ = reference
    real = datagen.write_shard
    calls = {"n": 0}

    def dying(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # killed while writing the second shard
        return real(*args, **kwargs)

    monkeypatch.setattr(datagen, "write_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        run_datagen("allegro", OBJECTS, tmp_path, per_object=3, seed=7, workers=1, config=CFG)
    monkeypatch.setattr(datagen, "write_shard", real)
    run_datagen("allegro", OBJECTS, tmp_path, per_object=3, seed=7, workers=1, config=CFG)
    assert_same(shard_arrays(root), shard_arrays(tmp_path))


def test_a_shard_interrupted_mid_write_is_never_read(reference, tmp_path, monkeypatch):
    root, _ = reference
    import numpy

    real = numpy.savez_compressed

    def half_written(f, **arrays):
        f.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(numpy, "savez_compressed", half_written)
    with pytest.raises(KeyboardInterrupt):
        run_datagen("allegro", OBJECTS[:1], tmp_path, per_object=3, seed=7, workers=1, config=CFG)
    monkeypatch.setattr(numpy, "savez_compressed", real)
    assert not shard_path(tmp_path, OBJECTS[0], 0).exists()
    assert not list((tmp_path / "shards" / OBJECTS[0]).glob("*.npz"))
    run_datagen("allegro", OBJECTS, tmp_path, per_object=3, seed=7, workers=1, config=CFG)
    assert_same(shard_arrays(root), shard_arrays(tmp_path))


def test_other_settings_do_not_mix_into_a_dataset(reference):
    root, _ = reference
    with pytest.raises(InvalidDataset, match="other settings"):
        run_datagen("allegro", OBJECTS, root, per_object=3, seed=8, workers=1, config=CFG)


def test_accepted_grasps_pass_the_seed_test_when_replayed(reference):
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    root, _ = reference
    hand = load_hand("allegro")
    for s in GraspDataset(root).shards():
        if len(s.grasps):
            r = Judge(hand, load_object(s.object), JudgeConfig(setting="seed"))(s.grasps)
            assert r.success.all()


def test_damaged_shard_is_reported(reference, tmp_path):
    import shutil

    root, _ = reference
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    first = next(iter(sorted((copy / "shards").rglob("*.npz"))))
    first.write_bytes(b"garbage")
    with pytest.raises(InvalidDataset, match="unreadable"):
        GraspDataset(copy).validate()
    with pytest.raises(InvalidDataset, match="no index"):
        GraspDataset(tmp_path)


def test_sampler_geometry(allegro):
    from optigrasp.objects import load_object

    s = GraspSampler(allegro, load_object("cylinder_v00"), CFG)
    p, n = np.array([0.1, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])
    t, q, R = s.wrist_pose(p, n, angle=0.7, standoff=0.02)
    np.testing.assert_allclose(R @ s.palm_normal, -n, atol=1e-12)
    np.testing.assert_allclose(t + R @ s.palm_centre, p + 0.02 * n, atol=1e-12)


def test_sampling_planner_returns_the_best(allegro):
    from optigrasp.objects import load_object

    best, stats = sample_grasps(allegro, load_object("cylinder_v00"), k=2, attempts=20, seed=3)
    assert stats["attempts"] == 20 and len(best) == min(2, stats["accepted"])
    assert np.all(np.diff(best.score) <= 0)


@pytest.mark.slow
def test_the_sampler_rejects_fingers_inside_one_another(allegro):
    """Without the check, 18 of 18 accepted grasps on this cylinder had fingers 5 mm deep in one another."""
    from optigrasp.objects import load_object

    obj = load_object("cylinder_v00")
    best, info = sample_grasps(allegro, obj, k=50, attempts=120, seed=1)
    judge = Judge(allegro, obj)
    deepest = max(judge.self_penetration(best.wrist_pos[i], best.wrist_quat[i], best.joints[i]) for i in range(len(best)))
    assert len(best) > 0 and deepest <= DatagenConfig().max_self_penetration_m
    assert len(info["taxonomy"]) == len(best) and info["accepted"] >= len(best)


def test_the_sampler_reports_the_same_keys_when_nothing_is_accepted(allegro):
    from optigrasp.objects import load_object

    best, info = sample_grasps(allegro, load_object("cylinder_v00"), k=2, attempts=1, seed=0)
    assert len(best) == 0 and info["taxonomy"] == [] and set(info) == {"attempts", "accepted", "seconds", "taxonomy"}


def all_grasps(root):
    ds = GraspDataset(root)
    out = {}
    for obj in ds.objects:
        shards = [ds.load_shard(obj, k) for k in ds.shard_indices(obj)]
        out[obj] = (np.concatenate([s.grasps.joints for s in shards]), np.concatenate([s.taxonomy for s in shards]), sum(s.attempts for s in shards))
    return out


def test_pack_keeps_the_grasps_and_generation_continues_after_it(reference, tmp_path):
    import shutil

    from optigrasp.dataset import pack_dataset

    root, info = reference
    packed = tmp_path / "packed"
    shutil.copytree(root, packed)
    before = all_grasps(packed)
    pack_dataset(packed)
    after = all_grasps(packed)
    assert before.keys() == after.keys()
    for obj in before:
        np.testing.assert_array_equal(before[obj][0], after[obj][0])
        np.testing.assert_array_equal(before[obj][1], after[obj][1])
        assert before[obj][2] == after[obj][2]
        assert len(list((packed / "shards" / obj).glob("*.npz"))) == 1
    assert GraspDataset(packed).validate()["grasps"] == info["grasps"]
    # asking for more grasps continues after the packed units, exactly as a fresh run would
    run_datagen("allegro", OBJECTS, packed, per_object=6, seed=7, workers=1, config=CFG)
    fresh = tmp_path / "fresh"
    run_datagen("allegro", OBJECTS, fresh, per_object=6, seed=7, workers=1, config=CFG)
    a, b = all_grasps(packed), all_grasps(fresh)
    for obj in a:
        np.testing.assert_array_equal(a[obj][0], b[obj][0])
        assert a[obj][2] == b[obj][2]


def test_bundled_dataset_is_valid():
    from optigrasp import assets

    ds = GraspDataset(assets.path("datasets", "allegro"))
    info = ds.validate()
    assert ds.hand == "allegro" and info["objects"] >= 50 and info["grasps"] >= 1000
    from optigrasp.objects import object_names

    assert set(ds.objects) <= set(object_names("train"))  # training objects only


@pytest.mark.ray
def test_ray_backend_gives_the_local_dataset(reference, tmp_path):
    """Runs only where the ray extra is installed (pip install 'optigrasp[ray]')."""
    ray = pytest.importorskip("ray")
    root, _ = reference
    try:
        run_datagen("allegro", OBJECTS, tmp_path, per_object=3, seed=7, workers=2, backend="ray", config=CFG)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert_same(shard_arrays(root), shard_arrays(tmp_path))


def test_unknown_backend_is_refused(tmp_path):
    from optigrasp.errors import InvalidConfig

    with pytest.raises(InvalidConfig, match="local, ray"):
        run_datagen("allegro", OBJECTS[:1], tmp_path, per_object=1, seed=7, workers=1, backend="slurm", config=CFG)


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_a_job_needs_a_whole_number_of_workers(tmp_path, bad):
    from optigrasp.errors import InvalidConfig

    with pytest.raises(InvalidConfig, match="workers"):
        run_datagen("allegro", OBJECTS[:1], tmp_path / "out", per_object=1, seed=7, workers=bad, config=CFG)
    assert not (tmp_path / "out").exists()  # refused before any work


def test_a_dataset_shard_reads_as_a_grasp_file():
    """`optigrasp eval DIR/shards/OBJ/K.npz`: hand and joints come from the dataset's index."""
    from optigrasp import GraspSet
    from optigrasp.dataset import GraspDataset

    root = pathlib.Path(__file__).resolve().parents[1] / "assets" / "datasets" / "leap"
    ds = GraspDataset(root)
    obj = ds.objects[0]
    g = GraspSet.load(root / "shards" / obj / "0000.npz")
    assert g.hand == "leap" and g.joint_names == ds.joint_names
    np.testing.assert_array_equal(g.joints, ds.load_shard(obj, 0).grasps.joints)


def test_the_bundled_shadow_dataset_holds_every_taxonomy_within_limits_and_couplings():
    from optigrasp.hands import load_hand

    hand = load_hand("shadow")
    ds = GraspDataset(assets.path("datasets", "shadow"))
    assert tuple(ds.joint_names) == tuple(hand.joint_names)
    joints, taxonomy = [], []
    for obj in ds.objects:
        for k in ds.shard_indices(obj):
            shard = ds.load_shard(obj, k)
            joints.append(shard.grasps.joints)
            taxonomy.append(shard.taxonomy)
    joints, taxonomy = np.concatenate(joints), np.concatenate(taxonomy)
    assert len(joints) >= 5000 and len(ds.objects) == 315
    assert set(taxonomy.tolist()) == set(range(len(hand.taxonomies)))
    assert np.all(joints >= hand.joint_lower - 1e-9) and np.all(joints <= hand.joint_upper + 1e-9)
    for c in hand.couplings:
        np.testing.assert_allclose(joints[:, c.follower], c.ratio * joints[:, c.leader], atol=1e-9)


def test_no_grasp_is_repeated_across_shards(reference):
    """Every shard draws its own attempts: "duplicates nothing" across the shards of an object."""
    root, _ = reference
    ds = GraspDataset(root)
    with_grasps = 0
    for obj in ds.objects:
        shards = [ds.load_shard(obj, k) for k in ds.shard_indices(obj)]
        with_grasps = max(with_grasps, sum(len(s.grasps) > 0 for s in shards))
        rows = np.concatenate([np.hstack([s.grasps.wrist_pos, s.grasps.joints]) for s in shards])
        assert len(np.unique(rows.round(9), axis=0)) == len(rows)
    assert with_grasps >= 2  # some object has grasps in several shards, or this would check nothing
    seeds = {object_seed(7, "x", k).generate_state(2).tobytes() for k in range(5)}
    assert len(seeds) == 5


def test_shadow_taxonomies_respect_limits_and_couplings():
    """Every Shadow synergy's start and end lie within the joint limits, hold J1 = J2 on each
    finger (the tendon coupling) and close at least two fingers, the thumb among them."""
    from optigrasp.hands import load_hand

    hand = load_hand("shadow")
    assert [t.name for t in hand.taxonomies] == ["power", "precision_pinch", "tripod", "lateral", "spherical"]
    md = json.loads(assets.path("hands", "shadow.json").read_text())
    thumb = next(f for f in hand.fingers if "th" in f.name)
    for t in hand.taxonomies:
        for posture in (md["taxonomies"][t.name]["start"], md["taxonomies"][t.name]["end"]):
            q = np.array([posture[n] for n in hand.joint_names])
            assert np.all(q >= hand.joint_lower) and np.all(q <= hand.joint_upper), t.name  # not clipped on loading
            for c in hand.couplings:
                assert q[c.follower] == pytest.approx(c.ratio * q[c.leader]), (t.name, hand.joint_names[c.follower])
        moving = [f for f in hand.fingers if not np.allclose(t.start[list(f.joints)], t.end[list(f.joints)])]
        assert thumb in moving and len(moving) >= 2, t.name


@pytest.mark.slow
def test_every_shadow_taxonomy_yields_accepted_grasps_that_refine_and_judge():
    """On a training box, each synergy gives grasps the seed test accepts; one of them, refined by
    the NLP, keeps its coupling and is judged end to end."""
    from optigrasp.evaluation.datagen import generate_shard
    from optigrasp.evaluation.judge import judge
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import refine

    hand = load_hand("shadow")
    obj = load_object("box_t00")
    sampler = GraspSampler(hand, obj)
    grasps, taxes, per_tax = generate_shard(sampler, Judge(hand, obj, JudgeConfig(setting="seed")), np.random.SeedSequence(0), 120)
    assert set(taxes.tolist()) == set(range(len(hand.taxonomies))), per_tax.tolist()
    result = refine(hand, obj, grasps.subset([0]))
    j = result.grasps.joints[0]
    for c in hand.couplings:
        assert j[c.follower] == pytest.approx(c.ratio * j[c.leader], abs=1e-6)
    verdict = judge(hand, obj, result.grasps)
    assert verdict.success.dtype == bool and len(verdict.success) == 1


def test_a_taxonomy_aims_its_own_point_at_the_object():
    """A synergy with an aim (Shadow's pinch: the thumb and index tips at its end posture) puts
    that point, not the palm's centre, at the surface point minus the aim depth."""
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    hand = load_hand("shadow")
    s = GraspSampler(hand, load_object("cylinder_v00"), CFG)
    pinch = [t.name for t in hand.taxonomies].index("precision_pinch")
    aim, depth = s.aims[pinch]
    assert depth == pytest.approx(0.015) and np.linalg.norm(aim - s.palm_centre) > 0.05  # out at the fingertips
    p, n = np.array([0.1, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    t, q, R = s.wrist_pose(p, n, angle=0.3, standoff=0.02 - depth, aim=aim)
    np.testing.assert_allclose(t + R @ aim, p + (0.02 - depth) * n, atol=1e-12)
    power = [t.name for t in hand.taxonomies].index("power")
    assert s.aims[power][1] == 0.0
