"""plan_grasp(cloud): the front door, its inputs and its command."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

import optigrasp
from optigrasp.cloud_io import read_cloud
from optigrasp.errors import InvalidCheckpoint, InvalidConfig, InvalidPointCloud, UnknownHand
from optigrasp.rotations import quat_to_matrix, random_quat, rotvec_to_matrix


@pytest.fixture(scope="module")
def box_cloud():
    from optigrasp.objects import object_path

    mesh = trimesh.load(object_path("box_v00"), force="mesh")
    points, _ = trimesh.sample.sample_surface(mesh, 2048, seed=0)
    return np.asarray(points)


def clearance(hand, geometry, g, i):
    """The smallest signed distance (m) of grasp ``i`` of ``g``'s posture to ``geometry``."""
    poses = hand.geom_poses(g.wrist_pos[i], g.wrist_quat[i], g.joints[i])
    return min(geometry.shape_distance(geom.shape, T, 0.2, witness=False)[0] for geom, T in zip(hand.geoms, poses))


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "optigrasp.cli", *args], capture_output=True, text=True,
                          env={**os.environ, "MUJOCO_GL": "egl"}, **kw)


@pytest.mark.slow
def test_planned_grasps_pass_the_judge_on_the_true_mesh(box_cloud):
    from optigrasp.objects import load_object

    grasps = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0)
    assert len(grasps) == 2 and grasps.hand == "allegro"
    assert grasps.status[0] == "verified"
    meta = grasps.meta
    assert meta["view"]["decided"] == "complete" and meta["prior"] == "cvae"
    assert set(meta["seconds"]) >= {"input", "view", "geometry", "prior", "refine", "verify", "total"}
    verdict = optigrasp.judge(optigrasp.load_hand("allegro"), load_object("box_v00"), grasps.subset(grasps.status == "verified"))
    assert verdict.success.mean() >= 0.5
    assert np.all(grasps.score[:-1] >= grasps.score[1:]) or grasps.status[-1] != "verified"


def test_a_moved_cloud_gives_moved_grasps(box_cloud, rng):
    R = quat_to_matrix(random_quat(rng))
    c = rng.uniform(-0.5, 0.5, 3)
    shuffled = rng.permutation(len(box_cloud))
    a = optigrasp.plan_grasp(box_cloud, num_grasps=4, refine="none", verify=None, seed=2)
    b = optigrasp.plan_grasp((box_cloud @ R.T + c)[shuffled], num_grasps=4, refine="none", verify=None, seed=2)
    np.testing.assert_allclose(b.wrist_pos, a.wrist_pos @ R.T + c, atol=1e-6)
    np.testing.assert_allclose(quat_to_matrix(b.wrist_quat), R @ quat_to_matrix(a.wrist_quat), atol=1e-6)
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-6)
    assert list(a.status) == ["unrefined"] * 4


def test_the_learned_refinement_and_its_nlp_warm_start_plan(box_cloud):
    learned = optigrasp.plan_grasp(box_cloud, num_grasps=3, refine="learned", verify=None, seed=1)
    coarse = optigrasp.plan_grasp(box_cloud, num_grasps=3, refine="none", verify=None, seed=1)
    assert list(learned.status) == ["learned"] * 3 and learned.meta["refine"] == "learned"
    assert np.abs(learned.joints - coarse.joints).max() > 1e-4  # the steps changed the prior's grasps
    warm = optigrasp.plan_grasp(box_cloud, num_grasps=2, refine="learned+nlp", verify=None, seed=1)
    assert len(warm) == 2 and set(warm.status) <= {"ok", "penetration", "solver_failed", "no_contact"}
    assert warm.meta["ipopt_iterations_mean"] > 0
    with pytest.raises(InvalidConfig, match="learned_steps"):
        optigrasp.PlanConfig(learned_steps=4)


def test_verification_allows_the_share_of_the_judges_limits_asked_for(box_cloud):
    """``verify_tolerance``: a grasp verified at the protocol's limits fails verification when the
    object may move only 50 µm (it always moves more under a 1 N push)."""
    loose = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(candidates=1))
    assert "verified" in set(loose.status)
    strict = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(candidates=1, verify_tolerance=0.001))
    assert "verified" not in set(strict.status) and "failed_dropped" in set(strict.status)
    with pytest.raises(InvalidConfig, match="verify_tolerance"):
        optigrasp.PlanConfig(verify_tolerance=0.0)
    # the protocol's full pushes (settling off) give the same verdicts as the default shortcut
    full = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(candidates=1, verify_settle_m=0.0))
    assert full.status.tolist() == loose.status.tolist()
    with pytest.raises(InvalidConfig, match="verify_settle"):
        optigrasp.PlanConfig(verify_settle_m=-1.0)
    # the quiet chunks that end a push reach the verification judge; a push needs at least one
    assert optigrasp.PlanConfig(verify_settle_chunks=3).verification_judge_config().settle_chunks == 3
    for bad in (0, 1.5):
        with pytest.raises(InvalidConfig, match="verify_settle_chunks"):
            optigrasp.PlanConfig(verify_settle_chunks=bad)
    # verify_fields: the judge's own fields for verification. Nearly without friction a grasp may
    # still hold (a hand wrapped round a box needs none), so the check replays the plan's grasps on
    # a judge with those fields: its verdicts are the plan's
    from optigrasp.evaluation.judge import Judge
    from optigrasp.geometry import ObjectGeometry

    slip = optigrasp.PlanConfig(candidates=1, surface_offset_m=0.0, verify_fields=(("friction", (0.01, 0.0)),))
    assert slip.verification_judge_config().friction == (0.01, 0.0)
    slippery = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=slip)
    judge = Judge(optigrasp.load_hand("allegro"), ObjectGeometry.from_cloud(box_cloud), slip.verification_judge_config())
    replayed = [i for i, status in enumerate(slippery.status) if status == "verified" or status.startswith("failed_")]
    assert replayed
    assert [judge.rows(slippery.subset([i]), metrics=False)[0]["success"] for i in replayed] == [slippery.status[i] == "verified" for i in replayed]
    with pytest.raises(InvalidConfig, match="not JudgeConfig fields"):
        optigrasp.PlanConfig(verify_fields=(("friction_coefficient", 0.5),))
    # a limit given in verify_fields is the limit, over the tolerance's share of the protocol's
    tight = optigrasp.PlanConfig(verify_tolerance=0.5, verify_fields=(("max_rotation_deg", 9.0),))
    assert tight.verification_judge_config().max_rotation_deg == 9.0
    assert tight.verification_judge_config().max_translation_m == pytest.approx(0.025)
    assert tight.verification_judge_config(partial=True).max_rotation_deg == 9.0


