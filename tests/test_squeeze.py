"""The balanced squeeze: grip forces in friction cones that balance on the object, and the
joint offsets that command them."""

from __future__ import annotations

import numpy as np
import pytest

from optigrasp.hands import load_hand
from optigrasp.solvers.config import RefineConfig
from optigrasp.solvers.squeeze import balance_forces, balanced_squeeze, cone_edges, point_jacobians


def in_cone(f, n, mu):
    fn = f @ n
    return fn > 0 and np.linalg.norm(f - fn * n) <= mu * fn + 1e-9


def test_opposed_fingers_balance_exactly():
    n = np.array([[-1.0, 0, 0], [1.0, 0, 0]])  # pushing directions into a sphere at ±x
    pts = np.array([[0.03, 0, 0], [-0.03, 0, 0]])
    forces, residual = balance_forces(pts, n, np.array([0, 1]), np.zeros(3), 2.0, 0.5, 8, 1e-3)
    assert np.linalg.norm(residual) < 1e-6
    for f, ni in zip(forces, n):
        assert in_cone(f, ni, 0.5)
        assert f @ ni >= 2.0 - 1e-9


def test_three_fingers_on_a_sphere_balance_and_one_sided_fingers_cannot():
    ang = np.radians([0.0, 120.0, 240.0])
    pts = 0.03 * np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    n = -pts / 0.03
    forces, residual = balance_forces(pts, n, np.array([0, 1, 2]), np.zeros(3), 2.0, 0.5, 8, 1e-3)
    assert np.linalg.norm(residual) < 1e-6
    assert all(in_cone(f, ni, 0.5) for f, ni in zip(forces, n))
    # two fingers pushing the same way: nothing in their cones cancels 4 N
    same = np.array([[-1.0, 0, 0], [-1.0, 0, 0]])
    _, residual = balance_forces(np.array([[0.03, 0.01, 0], [0.03, -0.01, 0]]), same, np.array([0, 1]), np.zeros(3), 2.0, 0.5, 8, 1e-3)
    assert np.linalg.norm(residual[:3]) >= 4.0 - 1e-6


def test_a_passive_palm_contact_supplies_what_balance_needs():
    # one finger at +x pushing −x, the palm at −x pushing +x: the palm carries the reaction
    pts = np.array([[0.03, 0, 0], [-0.03, 0, 0]])
    n = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    forces, residual = balance_forces(pts, n, np.array([0, -1]), np.zeros(3), 2.0, 0.5, 8, 1e-3)
    assert np.linalg.norm(residual) < 1e-6
    assert forces[1] @ n[1] == pytest.approx(2.0, abs=1e-6)


def test_cone_edges_lie_on_the_cone():
    n = np.array([0.3, -0.2, 0.9])
    n /= np.linalg.norm(n)
    e = cone_edges(n, 0.5, 8)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0)
    np.testing.assert_allclose(e @ n, 1 / np.sqrt(1 + 0.25))


def test_point_jacobians_match_a_small_joint_step():
    hand = load_hand("allegro")
    rng = np.random.default_rng(3)
    t, q = np.zeros(3), np.array([1.0, 0, 0, 0])
    th = hand.clip_joints(hand.open_posture + 0.5 * hand.closing)
    body = hand.fingertips[0]
    T = hand.body_poses(t, q, th)[body]
    point = T[:3, 3] + T[:3, :3] @ np.array([0.0, 0.0, 0.01])
    J = point_jacobians(hand, t, q, th, [body], point[None])[0]
    d = rng.normal(scale=1e-4, size=hand.n_joints)
    T2 = hand.body_poses(t, q, th + d)[body]
    moved = T2[:3, 3] + T2[:3, :3] @ np.array([0.0, 0.0, 0.01])
    assert np.linalg.norm(moved - point - J @ d) < 1e-7
    others = [j for j in range(hand.n_joints) if j not in next(f for f in hand.fingers if body in f.bodies).joints]
    assert np.abs(J[:, others]).max() == 0.0


