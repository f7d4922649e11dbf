"""Hand models: compile and step cleanly, metadata agrees with the MJCF, errors are specific."""

from __future__ import annotations

import json
import warnings

import mujoco
import numpy as np
import pytest

import optigrasp
from optigrasp.contacts import generate_contact_candidates
from optigrasp.errors import HandModelUnavailable, UnknownHand
from optigrasp.hands import known_hands, load_hand, metadata_path


def test_known_hands():
    assert known_hands() == ["allegro", "leap", "shadow"]
    assert optigrasp.DEFAULT_HAND == "allegro"


def test_hand_compiles_and_steps_without_warning(hand):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = hand.spec().compile()
        data = mujoco.MjData(model)
        data.ctrl[:] = hand.joints_to_ctrl(hand.open_posture)
        for _ in range(500):
            mujoco.mj_step(model, data)
    assert data.warning.number.sum() == 0
    assert np.isfinite(data.qpos).all()


def test_each_spec_is_fresh(hand):
    """A scene edits the spec it is given: the next one the hand gives is the published model again."""
    first = hand.spec()
    body = first.body("hand_root").first_body()
    body.pos = np.asarray(body.pos) + [0.5, 0.0, 0.0]
    moved = first.compile()
    again = hand.spec().compile()
    root_child = mujoco.mj_name2id(again, mujoco.mjtObj.mjOBJ_BODY, body.name)
    assert np.allclose(moved.body_pos[root_child] - again.body_pos[root_child], [0.5, 0.0, 0.0])
    assert np.array_equal(again.body_pos, hand.spec().compile().body_pos)


def test_joint_counts(hand):
    expected = {"allegro": (16, 16), "leap": (16, 16), "shadow": (24, 20)}[hand.name]
    assert (hand.n_joints, len(hand.actuators)) == expected
    assert np.all(hand.joint_lower < hand.joint_upper)


def test_couplings_are_the_models_tendons(hand):
    tendon_pairs = {tuple(sorted(a.joints)) for a in hand.actuators if len(a.joints) > 1}
    coupling_pairs = {tuple(sorted((c.follower, c.leader))) for c in hand.couplings}
    assert tendon_pairs == coupling_pairs
    th = hand.clip_joints(np.random.default_rng(0).uniform(hand.joint_lower, hand.joint_upper))
    for c in hand.couplings:
        assert th[c.follower] == pytest.approx(c.ratio * th[c.leader])


def test_actuator_targets_hold_the_joints(hand):
    th = hand.clip_joints(np.random.default_rng(1).uniform(hand.joint_lower, hand.joint_upper))
    ctrl = hand.joints_to_ctrl(th)
    for a, u in zip(hand.actuators, ctrl):
        assert u == pytest.approx(sum(c * th[j] for j, c in zip(a.joints, a.coefs)))


def test_contact_candidates_are_palmar(hand):
    c = hand.contact_candidates
    assert 45 <= len(c) <= 60
    np.testing.assert_allclose(np.linalg.norm(c.normal, axis=1), 1.0, atol=1e-5)
    fingertip_links = {hand.body_names[b] for b in hand.fingertips}
    # every finger's distal end carries contacts
    links = set(c.link)
    for tip in fingertip_links:
        children = {hand.body_names[b] for b in range(hand.tree.n_bodies) if hand.tree.parent[b] == hand.body_names.index(tip)}
        assert tip in links or children & links, tip
    # palm points face along the palm normal
    palm = c.body == hand.palm_body
    assert palm.sum() >= 5
    assert np.all(c.normal[palm] @ hand.palm_normal > 0.8)


def test_contact_candidates_are_regenerated_identically(allegro):
    stored = json.loads(metadata_path("allegro").read_text())["contact_points"]["points"]
    assert generate_contact_candidates(allegro) == stored