def test_a_completed_view_is_verified_at_its_own_share_of_the_limits(box_cloud):
    """``partial_verify_tolerance`` replaces ``verify_tolerance`` for a completed single view, and
    only there: at 50 µm nothing verifies on the view, while the complete cloud is unchanged."""
    from optigrasp.objects import object_path
    from optigrasp.views import partial_view

    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    few = dict(candidates=3, extra_rounds=0, partial_verify_depth_scales=())  # the planned guess alone
    loose = optigrasp.plan_grasp(view.points, num_grasps=2, seed=0, config=optigrasp.PlanConfig(partial_verify_tolerance=1.0, **few))
    strict = optigrasp.plan_grasp(view.points, num_grasps=2, seed=0, config=optigrasp.PlanConfig(partial_verify_tolerance=0.001, **few))
    assert loose.meta["view"]["completed"] and "verified" in set(loose.status)
    assert "verified" not in set(strict.status) and "failed_dropped" in set(strict.status)
    complete = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(candidates=1, partial_verify_tolerance=0.001))
    assert "verified" in set(complete.status)
    with pytest.raises(InvalidConfig, match="partial_verify_tolerance"):
        optigrasp.PlanConfig(partial_verify_tolerance=1.5)


@pytest.mark.parametrize("others", [dict(partial_verify_rolls_deg=(90.0,)), dict(partial_verify_depth_scales=(0.8, 1.2))])
def test_a_view_verified_on_other_guesses_at_its_hidden_side(others):
    """A grasp verified on the completed view is verified only if it also holds on each other guess
    at the hidden side: the completion of the view rolled about the viewing axis
    (``partial_verify_rolls_deg``), the completion with its depth behind the view scaled
    (``partial_verify_depth_scales``); here a bowl's view, where a grasp does not. A roll of 0 and
    a depth scale of 1 (the same guess) change nothing."""
    from optigrasp.evaluation.judge import Judge
    from optigrasp.geometry import ObjectGeometry
    from optigrasp.objects import object_path
    from optigrasp.planner import PlanConfig, _carved_and_widened
    from optigrasp.prior.completion import complete_view, load_completion
    from optigrasp.views import partial_view

    view = partial_view(trimesh.load(object_path("bowl_v00"), force="mesh"), seed=1)
    few = dict(candidates=2, extra_rounds=0, partial_verify_tolerance=1.0, partial_verify_depth_scales=())
    if "partial_verify_rolls_deg" in others:
        base = optigrasp.plan_grasp(view.points, num_grasps=2, seed=0, config=PlanConfig(**few))
        same = optigrasp.plan_grasp(view.points, num_grasps=2, seed=0,
                                    config=PlanConfig(**{**few, "partial_verify_rolls_deg": (0.0,), "partial_verify_depth_scales": (1.0,)}))
        assert same.status.tolist() == base.status.tolist() and "verified" in set(base.status)
        np.testing.assert_array_equal(same.wrist_pos, base.wrist_pos)
    config = PlanConfig(**{**few, **others})
    model = load_completion(None)
    seen = set()
    for seed in range(8):  # which grasps hold varies with the seed (and the BLAS kernels): every plan must obey
        planned = optigrasp.plan_grasp(view.points, num_grasps=2, seed=seed, config=config)
        if seed == 0:
            first = planned  # for the order of the guesses, below
        # the other guesses, built here as the planner builds them: every grasp verified holds on each
        guesses = [_carved_and_widened(complete_view(view.points, "learned", seed=seed, model=model), view.points, config, depth_scale=f)
                   for f in config.partial_verify_depth_scales]
        for roll in config.partial_verify_rolls_deg:
            R = rotvec_to_matrix(np.array([0.0, 0.0, np.radians(roll)]))  # about the viewing axis, z
            guesses.append(_carved_and_widened(complete_view(view.points @ R.T, "learned", seed=seed, model=model) @ R, view.points, config))
        judges = [Judge(optigrasp.load_hand("allegro"), ObjectGeometry.from_cloud(g), config.verification_judge_config(partial=True, other=True)) for g in guesses]
        holds = [all(j.rows(planned.subset([i]), metrics=False)[0]["success"] for j in judges) for i in range(len(planned))]
        assert all(held for held, status in zip(holds, planned.status) if status == "verified")
        assert not any(held for held, status in zip(holds, planned.status) if status.endswith("_elsewhere"))
        # verified first, then what held on the planned guess only, then the rest
        tiers = [0 if status == "verified" else 1 if status.endswith("_elsewhere") else 2 for status in planned.status]
        assert tiers == sorted(tiers)
        seen |= {"elsewhere" if status.endswith("_elsewhere") else str(status) for status in planned.status}
        if {"verified", "elsewhere"} <= seen:
            break
    assert {"verified", "elsewhere"} <= seen
    if "partial_verify_depth_scales" in others:  # the order of the guesses changes the work, not the grasps
        reverse = PlanConfig(**{**few, "partial_verify_depth_scales": others["partial_verify_depth_scales"][::-1]})
        np.testing.assert_array_equal(optigrasp.plan_grasp(view.points, num_grasps=2, seed=0, config=reverse).wrist_pos, first.wrist_pos)