def test_squeeze_offsets_command_the_balanced_torques():
    """θ_squeeze − θ_contact = Jᵀf / k_p, every contact pushes, for a grasp of the benchmark set."""
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import Refiner

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps
    obj = load_object(name)
    ref = Refiner(hand, obj, RefineConfig())
    t, q, th = grasps.wrist_pos[0], grasps.wrist_quat[0], grasps.joints[0]
    contact = np.array(th)
    for idx, a, touches in ref.closures_to_contact(t, q, th):
        if touches:
            contact[idx] += a * hand.closing[idx]
        # at the closing angle found the finger touches, and a little less does not
        trial = np.array(th)
        trial[idx] += a * hand.closing[idx]
        finger = next(f for f in hand.fingers if idx[0] in f.joints)
        poses = hand.geom_poses(t, q, hand.clip_joints(trial))
        d = min(obj.shape_distance(hand.geoms[g].shape, poses[g], ref.linearizer.reach[g], 0.05)[0] for g in finger.geoms)
        if touches and a > 0:
            assert d <= ref.config.squeeze_touch_m
            trial[idx] -= 2e-3 * hand.closing[idx]
            poses = hand.geom_poses(t, q, hand.clip_joints(trial))
            assert min(obj.shape_distance(hand.geoms[g].shape, poses[g], ref.linearizer.reach[g], 0.05)[0] for g in finger.geoms) > ref.config.squeeze_touch_m
    cfg = ref.config
    squeeze, forces = balanced_squeeze(hand, obj, t, q, hand.clip_joints(contact), ref.linearizer.reach, cfg, ref.linearizer.center)
    assert squeeze is not None and np.sum(forces.finger >= 0) >= 2
    active = forces.finger >= 0
    J = point_jacobians(hand, t, q, hand.clip_joints(contact), forces.bodies[active], forces.points[active])
    tau = np.einsum("mij,mi->j", J, forces.forces[active])
    np.testing.assert_allclose(squeeze, hand.clip_joints(hand.clip_joints(contact) + tau / cfg.squeeze_kp), atol=1e-12)
    for f, n in zip(forces.forces, forces.normals):
        assert f @ n >= -1e-9  # every contact pushes (never pulls)
    for k in set(forces.finger[active].tolist()):
        sel = forces.finger == k
        assert np.sum(np.einsum("mi,mi->m", forces.forces[sel], forces.normals[sel])) >= cfg.squeeze_force_n - 1e-6
    assert np.allclose(ref.squeeze(t, q, th), squeeze)



def test_repair_solve_never_leaves_a_worse_grip():
    """Grasps whose grip does not balance are solved again with the wrench term; the result
    balances at least as well, and is a grasp the exact check accepts."""
    import dataclasses
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import Refiner

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps
    obj = load_object(name)
    cfg = RefineConfig(retry_residual=0.0)  # the repair alone
    plain = Refiner(hand, obj, dataclasses.replace(cfg, repair_residual=0.0))
    repaired = Refiner(hand, obj, cfg)
    tried = 0
    for i in range(len(grasps)):
        a = plain.refine_one(grasps.wrist_pos[i] + [0.0, 0.0, 0.01], grasps.wrist_quat[i], grasps.joints[i])
        if a["status"] != "ok" or a["grip_residual"] < cfg.repair_residual:
            continue
        b = repaired.refine_one(grasps.wrist_pos[i] + [0.0, 0.0, 0.01], grasps.wrist_quat[i], grasps.joints[i])
        assert b["status"] == "ok"
        assert b["grip_residual"] <= a["grip_residual"]
        assert b["outer_iterations"] > a["outer_iterations"]  # the repair ran
        tried += 1
        if tried == 2:
            break
    assert tried > 0, "no grasp of the set needed a repair"


def test_a_grasp_whose_grip_does_not_balance_is_refined_again():
    """``retry_residual``: a grasp that does not end ok with its grip balanced below it is refined
    once more with each of ``retry_oppositions`` in turn, while the grasp kept still does not; a
    retry is kept when it ends ok and balances better (or the grasp kept did not end ok), and
    every attempt's effort counts. A grasp that balances is left as it is; the main weight is
    never retried, and ``retry_residual`` 0 retries nothing. Replayed here with each retry from
    the prior (``retry_start="prior"``); the default starts it from the grasp kept (next test)."""
    import dataclasses
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.errors import InvalidConfig
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import Refiner

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps
    obj = load_object(name)
    cfg = RefineConfig(retry_start="prior")
    weights = cfg.retry_oppositions
    assert cfg.retry_residual > 0 and len(weights) >= 2 and cfg.lambda_opposition not in weights
    first = Refiner(hand, obj, dataclasses.replace(cfg, retry_residual=0.0))  # the first attempt alone
    alone = {w: Refiner(hand, obj, dataclasses.replace(cfg, retry_residual=0.0, lambda_opposition=w)) for w in weights}  # each retry alone
    both = Refiner(hand, obj, cfg)
    assert Refiner(hand, obj, dataclasses.replace(cfg, lambda_opposition=weights[0]))._retry_weights() == weights[1:]
    assert first._retry_weights() == () and Refiner(hand, obj, dataclasses.replace(cfg, retry_oppositions=()))._retry_weights() == ()
    seen = set()
    for i in range(len(grasps)):
        start = (grasps.wrist_pos[i] + [0.0, 0.0, 0.01], grasps.wrist_quat[i], grasps.joints[i])
        a, b = first.refine_one(*start), both.refine_one(*start)
        expected, effort, tried = a, a["outer_iterations"], 0
        for w in weights:  # the chain of retries, replayed from each attempt alone
            if expected["status"] == "ok" and expected["grip_residual"] < cfg.retry_residual:
                break
            c = alone[w].refine_one(*start)
            effort, tried = effort + c["outer_iterations"], tried + 1
            if c["status"] == "ok" and (expected["status"] != "ok" or c["grip_residual"] < expected["grip_residual"]):
                expected = c
        np.testing.assert_array_equal(b["wrist_pos"], expected["wrist_pos"])
        np.testing.assert_array_equal(b["joints"], expected["joints"])
        assert b["grip_residual"] == expected["grip_residual"] and b["outer_iterations"] == effort
        seen.add("balanced" if not tried else "kept" if expected is not a else "not kept")
        if {"balanced", "kept"} <= seen:
            break
    assert {"balanced", "kept"} <= seen, seen
    for bad in (dict(retry_residual=-0.1), dict(retry_oppositions=(30.0, -1.0)), dict(retry_start="best")):
        with pytest.raises(InvalidConfig, match="retry"):
            RefineConfig(**bad)