def test_squeeze_and_pregrasp_rules(hand):
    th = hand.clip_joints((hand.joint_lower + hand.joint_upper) / 2)
    sq = hand.squeeze_joints(th)
    pre = hand.pregrasp_joints(th)
    for arr in (sq, pre):
        assert np.all(arr >= hand.joint_lower - 1e-12) and np.all(arr <= hand.joint_upper + 1e-12)
    closing = hand.closing != 0
    assert np.all(sq[closing] >= th[closing] - 1e-12)
    assert np.all(sq[~closing] == th[~closing])
    assert np.all(np.abs(pre - th) <= hand.pregrasp_open + 1e-12)
    t, q = np.array([0.1, 0.0, 0.0]), np.array([1.0, 0, 0, 0])
    t_pre, q_pre, _ = hand.pregrasp(t, q, th)
    assert np.linalg.norm(t_pre - t) == pytest.approx(hand.pregrasp_backoff)
    assert (t - t_pre) @ hand.palm_normal_world(t, q, th) == pytest.approx(hand.pregrasp_backoff)


def test_closing_joints_move_fingertips_toward_the_palm_side(hand):
    """Flexing a finger's closing joints moves its tip along the palm normal."""
    t, q = np.zeros(3), np.array([1.0, 0, 0, 0])
    base = hand.clip_joints(hand.open_posture)
    n = hand.palm_normal_world(t, q, base)
    T0 = hand.body_poses(t, q, base)
    T1 = hand.body_poses(t, q, hand.clip_joints(base + 0.3 * hand.closing))
    thumb = [b for b in hand.fingertips if hand.body_names[b].startswith(("th", "rh_th"))]
    for tip in hand.fingertips:
        if tip in thumb:
            continue
        assert (T1[tip, :3, 3] - T0[tip, :3, 3]) @ n > 0.01, hand.body_names[tip]


def test_unknown_hand_lists_known_ones():
    with pytest.raises(UnknownHand, match="allegro, leap, shadow"):
        load_hand("barrett")


def test_unresolvable_model_says_how_to_fix(monkeypatch, tmp_path):
    from optigrasp import hands

    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    hands._load.cache_clear()
    try:
        with pytest.raises(HandModelUnavailable, match="MENAGERIE_ROOT"):
            load_hand("allegro")
    finally:
        hands._load.cache_clear()


def test_bad_grasp_input(allegro):
    with pytest.raises(optigrasp.InvalidGrasp, match="joints"):
        allegro.forward_kinematics(np.zeros(3), [1, 0, 0, 0], np.zeros(3))
    with pytest.raises(optigrasp.InvalidGrasp, match="unit quaternion"):
        allegro.forward_kinematics(np.zeros(3), [2, 0, 0, 0], np.zeros(16))
    with pytest.raises(optigrasp.InvalidGrasp, match="NaN"):
        allegro.contact_points([np.nan, 0, 0], [1, 0, 0, 0], np.zeros(16))


def test_batched_pregrasps_equal_the_per_grasp_rule(hand, rng):
    from tests.conftest import random_grasps

    t, q, th = random_grasps(hand, rng, 6)
    pos, quat, joints = hand.pregrasps(t, q, th)
    for i in range(6):
        p, qq, j = hand.pregrasp(t[i], q[i], th[i])
        np.testing.assert_allclose(pos[i], p, atol=1e-12)
        np.testing.assert_allclose(quat[i], qq, atol=1e-12)
        np.testing.assert_allclose(joints[i], j, atol=1e-12)


def test_errors_reach_users_through_the_hierarchy(allegro):
    from optigrasp.errors import InvalidGrasp, OptigraspError, UnknownBody
    from optigrasp.evaluation.metrics import coverage_rate

    with pytest.raises(UnknownBody, match="no body 'wrist'; bodies: ") as e:
        allegro.tree.body_index("wrist")
    assert isinstance(e.value, OptigraspError)
    with pytest.raises(InvalidGrasp, match="at least one positive"):
        coverage_rate(np.zeros((3, 3)), np.zeros((0, 3)))