def test_the_depth_behind_a_view_is_scaled_and_nothing_else():
    """``scale_hidden_depth``: a completed point behind the seen surface keeps its place across the
    view and its depth behind the surface is scaled; points on or before the surface do not move.
    Bad factors for ``partial_verify_depth_scales`` are refused."""
    from optigrasp.planner import PlanConfig, scale_hidden_depth

    g = np.linspace(-0.02, 0.02, 21)
    patch = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    patch = np.c_[patch, 0.001 * patch[:, 0] / 0.02]  # a slightly tilted surface, z = x / 20
    pts = np.array([[0.02, 0.0, 0.031], [0.0, 0.0, -0.002], patch[5]])
    out = scale_hidden_depth(pts, patch, 0.5)
    np.testing.assert_allclose(out, [[0.02, 0.0, 0.001 + 0.5 * 0.03], pts[1], patch[5]])
    np.testing.assert_array_equal(scale_hidden_depth(pts, patch, 1.0), pts)
    for bad in ((0.1,), (float("nan"),), "0.8", tuple([1.0] * 9)):
        with pytest.raises(InvalidConfig, match="partial_verify_depth_scales"):
            PlanConfig(partial_verify_depth_scales=bad)
    with pytest.raises(InvalidConfig, match="partial_other_tolerance"):
        PlanConfig(partial_other_tolerance=0.0)
    with pytest.raises(InvalidConfig, match="partial_verify_rolls_deg"):
        PlanConfig(partial_verify_rolls_deg="90")


def test_more_candidates_are_drawn_while_too_few_are_verified(box_cloud):
    """``extra_rounds``: when every candidate is used up short of the grasps asked for, more are
    drawn (with seeds derived from the plan's), at most that many times."""
    strict = dict(candidates=1, verify_tolerance=0.001)  # nothing holds that still
    once = optigrasp.plan_grasp(box_cloud, num_grasps=2, refine="none", seed=3, config=optigrasp.PlanConfig(extra_rounds=0, **strict))
    assert once.meta["candidates_processed"] == 2 and once.meta["prior_rounds"] == 1
    more = optigrasp.plan_grasp(box_cloud, num_grasps=2, refine="none", seed=3, config=optigrasp.PlanConfig(extra_rounds=2, **strict))
    assert more.meta["candidates_processed"] == 6 and more.meta["prior_rounds"] == 3
    assert "verified" not in set(more.status)
    with pytest.raises(InvalidConfig, match="extra_rounds"):
        optigrasp.PlanConfig(extra_rounds=-1)


def test_only_verified_grasps_below_the_count_residual_end_the_plan(box_cloud, monkeypatch):
    """``count_residual``: a verified grasp whose grip residual is not below it does not count
    toward the grasps asked for, so the plan goes on; it is still returned, ranked after the
    verified grasps that count (lower residual first)."""
    config = dict(candidates=2, extra_rounds=0)
    plain = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(count_residual=None, **config))
    assert plain.meta["candidates_processed"] < 4 and list(plain.status) == ["verified", "verified"]
    strict = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(count_residual=1e-9, **config))
    assert strict.meta["candidates_processed"] == 4  # no refined grasp balances to 1e-9: all are replayed
    verified = strict.status == "verified"
    assert verified.sum() >= 2 and verified[: verified.sum()].all()  # verified first
    assert np.all(np.diff(strict.score[verified]) <= 0)  # then by residual
    # none counts, so each ok candidate is replayed after the loop, best residual first, until
    # two are verified: the grasps are those of replaying each in turn
    assert plain.meta["replays_deferred"] == 0 and strict.meta["replays_deferred"] >= strict.meta["deferred_replayed"] >= 2
    import optigrasp.planner as planner

    verify_in_turn = planner._Stages.__init__
    monkeypatch.setattr(planner._Stages, "__init__", lambda self, *a, **k: verify_in_turn(self, *a, **{**k, "defer_residual": None}))
    in_turn = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, config=optigrasp.PlanConfig(count_residual=1e-9, **config))
    assert in_turn.meta["replays_deferred"] == 0
    assert list(in_turn.status) == list(strict.status) and np.array_equal(in_turn.joints, strict.joints)
    assert np.array_equal(in_turn.wrist_pos, strict.wrist_pos)
    # a completed single view alike
    from optigrasp.objects import object_path
    from optigrasp.views import partial_view

    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1).points
    counted = {}
    for limit in (None, 1e-9):
        g = optigrasp.plan_grasp(view, num_grasps=1, seed=0, config=optigrasp.PlanConfig(count_residual=limit, candidates=6, extra_rounds=0))
        assert g.meta["view"]["completed"]
        counted[limit] = g.meta["candidates_processed"]
    assert counted[None] < counted[1e-9] == 6
    with pytest.raises(InvalidConfig, match="count_residual"):
        optigrasp.PlanConfig(count_residual=0.0)