def test_a_retry_starts_from_the_grasp_kept():
    """``retry_start="kept"`` (the default): a retry starts where the grasp kept so far ended
    when that ended ok (with its exact check), from the prior when it did not; ``"prior"``
    starts every retry from the prior. The proximity term stays the prior's either way."""
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import Refiner

    assert RefineConfig().retry_start == "kept"
    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps
    obj = load_object(name)
    checked = set()
    for kind in ("kept", "prior"):
        ref = Refiner(hand, obj, RefineConfig(retry_start=kind))
        calls = []
        attempt = ref._attempt

        def recorded(problem, lin, prior, before, start=None, _attempt=attempt):
            out = _attempt(problem, lin, prior, before, start)
            calls.append((prior, start, out))
            return out

        ref._attempt = recorded
        for i in range(len(grasps)):
            calls.clear()
            ref.refine_one(grasps.wrist_pos[i] + [0.0, 0.0, 0.01], grasps.wrist_quat[i], grasps.joints[i])
            if len(calls) < 2:
                continue  # balanced at the first attempt: no retry
            (prior, start, first), (prior2, retry_start, _) = calls[0], calls[1]
            assert start is None and prior2 is prior
            if kind == "kept" and first["status"] == "ok":
                assert retry_start[0] is first["state"] and retry_start[1] is first["after"]
                checked.add(kind)
                break
            if kind == "prior":
                assert retry_start is None
                checked.add(kind)
                break
    assert checked == {"kept", "prior"}, checked


def test_refined_grasps_are_ranked_by_how_well_their_grip_balances():
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import refine

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps.subset(slice(0, 3))
    res = refine(hand, load_object(name), grasps)
    finite = np.isfinite(res.grip_residual)
    assert finite.any()
    np.testing.assert_allclose(res.grasps.score[finite], -res.grip_residual[finite])


def test_refined_grasp_stops_short_of_contact_in_proportion_to_the_squeeze():
    """With ``squeeze_sync_ratio`` β the refined grasp is θ_c − β (θ_squeeze − θ_c) (θ_c: every
    finger closed to contact), free of the object: the judge's linear ramp from the grasp to the
    squeeze passes through θ_c at β / (1 + β) for every finger at once."""
    import dataclasses
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object
    from optigrasp.solvers.refine import Refiner

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "benchmarks" / "allegro_validation_grasps")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps
    obj = load_object(name)
    cfg = RefineConfig(repair_residual=0.0, retry_residual=0.0)
    synced = Refiner(hand, obj, cfg)
    plain = Refiner(hand, obj, dataclasses.replace(cfg, squeeze_sync_ratio=0.0))
    beta = cfg.squeeze_sync_ratio
    checked = 0
    for i in range(4):
        a = plain.refine_one(grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i])
        b = synced.refine_one(grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i])
        np.testing.assert_array_equal(a["wrist_pos"], b["wrist_pos"])  # same solve, same wrist
        np.testing.assert_allclose(a["squeeze_joints"], b["squeeze_joints"], atol=1e-12)
        if np.isnan(a["grip_residual"]):
            continue
        t, q = a["wrist_pos"], a["wrist_quat"]
        squeeze, _, contact, _ = plain._squeeze(t, q, a["joints"])
        expected = hand.clip_joints(contact - beta * (squeeze - contact))
        if np.array_equal(b["joints"], a["joints"]):  # kept as solved only when the synced posture is not free
            assert synced.linearizer.exact_check(t, q, expected).penetration > 0
            continue
        np.testing.assert_allclose(b["joints"], expected, atol=1e-12)
        assert synced.linearizer.exact_check(t, q, b["joints"]).penetration == 0.0
        ramp = b["joints"] + beta / (1 + beta) * (b["squeeze_joints"] - b["joints"])
        np.testing.assert_allclose(ramp, contact, atol=1e-9)
        checked += 1
    assert checked >= 2