def test_a_verified_complete_cloud_is_refined_without_the_repair(box_cloud, monkeypatch):
    """``complete_refine_fields`` (no repair solve) reaches the NLP of a verified complete cloud,
    and only there: an unverified plan and a single view keep the hand's repair;
    ``partial_refine_fields`` (by default none; a verified plan retries below ``count_residual``) that of a
    verified single view, and only there."""
    from optigrasp.objects import object_path
    from optigrasp.solvers import refine as refine_module
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.views import partial_view

    seen = []
    original = refine_module.Refiner.__init__

    def spy(self, hand, obj, config=None, *args, **kwargs):
        seen.append(config)
        original(self, hand, obj, config, *args, **kwargs)

    monkeypatch.setattr(refine_module.Refiner, "__init__", spy)
    few = optigrasp.PlanConfig(candidates=1, extra_rounds=0, partial_verify_depth_scales=())
    hand_default = RefineConfig.for_hand(optigrasp.load_hand("allegro")).repair_residual
    assert hand_default > 0
    verified = optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, config=few)
    assert seen[-1].repair_residual == 0.0 and verified.meta["refine_fields"]["repair_residual"] == 0.0
    unverified = optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, verify=None, config=few)
    assert seen[-1].repair_residual == hand_default and "repair_residual" not in unverified.meta["refine_fields"]
    retry_default = RefineConfig.for_hand(optigrasp.load_hand("allegro")).retry_residual
    # a verified plan retries every grasp that could not count (count_residual), an unverified
    # one keeps the refinement's own retries
    assert retry_default > few.count_residual and seen[-1].retry_residual == retry_default
    assert seen[-2].retry_residual == few.count_residual == verified.meta["refine_fields"]["retry_residual"]
    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    optigrasp.plan_grasp(view.points, num_grasps=1, seed=0, config=few)
    assert seen[-1].repair_residual == hand_default and seen[-1].retry_residual == few.count_residual  # the defaults: retries on
    # partial_refine_fields reach a verified single view's refinement, not an unverified one's
    no_retry = dataclasses.replace(few, partial_refine_fields=(("retry_residual", 0.0),))
    planned = optigrasp.plan_grasp(view.points, num_grasps=1, seed=0, config=no_retry)
    assert seen[-1].retry_residual == 0.0 and planned.meta["refine_fields"]["retry_residual"] == 0.0
    optigrasp.plan_grasp(view.points, num_grasps=1, seed=0, verify=None, config=no_retry)
    assert seen[-1].retry_residual == retry_default
    kept = optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, config=optigrasp.PlanConfig(candidates=1, extra_rounds=0, complete_refine_fields=()))
    assert seen[-1].repair_residual == hand_default and kept.meta["refine_fields"]["squeeze_force_n"] == 8.0
    with pytest.raises(InvalidConfig, match="repair_residual"):
        optigrasp.PlanConfig(complete_refine_fields=(("repair_residual", -1.0),))
    with pytest.raises(InvalidConfig, match="retry_residual"):
        optigrasp.PlanConfig(partial_refine_fields=(("retry_residual", -1.0),))
    assert optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, refine="none", verify=None).meta["refine_fields"] is None


def test_grasps_closer_than_the_minimum_clearance_are_not_kept_as_ok(box_cloud):
    """``min_clearance_m``: a refined grasp whose posture comes closer than this to the cloud's
    geometry is ``too_close`` (not replayed, ranked below the ok ones)."""
    from optigrasp.geometry import ObjectGeometry

    hand = optigrasp.load_hand("allegro")
    geometry = ObjectGeometry.from_cloud(box_cloud)

    base = optigrasp.plan_grasp(box_cloud, num_grasps=3, verify=None, seed=5, config=optigrasp.PlanConfig(min_clearance_m=0.0, reopen_rad=0.0, surface_offset_m=0.0))
    assert "too_close" not in set(base.status)
    gaps = np.array([clearance(hand, geometry, base, i) for i in range(len(base))])
    # a minimum between the two smallest clearances: the closest grasp, and only it, is too close
    limit = float(np.mean(np.sort(gaps)[:2]))
    checked = optigrasp.plan_grasp(box_cloud, num_grasps=3, verify=None, seed=5, config=optigrasp.PlanConfig(min_clearance_m=limit, reopen_rad=0.0, surface_offset_m=0.0))
    assert checked.status.tolist() == ["ok", "ok", "too_close"]  # ranked below the ok ones
    assert all((checked.status[i] == "too_close") == (clearance(hand, geometry, checked, i) < limit) for i in range(3))
    with pytest.raises(InvalidConfig, match="min_clearance_m"):
        optigrasp.PlanConfig(min_clearance_m=-0.001)


def test_the_surface_offset_grows_the_planned_geometry(box_cloud):
    """``surface_offset_m``: the geometry is built from the cloud's points moved out along their
    normals by this much, so a grasp the planner calls ok keeps ``min_clearance_m`` from the grown
    surface, about the offset more from the cloud's own."""
    from optigrasp.geometry import ObjectGeometry, cloud_normals

    hand = optigrasp.load_hand("allegro")
    geometry = ObjectGeometry.from_cloud(box_cloud)
    offset = 0.002
    pts, normals = cloud_normals(box_cloud)
    grown = ObjectGeometry.from_cloud(pts + offset * normals)
    depth = -grown.query(box_cloud).distance  # the cloud's points lie inside the grown surface by the offset
    assert abs(np.median(depth) - offset) < 0.0003

    config = optigrasp.PlanConfig(surface_offset_m=offset, reopen_rad=0.0)
    g = optigrasp.plan_grasp(box_cloud, num_grasps=3, verify=None, seed=5, config=config)
    ok = np.flatnonzero(g.status == "ok")
    assert len(ok)
    # every ok grasp keeps the minimum clearance from the grown surface it was planned on, and from
    # the cloud's own about the offset more (the two solids' convex pieces differ by tenths of a
    # millimetre here and there: at the median)
    assert all(clearance(hand, grown, g, i) >= config.min_clearance_m - 1e-5 for i in ok)
    assert np.median([clearance(hand, geometry, g, i) - clearance(hand, grown, g, i) for i in ok]) >= offset - 0.0005
    with pytest.raises(InvalidConfig, match="surface_offset_m"):
        optigrasp.PlanConfig(surface_offset_m=-0.001)


def test_the_normals_orientation_reaches_every_geometry_of_a_plan(box_cloud, monkeypatch):
    """``orientation_dilations`` reaches every normal estimate and every geometry a plan builds:
    a complete cloud's (the surface offset's normals, the geometry), a completed view's (the
    margin's normals, the geometry) and those of its other guesses at the hidden side."""
    from optigrasp import geometry as geometry_module
    from optigrasp.objects import object_path
    from optigrasp.views import partial_view

    seen = []
    original = geometry_module._cloud_solid_and_normals

    def spy(points, viewpoint, config):
        seen.append(config.orientation_dilations)
        return original(points, viewpoint, config)

    monkeypatch.setattr(geometry_module, "_cloud_solid_and_normals", spy)
    few = dict(candidates=1, extra_rounds=0, orientation_dilations=2)
    optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, config=optigrasp.PlanConfig(**few))
    assert seen == [2, 2]  # the offset's normals, the geometry
    seen.clear()
    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    optigrasp.plan_grasp(view.points, num_grasps=1, seed=0, config=optigrasp.PlanConfig(**few, partial_verify_depth_scales=(1.2,)))
    assert seen == [2, 2, 2, 2]  # the planned guess's margin and geometry, the deeper guess's
    seen.clear()
    optigrasp.plan_grasp(box_cloud, num_grasps=1, seed=0, config=optigrasp.PlanConfig(candidates=1, extra_rounds=0))
    assert seen == [1, 1]
    for bad in (0, 5, 1.5):
        with pytest.raises(InvalidConfig, match="orientation_dilations"):
            optigrasp.PlanConfig(orientation_dilations=bad)


def test_a_too_close_grasp_has_its_fingers_opened_to_the_clearance(box_cloud):
    """``reopen_rad``: the fingers of a grasp that comes too close are opened (their closing
    joints only, toward open) until each clears ``reopen_clearance_m``; a grasp whose palm is
    too close, or whose finger needs more than the angle allowed, is not."""
    from optigrasp.geometry import ObjectGeometry
    from optigrasp.solvers.config import RefineConfig
    from optigrasp.solvers.refine import Refiner

    hand = optigrasp.load_hand("allegro")
    nlp = Refiner(hand, ObjectGeometry.from_cloud(box_cloud), RefineConfig.for_hand(hand, dict(optigrasp.PlanConfig().refine_fields)))
    lin = nlp.linearizer

    def touching():  # (t, q, joints) of planned grasps with one finger closed until it touches the geometry
        for seed in range(5, 13):
            # planned on the cloud's own geometry, the one opened against below
            g = optigrasp.plan_grasp(box_cloud, num_grasps=2, verify=None, seed=seed, config=optigrasp.PlanConfig(surface_offset_m=0.0))
            for i in range(len(g)):
                t, q, th = g.wrist_pos[i], g.wrist_quat[i], g.joints[i]
                for idx, angle, touches in nlp.closures_to_contact(t, q, th):
                    if touches and angle > 0:
                        closed = np.array(th, dtype=float)
                        closed[idx] += angle * hand.closing[idx]
                        yield t, q, hand.clip_joints(closed)

    # the first such grasp that can be opened (whether the rest of the hand clears the minimum
    # depends on the grasp, hence the search)
    t, q, closed, opened = next((t, q, c, o) for t, q, c in touching() if (o := nlp.open_to_clearance(t, q, c, 0.0005, 0.001, 0.15)) is not None)
    assert lin.min_distance(t, q, closed, cutoff=0.01) < 0.0005
    assert lin.min_distance(t, q, opened, cutoff=0.01) >= 0.0005
    moved = np.flatnonzero(opened != closed)
    assert len(moved) and (hand.closing[moved] != 0).all()  # closing joints only
    assert ((opened - closed) * hand.closing <= 1e-12).all()  # and toward open
    low = nlp.open_to_clearance(t, q, closed, 0.0005, 0.0, 0.15)  # a target below the minimum: the minimum
    at_minimum = nlp.open_to_clearance(t, q, closed, 0.0005, 0.0005, 0.15)
    assert (low is None) == (at_minimum is None) and (low is None or np.array_equal(low, at_minimum))
    assert low is None or lin.min_distance(t, q, low, cutoff=0.01) >= 0.0005
    assert nlp.open_to_clearance(t, q, closed, 0.0005, 0.001, 0.005) is None  # too small an angle
    assert nlp.open_to_clearance(t, q, closed, 0.2, 0.001, 0.15) is None  # the palm is within 20 cm
    with pytest.raises(InvalidConfig, match="reopen_rad"):
        optigrasp.PlanConfig(reopen_rad=-0.1)


def test_two_workers_plan_the_grasps_of_one(box_cloud):
    one = optigrasp.plan_grasp(box_cloud, num_grasps=3, seed=4, config=optigrasp.PlanConfig(candidates=2))
    two = optigrasp.plan_grasp(box_cloud, num_grasps=3, seed=4, workers=2, config=optigrasp.PlanConfig(candidates=2))
    np.testing.assert_array_equal(two.wrist_pos, one.wrist_pos)
    np.testing.assert_array_equal(two.squeeze_joints, one.squeeze_joints)
    assert two.status.tolist() == one.status.tolist() and "verified" in set(one.status)
    assert two.meta["candidates_processed"] == one.meta["candidates_processed"] and two.meta["workers"] == 2


def test_same_seed_same_grasps(box_cloud):
    a = optigrasp.plan_grasp(box_cloud, num_grasps=2, verify=None, seed=5)
    b = optigrasp.plan_grasp(box_cloud, num_grasps=2, verify=None, seed=5)
    np.testing.assert_array_equal(a.wrist_pos, b.wrist_pos)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert list(a.status) == list(b.status)


def test_the_time_budget_is_honoured(box_cloud):
    """With a budget, no candidate starts after it has passed (the first always runs)."""
    t0 = time.perf_counter()
    grasps = optigrasp.plan_grasp(box_cloud, num_grasps=2, seed=0, time_budget_s=0.01, config=optigrasp.PlanConfig(candidates=20))
    assert grasps.meta["candidates_processed"] == 1 < grasps.meta["candidates"] == 40
    assert len(grasps) == 1 and time.perf_counter() - t0 < 60


def test_a_single_view_is_recognised(box_cloud):
    from optigrasp.objects import object_path
    from optigrasp.views import partial_view

    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    grasps = optigrasp.plan_grasp(view.points, num_grasps=1, refine="none", verify=None)
    assert grasps.meta["view"]["decided"] == "partial" and grasps.meta["view"]["completion"] == "learned"
    assert grasps.meta["view"]["completed"] and "completion" in grasps.meta["seconds"]
    raw = optigrasp.plan_grasp(view.points, num_grasps=1, refine="none", verify=None, completion="none")
    assert raw.meta["view"]["decided"] == "partial" and not raw.meta["view"]["completed"]
    told = optigrasp.plan_grasp(view.points, num_grasps=1, refine="none", verify=None, view="complete")
    assert told.meta["view"]["decided"] == "complete" and told.meta["view"]["completion"] is None
    with pytest.raises(InvalidConfig, match="completion must be one of"):
        optigrasp.plan_grasp(view.points, completion="poisson")


def test_stray_points_are_dropped_before_planning(box_cloud, rng):
    from tests.fixtures import far_from

    stray = far_from(box_cloud, 0.015, rng)  # 1.5 cm or more off the box: the plan is the plan of the box's own points
    kwargs = dict(num_grasps=2, verify=None, seed=0)  # the seed completed was made with
    clean = optigrasp.plan_grasp(box_cloud, **kwargs)
    dirty = optigrasp.plan_grasp(np.concatenate([box_cloud, stray]), **kwargs)
    assert clean.meta["stray_points_dropped"] == 0 and dirty.meta["stray_points_dropped"] == 20
    assert dirty.meta["cloud_points"] == len(box_cloud)
    np.testing.assert_array_equal(dirty.wrist_pos, clean.wrist_pos)
    np.testing.assert_array_equal(dirty.joints, clean.joints)
    kept = optigrasp.plan_grasp(np.concatenate([box_cloud, stray]), **kwargs, config=optigrasp.PlanConfig(stray_spacing_factor=0))
    assert kept.meta["stray_points_dropped"] == 0 and kept.meta["cloud_points"] == len(box_cloud) + 20
    with pytest.raises(InvalidConfig, match="stray_spacing_factor"):
        optigrasp.PlanConfig(stray_spacing_factor=1.0)
    # too few points left once the strays are gone: the error says why
    corner = box_cloud[np.argsort(np.linalg.norm(box_cloud - box_cloud.max(axis=0), axis=1))[:60]]
    direction = rng.normal(size=(20, 3))
    apart = corner.mean(axis=0) + 0.1 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    with pytest.raises(InvalidPointCloud, match="60 distinct points.*after 20 stray points were dropped"):
        optigrasp.plan_grasp(np.concatenate([corner, apart]), **kwargs)


def test_planning_cloud_is_what_the_plan_is_made_on(box_cloud, rng, tmp_path):
    """``planning_cloud``: the stages before the prior, as ``plan_grasp`` runs them (strays
    dropped, a single view completed behind what the camera saw), and planned on by
    ``plan_grasp`` without running them again; ``plan --render`` draws the grasps on it."""
    from optigrasp.objects import object_path
    from optigrasp.planner import planning_cloud
    from optigrasp.views import partial_view
    from tests.fixtures import far_from

    made = planning_cloud(np.concatenate([box_cloud, far_from(box_cloud, 0.015, rng)]))
    assert made.stray_points_dropped == 20 and len(made.points) == len(box_cloud) and made.view["decided"] == "complete"
    clean = planning_cloud(box_cloud)
    assert len(made.geometry.pieces) == len(clean.geometry.pieces)
    np.testing.assert_array_equal(made.planned_on, clean.planned_on)

    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    completed = planning_cloud(view.points)
    assert completed.view["decided"] == "partial" and completed.view["completed"]
    assert len(completed.planned_on) > len(view.points)
    depth = lambda pts: np.ptp(pts[:, 2])  # along the viewing axis: the completion reaches behind the view
    assert depth(completed.planned_on) > depth(view.points) + 0.01
    with pytest.raises(InvalidConfig, match="completion"):
        planning_cloud(view.points, completion="guess")

    # planned on as made: the grasps plan_grasp gives the view itself; the stages' arguments may
    # be left out or repeated, not changed
    kwargs = dict(num_grasps=2, verify=None, seed=0)  # the seed completed was made with
    direct = optigrasp.plan_grasp(view.points, **kwargs)
    again = optigrasp.plan_grasp(completed, **kwargs)
    np.testing.assert_array_equal(again.joints, direct.joints)
    np.testing.assert_array_equal(again.wrist_pos, direct.wrist_pos)
    assert again.meta["view"] == direct.meta["view"] and "completion" in again.meta["seconds"]
    optigrasp.plan_grasp(completed, completion="learned", config=optigrasp.PlanConfig(), **kwargs)
    for changed, match in ((dict(view="complete"), "view='complete'.*made with view='auto'"), (dict(completion="mirror"), "completion"),
                           (dict(config=optigrasp.PlanConfig(candidates=2)), "config differs"), (dict(support_plane=(0, 0, 1, 1)), "support_plane differs")):
        with pytest.raises(InvalidConfig, match=match):
            optigrasp.plan_grasp(completed, **changed, **kwargs)

    np.save(tmp_path / "view.npy", view.points)
    r = run("plan", str(tmp_path / "view.npy"), "--num", "1", "--no-verify", "--render", str(tmp_path / "p.png"), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["render"] == str(tmp_path / "p.png")
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_completed_view_is_solid_behind_what_the_camera_sees():
    """The learned completion adds the far side: the prior's candidates then surround the object,
    and the grasps' geometry reaches behind the view (here: the box's hidden back face)."""
    from optigrasp.objects import object_path
    from optigrasp.prior.completion import complete_cloud
    from optigrasp.views import partial_view

    mesh = trimesh.load(object_path("box_v00"), force="mesh")
    view = partial_view(mesh, seed=1)
    full = complete_cloud(view.points)
    truth = trimesh.sample.sample_surface(mesh, 4096, seed=0)[0]
    to_cloud = np.linalg.inv(view.cloud_to_object)
    truth = truth @ to_cloud[:3, :3].T + to_cloud[:3, 3]
    from scipy.spatial import cKDTree

    # most of the hidden surface (farther from the camera than every seen point) is within 1 cm of the completion
    hidden = truth[truth[:, 2] > view.points[:, 2].max()]
    assert len(hidden) > 100 and np.mean(cKDTree(full).query(hidden)[0] < 0.01) > 0.8
    assert np.mean(cKDTree(view.points).query(hidden)[0] < 0.01) < 0.5  # which the view alone does not reach


def test_the_carve_drops_completed_points_the_camera_would_have_seen():
    """``completion_carve_m``: completed points beside the view's outline or in front of its
    surface go, those behind the surface stay; on a real completion the points that go lie
    farther from the true surface than those that stay."""
    from optigrasp.objects import object_path
    from optigrasp.planner import PlanConfig, carve_view
    from optigrasp.prior.completion import complete_cloud
    from optigrasp.views import partial_view

    # a flat patch seen face-on: z = 0 over [-2, 2] cm in x and y
    g = np.linspace(-0.02, 0.02, 21)
    patch = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    patch = np.c_[patch, np.zeros(len(patch))]
    behind, before, beside = [0.0, 0.0, 0.03], [0.0, 0.0, -0.01], [0.03, 0.0, 0.03]
    kept = carve_view(np.array([behind, before, beside]), patch, 0.004)
    np.testing.assert_array_equal(kept, [behind])

    mesh = trimesh.load(object_path("torus_v00"), force="mesh")
    view = partial_view(mesh, seed=1)
    full = complete_cloud(view.points)
    kept = carve_view(full, view.points, 0.004)
    assert 0 < len(full) - len(kept) < 0.2 * len(full)
    to_object = view.cloud_to_object
    from scipy.spatial import cKDTree

    gone = full[cKDTree(kept).query(full)[0] > 0]
    distance = lambda pts: np.abs(trimesh.proximity.signed_distance(mesh, pts @ to_object[:3, :3].T + to_object[:3, 3]))  # noqa: E731
    assert distance(gone).mean() > 1.5 * distance(kept).mean()
    with pytest.raises(InvalidConfig, match="completion_carve_m"):
        PlanConfig(completion_carve_m=-0.001)


def test_the_completion_margin_moves_only_what_the_view_did_not_see():
    """``completion_margin_m``: completed points far from the view move out by the margin, nearer
    ones by less, the view's own points not at all."""
    from scipy.spatial import cKDTree

    from optigrasp.geometry import ObjectGeometry
    from optigrasp.objects import object_path
    from optigrasp.planner import PlanConfig, widen_uncertain
    from optigrasp.prior.completion import complete_cloud
    from optigrasp.views import partial_view

    view = partial_view(trimesh.load(object_path("box_v00"), force="mesh"), seed=1)
    planned_on = np.concatenate([view.points, complete_cloud(view.points)])
    geometry = ObjectGeometry.from_cloud(planned_on)
    widened = widen_uncertain(geometry.surface_points, geometry.surface_normals, view.points, 0.003, 0.02)
    moved = np.linalg.norm(widened - geometry.surface_points, axis=1)
    far = cKDTree(view.points).query(geometry.surface_points)[0]
    assert np.all(moved <= 0.003 + 1e-12) and np.all(moved[far == 0] == 0)
    np.testing.assert_allclose(moved[far >= 0.02], 0.003)
    assert (far >= 0.02).sum() > 100
    # out, not in: the widened geometry is larger and holds the completion where it was uncertain
    wider = ObjectGeometry.from_cloud(widened)
    assert wider.pieces_volume > geometry.pieces_volume
    assert np.mean(wider.contains(geometry.surface_points[far >= 0.02])) > 0.9
    with pytest.raises(InvalidConfig, match="completion_margin_m"):
        PlanConfig(completion_margin_m=0.5)


@pytest.mark.parametrize("cloud,error,match", [
    (np.zeros((100, 2)), InvalidPointCloud, r"shape \(N, 3\)"),
    (np.full((100, 3), np.nan), InvalidPointCloud, "NaN"),
    (np.random.default_rng(0).normal(size=(20, 3)) * 0.05, InvalidPointCloud, "at least 64"),
    (np.random.default_rng(0).normal(size=(500, 3)) * 50.0, InvalidPointCloud, "millimetres"),
    ("no/such/file.ply", InvalidPointCloud, "no such file"),
    ("cloud.las", InvalidPointCloud, "unknown file type"),
])
def test_bad_clouds_are_refused(cloud, error, match):
    with pytest.raises(error, match=match):
        optigrasp.plan_grasp(cloud)


def test_bad_arguments_are_refused(box_cloud):
    with pytest.raises(UnknownHand, match="known hands"):
        optigrasp.plan_grasp(box_cloud, hand="barrett")
    for kw, match in ((dict(num_grasps=0), "num_grasps"), (dict(view="side"), "view"), (dict(prior="magic"), "prior"),
                      (dict(refine="magic"), "refine"), (dict(verify="bullet"), "verify"),
                      (dict(time_budget_s=-1), "time_budget_s"), (dict(workers=0), "workers")):
        with pytest.raises(InvalidConfig, match=match):
            optigrasp.plan_grasp(box_cloud, **kw)


@pytest.mark.parametrize("hand", ["leap", "shadow"])
def test_every_hand_plans_from_its_shipped_prior(box_cloud, hand):
    grasps = optigrasp.plan_grasp(box_cloud, hand=hand, num_grasps=2, refine="none", verify=None, seed=0)
    model = optigrasp.load_hand(hand)
    assert grasps.hand == hand and grasps.joints.shape == (2, model.n_joints)
    assert np.all(grasps.joints >= model.joint_lower - 1e-9) and np.all(grasps.joints <= model.joint_upper + 1e-9)


def test_a_hand_without_a_shipped_prior_is_refused(box_cloud, monkeypatch, tmp_path):
    """Every bundled hand ships a prior; one that has none (here: the checkpoints folder hidden) is named."""
    from optigrasp import assets
    from optigrasp.prior import sampler

    real = assets.path
    monkeypatch.setattr(assets, "path", lambda *parts: tmp_path.joinpath(*parts) if parts[:1] == ("checkpoints",) else real(*parts))
    sampler._shipped.cache_clear()
    try:
        with pytest.raises(InvalidCheckpoint, match="no shipped cvae checkpoint for hand 'shadow'; shipped: none"):
            optigrasp.plan_grasp(box_cloud, hand="shadow")
    finally:
        sampler._shipped.cache_clear()


def test_another_prior_checkpoint_is_used_and_one_of_another_hand_refused(box_cloud):
    """``PlanConfig.prior_checkpoint`` replaces the shipped CVAE: the same file gives the shipped
    grasps, LEAP's checkpoint on Allegro is refused by name."""
    from optigrasp import assets
    from optigrasp.planner import PlanConfig

    kwargs = dict(num_grasps=2, refine="none", verify=None, seed=0)
    shipped = optigrasp.plan_grasp(box_cloud, **kwargs)
    same = optigrasp.plan_grasp(box_cloud, config=PlanConfig(prior_checkpoint=assets.path("checkpoints", "cvae_allegro.pt")), **kwargs)
    np.testing.assert_array_equal(same.joints, shipped.joints)
    with pytest.raises(InvalidCheckpoint, match="leap"):
        optigrasp.plan_grasp(box_cloud, config=PlanConfig(prior_checkpoint=assets.path("checkpoints", "cvae_leap.pt")), **kwargs)


def write_pcd(path, points, binary: bool):
    header = ["# .PCD v0.7", "VERSION 0.7", "FIELDS x y z intensity", "SIZE 4 4 4 4", "TYPE F F F F", "COUNT 1 1 1 1",
              f"WIDTH {len(points)}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(points)}", f"DATA {'binary' if binary else 'ascii'}"]
    data = np.hstack([points, np.ones((len(points), 1))]).astype(np.float32)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        if binary:
            f.write(data.tobytes())
        else:
            f.write("\n".join(" ".join(f"{v:.7g}" for v in row) for row in data).encode() + b"\n")


def test_cloud_files_of_every_kind_are_read(tmp_path, box_cloud):
    p = box_cloud[:300]
    np.save(tmp_path / "c.npy", p)
    trimesh.PointCloud(p).export(tmp_path / "c.ply")
    np.savetxt(tmp_path / "c.xyz", p)
    write_pcd(tmp_path / "a.pcd", p, binary=False)
    write_pcd(tmp_path / "b.pcd", p, binary=True)
    for name in ("c.npy", "c.ply", "c.xyz", "a.pcd", "b.pcd"):
        np.testing.assert_allclose(read_cloud(tmp_path / name), p, atol=1e-6, err_msg=name)
    trimesh.creation.box([0.05, 0.05, 0.05]).export(tmp_path / "m.obj")
    samples = read_cloud(tmp_path / "m.obj", mesh_samples=500, seed=3)
    assert samples.shape == (500, 3) and np.abs(samples).max() <= 0.025 + 1e-9
    with open(tmp_path / "obj.npy", "wb") as f:  # an .npy of Python objects: header only, no pickled payload written
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": (1,)})
    with pytest.raises(InvalidPointCloud, match="obj.npy: cannot read"):
        read_cloud(tmp_path / "obj.npy")
    (tmp_path / "bad.pcd").write_text("VERSION 0.7\nFIELDS a b\n")
    with pytest.raises(InvalidPointCloud, match="bad.pcd"):
        read_cloud(tmp_path / "bad.pcd")


def test_plan_command_writes_grasps_and_bad_input_is_one_line(tmp_path, box_cloud):
    np.save(tmp_path / "box.npy", box_cloud)
    r = run("plan", str(tmp_path / "box.npy"), "--num", "2", "--no-verify", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["stray_points_dropped"] == 0
    out = optigrasp.GraspSet.load(tmp_path / "box.grasps.npz")
    assert len(out) == 2 and out.meta["verify"] is None and out.meta["stray_points_dropped"] == 0
    np.save(tmp_path / "mm.npy", box_cloud * 1000)
    for args in (["plan", str(tmp_path / "mm.npy")], ["plan", str(tmp_path / "nothing.ply")],
                 ["plan", str(tmp_path / "box.npy"), "--hand", "barrett"], ["plan", str(tmp_path / "box.npy"), "--num", "0"]):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("optigrasp: error: "), (args, r.stderr)
