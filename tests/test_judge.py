"""The MuJoCo judge: hand-made grasps, DexGraspBench's verdicts, metrics with known answers."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import trimesh

from optigrasp import GraspSet
from tests.fixtures import DATA, JUDGE_CASES
from optigrasp.errors import InvalidConfig, InvalidGrasp
from optigrasp.evaluation.export import dexgraspbench_records, export_dexgraspbench
from optigrasp.evaluation.judge import FORCE_DIRECTIONS, Judge, JudgeConfig, judge, verdicts
from optigrasp.evaluation.metrics import coverage_rate, diversity, epsilon_q1, penetration_volume
from optigrasp.geometry import ObjectGeometry

CASES = JUDGE_CASES


@pytest.fixture(scope="module")
def sphere_case():
    from optigrasp.hands import load_hand

    grasps = GraspSet.load(CASES / "allegro_sphere.npz")
    obj = ObjectGeometry.from_mesh(CASES / "sphere6cm.obj")
    return load_hand("allegro"), obj, grasps


@pytest.fixture(scope="module")
def sphere_judge(sphere_case):
    hand, obj, _ = sphere_case
    return Judge(hand, obj)


def moved(grasps: GraspSet, offset) -> GraspSet:
    o = np.asarray(offset, dtype=float)
    return GraspSet(
        hand=grasps.hand, joint_names=grasps.joint_names,
        wrist_pos=grasps.wrist_pos + o, wrist_quat=grasps.wrist_quat, joints=grasps.joints,
        pregrasp_wrist_pos=grasps.pregrasp_wrist_pos + o, pregrasp_wrist_quat=grasps.pregrasp_wrist_quat,
        pregrasp_joints=grasps.pregrasp_joints, squeeze_joints=grasps.squeeze_joints,
        score=grasps.score, status=grasps.status, meta=grasps.meta,
    )


def test_firm_wrap_succeeds_in_all_six_directions(sphere_case, sphere_judge):
    _, _, grasps = sphere_case
    r = sphere_judge(grasps.subset([0]))
    assert r.success[0] and r.failure[0] == ""
    assert r.object_translation_m[0] < 0.05 and r.object_rotation_deg[0] < 15
    assert r.epsilon[0] > 0 and r.contact_count[0] >= 3


def test_hand_far_from_the_object_fails(sphere_case, sphere_judge):
    _, _, grasps = sphere_case
    far = moved(grasps.subset([0]), [0.3, 0, 0])
    r = sphere_judge(far)
    assert not r.success[0] and r.failure[0] == "dropped"
    assert r.contact_count[0] == 0 and r.epsilon[0] == 0.0 and r.penetration_depth_mm[0] == 0.0


def test_hand_sunk_into_the_object_fails_the_penetration_check(sphere_case, sphere_judge):
    hand, _, grasps = sphere_case
    g = grasps.subset([0])
    palm = hand.palm_normal_world(g.wrist_pos[0], g.wrist_quat[0], g.joints[0])
    sunk = moved(g, 0.05 * palm)  # 5 cm further along the palm normal: the palm is inside
    r = sphere_judge(sunk)
    assert not r.success[0] and r.failure[0] == "initial_penetration"
    assert r.penetration_depth_mm[0] > 10 and r.penetration_volume_cm3[0, 0] > 1.0


def test_a_diverging_simulation_fails_as_unstable_and_writes_no_log(tmp_path, monkeypatch):
    """Grasps 1000× farther out than their pregrasp: MuJoCo resets the diverged state, the grasp fails."""
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    g = GraspSet.load(CASES / "calibration" / "mug_v00.npz").subset(slice(0, 6))
    wild = GraspSet(
        hand=g.hand, joint_names=g.joint_names, wrist_pos=g.wrist_pos * 1000, wrist_quat=g.wrist_quat, joints=g.joints,
        pregrasp_wrist_pos=g.pregrasp_wrist_pos, pregrasp_wrist_quat=g.pregrasp_wrist_quat,
        pregrasp_joints=g.pregrasp_joints, squeeze_joints=g.squeeze_joints, score=g.score, status=g.status,
    )
    monkeypatch.chdir(tmp_path)
    r = Judge(load_hand("allegro"), load_object("mug_v00"))(wild)
    assert not r.success.any()
    assert "unstable" in set(r.failure.tolist()) <= {"unstable", "dropped"}
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.slow
@pytest.mark.parametrize("case,mesh", [("allegro_sphere", "sphere6cm.obj"), ("allegro_cyl", "cyl6x12.obj")])
def test_agrees_with_dexgraspbench(case, mesh):
    from optigrasp.hands import load_hand

    reference = json.loads((CASES / "dexgraspbench_reference.json").read_text())[case]
    grasps = GraspSet.load(CASES / f"{case}.npz")
    r = Judge(load_hand("allegro"), ObjectGeometry.from_mesh(CASES / mesh))(grasps)
    assert r.success.tolist() == reference["dexgraspbench_success"]
    assert r.success_rate == pytest.approx(reference["rate"])


def test_same_results_with_one_and_two_workers(sphere_case):
    hand, obj, grasps = sphere_case
    g = grasps.subset(slice(0, 4))
    a = judge(hand, obj, g, workers=1)
    b = judge(hand, obj, g, workers=2)
    for name in ("success", "failure", "object_translation_m", "object_rotation_deg", "penetration_depth_mm", "epsilon", "contact_count"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.penetration_volume_cm3, b.penetration_volume_cm3)


def test_seed_setting_runs(sphere_case, sphere_judge):
    hand, obj, grasps = sphere_case
    r = Judge(hand, obj, JudgeConfig(setting="seed"))(grasps.subset([0, 2]))
    assert r.config.setting == "seed" and r.success.dtype == bool
    assert r.success[0]  # the firm wrap holds under gravity and shaking
    far = Judge(hand, obj, JudgeConfig(setting="seed"))(moved(grasps.subset([0]), [0.3, 0, 0]))
    assert not far.success[0] and far.failure[0] == "slipped"


def test_epsilon_closed_cases():
    c = np.zeros(3)
    # two opposing frictionless contacts cannot resist a tangential force
    assert epsilon_q1(np.array([[0.03, 0, 0], [-0.03, 0, 0]]), np.array([[-1.0, 0, 0], [1.0, 0, 0]]), c, mu=0.0) == 0.0
    # three fingers at 120° on the equator of a sphere, with friction: force closure
    angles = np.radians([0, 120, 240])
    p = 0.03 * np.c_[np.cos(angles), np.sin(angles), np.zeros(3)]
    assert epsilon_q1(p, -p / 0.03, c, mu=0.5) > 0.01
    # a single contact never closes
    assert epsilon_q1(p[:1], -p[:1] / 0.03, c, mu=0.5) == 0.0


def _cube_face_contacts(a: float, b: float) -> tuple[np.ndarray, np.ndarray]:
    """Two frictionless contacts on each face of a cube (half-size ``a``), offset by ±``b`` along
    the next axis, pushing inward: face i gives the wrenches (∓e_i force, ±β e_k torque), with
    β = b/√(a²+b²) and k = i × (i+1)."""
    points, normals = [], []
    for i in range(3):
        for s in (1.0, -1.0):
            for d in (b, -b):
                points.append(s * a * np.eye(3)[i] + d * np.eye(3)[(i + 1) % 3])
                normals.append(-s * np.eye(3)[i])
    return np.array(points), np.array(normals)


@pytest.mark.parametrize("b", [0.01, 0.05])
def test_epsilon_matches_its_closed_form(b):
    """The twelve wrenches form three rectangles (±1, ±β) in orthogonal planes of wrench space;
    the inradius of their hull is min(1, β)/√3 (the support function |u_f| + β|u_t| minimised over
    the unit sphere), wherever the object sits."""
    a = 0.03
    points, normals = _cube_face_contacts(a, b)
    beta = b / np.hypot(a, b)
    expected = min(1.0, beta) / np.sqrt(3.0)
    assert epsilon_q1(points, normals, np.zeros(3), mu=0.0) == pytest.approx(expected, rel=1e-9)
    shift = np.array([0.1, -0.2, 0.05])
    assert epsilon_q1(points + shift, normals, shift, mu=0.0) == pytest.approx(expected, rel=1e-9)


def test_penetration_volume_of_a_box_overlap(allegro):
    """The palm box pushed 10 mm into a 6 cm box object: overlap = 10 mm × the palm's face."""
    t, q, th = np.zeros(3), np.array([1.0, 0, 0, 0]), allegro.clip_joints(allegro.open_posture)
    poses = allegro.geom_poses(t, q, th)
    palm = [i for i, g in enumerate(allegro.geoms) if g.body == allegro.palm_body][0]
    geom, T = allegro.geoms[palm], poses[palm]
    half_world = np.abs(T[:3, :3]) @ geom.size  # the palm box is axis-aligned at this pose
    back = -allegro.palm_normal_world(t, q, th)  # push the object into the back of the palm
    axis = int(np.argmax(np.abs(back)))
    side = 0.06
    centre = T[:3, 3] + back * (half_world[axis] + side / 2 - 0.010)
    box = trimesh.creation.box([side] * 3)
    box.apply_translation(centre)
    obj = ObjectGeometry.from_mesh(box)
    other = [i for i in range(len(allegro.geoms)) if i != palm]
    assert Judge(allegro, obj).coal_penetration(t, q, th) == pytest.approx(0.010, abs=1e-6)
    expected = 0.010 * np.prod([min(2 * half_world[k], side) for k in range(3) if k != axis])
    from optigrasp.evaluation.metrics import object_voxels

    for pitch in (0.002, 0.005):
        vox = object_voxels(obj, pitch)
        only_palm = penetration_volume(allegro, poses, vox, pitch)
        assert only_palm == pytest.approx(expected, rel=0.25 if pitch == 0.005 else 0.12)
    # no other link reaches the object
    for i in other:
        assert not np.any(np.all(np.abs(vox - poses[i][:3, 3]) < 0.005, axis=1))


def test_coverage_and_diversity(sphere_case):
    _, _, grasps = sphere_case
    assert coverage_rate(grasps.wrist_pos, grasps.wrist_pos) == 1.0
    assert coverage_rate(grasps.wrist_pos + 0.05, grasps.wrist_pos) == 0.0
    d = diversity(grasps)
    assert d["n"] == 12 and d["joint_std_mean_rad"] > 0
    assert d["pca_cumulative_explained_variance"][-1] == pytest.approx(1.0, abs=1e-9) or len(d["pca_cumulative_explained_variance"]) == 10


def test_bad_config():
    with pytest.raises(InvalidConfig, match="fc, seed"):
        JudgeConfig(setting="table")
    with pytest.raises(InvalidConfig):
        JudgeConfig(object_mass_kg=0)


def test_judging_needs_the_grasps_hand_and_a_whole_number_of_workers(sphere_case):
    from optigrasp.hands import load_hand

    hand, obj, grasps = sphere_case
    leap = load_hand("leap")
    other = GraspSet.from_grasps(leap, grasps.wrist_pos[:1], grasps.wrist_quat[:1], leap.clip_joints(leap.open_posture)[None])
    with pytest.raises(InvalidGrasp, match="'leap'.*'allegro'"):
        judge(hand, obj, other)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InvalidConfig, match="workers"):
            judge(hand, obj, grasps, workers=bad)


def with_joint(grasps: GraspSet, field: str, j: int, value: float) -> GraspSet:
    arrays = {f: np.array(getattr(grasps, f)) for f in ("joints", "pregrasp_joints", "squeeze_joints")}
    arrays[field][:, j] = value
    return GraspSet(
        hand=grasps.hand, joint_names=grasps.joint_names, wrist_pos=grasps.wrist_pos, wrist_quat=grasps.wrist_quat,
        pregrasp_wrist_pos=grasps.pregrasp_wrist_pos, pregrasp_wrist_quat=grasps.pregrasp_wrist_quat,
        score=grasps.score, status=grasps.status, **arrays,
    )


@pytest.mark.parametrize("field", ["joints", "pregrasp_joints", "squeeze_joints"])
def test_joints_outside_their_limits_are_refused_by_judge_and_refine(sphere_case, field):
    from optigrasp.solvers.refine import refine

    hand, obj, grasps = sphere_case
    bad = with_joint(grasps.subset([0, 1]), field, 3, 10.0)
    with pytest.raises(InvalidGrasp, match=f"{field} of grasp 0 puts joint '{hand.joint_names[3]}' at 10 rad, outside its limits"):
        judge(hand, obj, bad)
    with pytest.raises(InvalidGrasp, match="outside its limits"):
        refine(hand, obj, bad)


def test_export_to_dexgraspbench(sphere_case, tmp_path):
    hand, _, grasps = sphere_case
    recs = dexgraspbench_records(grasps, "objects/sphere", 1.0)
    assert set(recs[0]) == {"obj_scale", "obj_pose", "obj_path", "pregrasp_qpos", "grasp_qpos", "squeeze_qpos"}
    assert recs[0]["grasp_qpos"].shape == (7 + hand.n_joints,)
    np.testing.assert_array_equal(recs[3]["grasp_qpos"][7:], grasps.joints[3])
    np.testing.assert_array_equal(recs[3]["squeeze_qpos"][:7], recs[3]["grasp_qpos"][:7])
    paths = export_dexgraspbench(grasps, "objects/sphere", tmp_path)
    d = dict(np.load(paths[2], allow_pickle=False))
    np.testing.assert_array_equal(d["pregrasp_qpos"], recs[2]["pregrasp_qpos"])
    assert str(d["obj_path"]) == "objects/sphere"


@pytest.mark.slow
def test_cli_eval_json_and_render(tmp_path, sphere_case):
    _, _, grasps = sphere_case
    path = grasps.subset([0, 1]).save(tmp_path / "g.npz")
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "eval", str(path), "--object", str(CASES / "sphere6cm.obj"), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("n_grasps", "success_rate", "penetration_depth_mm_max", "penetration_depth_mm_mean", "penetration_volume_cm3_mean",
                "self_penetration_mm_max", "epsilon_mean", "contact_count_mean", "seconds_per_grasp"):
        assert key in out
    assert out["n_grasps"] == 2 and out["success_rate"] == 0.5
    per_grasp = np.load(tmp_path / "g.sphere6cm.judge.npz", allow_pickle=False)  # named after the object judged on
    assert per_grasp["success"].tolist() == [True, False]
    assert json.loads(str(per_grasp["meta"]))["object"] == "sphere6cm" and out["results"].endswith("g.sphere6cm.judge.npz")
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "eval", str(path), "--object", str(CASES / "cyl6x12.obj"), "--json",
                        "--out", str(tmp_path / "on_cylinder.npz")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(str(np.load(tmp_path / "on_cylinder.npz")["meta"]))["object"] == "cyl6x12"
    assert np.load(tmp_path / "g.sphere6cm.judge.npz")["success"].tolist() == [True, False]  # not overwritten
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "render", str(path), "--object", str(CASES / "sphere6cm.obj"), "--out", str(tmp_path / "g.png"), "--width", "320", "--height", "240"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = np.asarray(Image.open(tmp_path / "g.png"))
    blue = (img[..., 2] > img[..., 0] + 60) & (img[..., 2] > 120)
    assert blue.mean() > 0.005  # the object is in the picture
    r = subprocess.run([sys.executable, "-m", "optigrasp.cli", "eval", str(tmp_path / "missing.npz"), "--object", "x"], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_link_contacts_average_per_link_and_keep_opposed_contacts():
    from optigrasp.evaluation.judge import link_contacts

    up, down = np.array([0.0, 0, 1]), np.array([0.0, 0, -1])
    contacts = [
        ("index_tip", 0.0005, np.array([0.0, 0, 0.01]), up),
        ("index_tip", 0.001, np.array([0.002, 0, 0.01]), up),
        ("thumb_tip", 0.0, np.array([0.0, 0, -0.01]), down),
        ("thumb_tip", 0.0, np.array([0.0, 0, 0.01]), up),  # pinching a thin part: normals cancel
        ("ring_tip", 0.005, np.array([0.0, 0.02, 0]), up),  # beyond the contact distance
    ]
    points, normals = link_contacts(contacts, 0.002)
    assert len(points) == 3 and all(np.isfinite(n).all() for n in normals)
    np.testing.assert_allclose(points[0], [0.001, 0, 0.01])
    np.testing.assert_allclose(normals[0], up)
    np.testing.assert_allclose(np.stack(normals[1:]), [down, up])


def test_grip_figures_at_the_squeezed_posture(sphere_case, sphere_judge):
    """A refined grasp stops short of contact: at the grasp posture it touches little; the
    squeeze the simulation reaches closes the fingers onto the object."""
    hand, obj, grasps = sphere_case
    g = grasps.subset([0])
    opened = GraspSet.from_grasps(hand, g.wrist_pos, g.wrist_quat, hand.pregrasp_joints(g.joints))
    opened = dataclasses.replace(opened, squeeze_joints=g.squeeze_joints)
    r = sphere_judge(opened)
    assert r.contact_count_squeezed[0] >= 3 and r.epsilon_squeezed[0] > 0
    assert r.contact_count[0] < r.contact_count_squeezed[0]
    far = sphere_judge(moved(g, [0.3, 0, 0]))
    assert far.contact_count_squeezed[0] == 0 and far.epsilon_squeezed[0] == 0.0


def test_the_protocol_constants():
    """docs/protocol.md §1: the fc setting's scene, pushes and thresholds."""
    from optigrasp.evaluation.judge import FORCE_DIRECTIONS

    c = JudgeConfig()
    assert (c.timestep, c.friction, c.condim, c.impratio, c.noslip_iterations) == (0.004, (0.6, 0.02), 4, 10.0, 2)
    assert (c.hand_solref, c.hand_solimp, c.actuator_kp, c.object_mass_kg) == ((0.005, 1.0), (0.5, 0.99, 0.0001), 5.0, 0.1)
    assert (c.interp_steps, c.physics_steps_per_interp, c.force_over_mass, c.hold_chunks, c.physics_steps_per_chunk) == (10, 10, 10.0, 10, 50)
    assert (c.max_translation_m, c.max_rotation_deg, c.max_initial_penetration_m) == (0.05, 15.0, 0.01)
    assert sorted(map(tuple, FORCE_DIRECTIONS.tolist())) == sorted(
        [(s * float(i == k), s * float(j == k), s * float(l == k)) for k in range(3) for s in (-1.0, 1.0) for i, j, l in [(0, 1, 2)]]
    )


def test_an_object_that_slides_7_cm_fails(sphere_case):
    """A push alone (the hand far away) for 30 steps moves the 0.1 kg object ½·10 m/s²·(0.12 s)² = 7.2 cm:
    beyond the 5 cm limit; a 10 cm limit would let it pass."""
    hand, obj, grasps = sphere_case
    far = moved(grasps.subset([0]), [0.3, 0, 0])
    short = dict(hold_chunks=1, physics_steps_per_chunk=30)
    r = Judge(hand, obj, JudgeConfig(**short))(far)
    assert not r.success[0] and r.failure[0] == "dropped"
    assert 0.06 < r.object_translation_m[0] < 0.08
    assert Judge(hand, obj, JudgeConfig(max_translation_m=0.1, **short))(far).success[0]


def test_a_successful_grasp_is_pushed_in_all_six_directions(sphere_case, monkeypatch):
    hand, obj, grasps = sphere_case
    j = Judge(hand, obj)
    forces, approaches = set(), []
    original_approach, original_check = j._approach, j._check_stable

    def approach(g, i, **kw):
        original_approach(g, i, **kw)
        approaches.append(1)

    def check():
        forces.add(tuple(np.sign(j.scene.data.xfrc_applied[j.scene.object_body, :3]).tolist()))
        original_check()

    monkeypatch.setattr(j, "_approach", approach)
    monkeypatch.setattr(j, "_check_stable", check)
    assert j(grasps.subset([0])).success[0]
    assert forces - {(0.0, 0.0, 0.0)} == {tuple(d) for d in np.sign(FORCE_DIRECTIONS).tolist()}
    assert len(approaches) == 1  # the approach's end state is restored before each push


def test_restoring_the_approach_equals_replaying_it_before_every_push(sphere_case):
    """The protocol replays pregrasp → grasp → squeeze before each push; the judge runs it once
    and restores MuJoCo's integration state: the object's path must be the same to the bit."""
    hand, obj, grasps = sphere_case
    j = Judge(hand, obj)
    s, cfg = j.scene, j.config
    mass = float(s.model.body_mass[s.object_body])
    compared = 0
    for i in range(min(3, len(grasps))):
        replayed = []
        j._set_gravity(False)
        for direction in FORCE_DIRECTIONS:
            j._approach(grasps, i)
            s.data.xfrc_applied[s.object_body, :3] = cfg.force_over_mass * mass * direction
            mujoco.mj_step(s.model, s.data, nstep=cfg.hold_chunks * cfg.physics_steps_per_chunk)
            s.data.xfrc_applied[:] = 0.0
            replayed.append(s.object_pose())
        restored = []
        monkey = j._check_stable

        def record():
            monkey()
            restored.append(s.object_pose())

        j._check_stable = record
        try:
            row = j.simulate(grasps, i)
        finally:
            j._check_stable = monkey
        if row["success"]:  # every push ran to its end: its last pose closes each block of chunks
            ends = restored[1:][cfg.hold_chunks - 1 :: cfg.hold_chunks]
            assert len(ends) == len(FORCE_DIRECTIONS)
            for a, b in zip(ends, replayed):
                np.testing.assert_array_equal(a, b)
            compared += 1
    assert compared


def test_diversity_and_coverage_against_known_answers(allegro):
    # joints 0, 1, 2 (rad) on every joint: each joint's std is sqrt(2/3)
    th = np.repeat(np.array([[0.0], [0.1], [0.2]]), allegro.n_joints, axis=1)
    t = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    g = GraspSet.from_grasps(allegro, t, np.tile([1.0, 0, 0, 0], (3, 1)), th)
    d = diversity(g)
    assert d["joint_std_mean_rad"] == pytest.approx(0.1 * np.sqrt(2 / 3), rel=1e-12)
    # every feature moves with one parameter: one principal component explains everything
    assert d["pca_cumulative_explained_variance"][0] == pytest.approx(1.0, abs=1e-9)
    positive = np.zeros((1, 3))
    assert coverage_rate(np.array([[0.0199, 0, 0]]), positive) == 1.0
    assert coverage_rate(np.array([[0.0201, 0, 0]]), positive) == 0.0
    assert coverage_rate(np.array([[0.0201, 0, 0]]), positive, radius=0.03) == 1.0


def test_the_squeeze_closes_every_closing_joint_by_ten_degrees(allegro):
    th = allegro.clip_joints(allegro.open_posture + 0.3 * allegro.closing)
    delta = allegro.squeeze_joints(th) - th
    room = (th + np.radians(10) * allegro.closing >= allegro.joint_lower) & (th + np.radians(10) * allegro.closing <= allegro.joint_upper)
    assert room.sum() >= 8
    np.testing.assert_allclose(delta[room], np.radians(10) * allegro.closing[room], atol=1e-12)


def test_export_writes_position_then_wxyz_and_replays_in_mujoco(sphere_case, tmp_path):
    """qpos[:7] is the wrist position then the wxyz quaternion: set as a free joint's qpos, the
    hand's bodies land where optigrasp's kinematics put them; the files read back to the grasps."""
    import mujoco

    hand, _, grasps = sphere_case
    paths = export_dexgraspbench(grasps, "objects/sphere", tmp_path)
    m = hand.mjmodel
    data = mujoco.MjData(m)
    for i in (0, 5):
        d = dict(np.load(paths[i], allow_pickle=False))
        qpos = d["grasp_qpos"]
        np.testing.assert_array_equal(qpos[:3], grasps.wrist_pos[i])
        np.testing.assert_array_equal(qpos[3:7], grasps.wrist_quat[i])
        assert abs(grasps.wrist_quat[i][0]) < 0.99  # a rotation that tells wxyz from xyzw
        data.qpos[:] = qpos
        mujoco.mj_kinematics(m, data)
        fk = hand.forward_kinematics(grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i])
        name = hand.body_names[hand.fingertips[0]]
        np.testing.assert_allclose(data.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)], fk[name][:3, 3], atol=1e-9)
        back = GraspSet(hand=hand.name, joint_names=hand.joint_names, wrist_pos=qpos[None, :3], wrist_quat=qpos[None, 3:7],
                        joints=qpos[None, 7:], pregrasp_wrist_pos=d["pregrasp_qpos"][None, :3], pregrasp_wrist_quat=d["pregrasp_qpos"][None, 3:7],
                        pregrasp_joints=d["pregrasp_qpos"][None, 7:], squeeze_joints=d["squeeze_qpos"][None, 7:], score=[0.0], status=["ok"])
        for f in ("wrist_pos", "wrist_quat", "joints", "pregrasp_wrist_pos", "pregrasp_wrist_quat", "pregrasp_joints", "squeeze_joints"):
            np.testing.assert_array_equal(getattr(back, f)[0], getattr(grasps, f)[i])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box_v00", "cylinder_v00"])
def test_agrees_with_dexgraspbench_on_borderline_grasps_of_single_piece_objects(name):
    """Calibration grasps (coarse, refined, nudged) on objects whose collision geometry is one
    hull in both judges: the verdicts match DexGraspBench's (MuJoCo 3.3.2's collision defaults)."""
    import mujoco

    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    entry = json.loads((CASES / "calibration" / "verdicts.json").read_text())["objects"][name]
    grasps = GraspSet.load(CASES / "calibration" / entry["grasps"])
    j = Judge(load_hand("allegro"), load_object(name))
    flags = j.scene.model.opt.disableflags
    assert flags & mujoco.mjtDisableBit.mjDSBL_MULTICCD and flags & mujoco.mjtDisableBit.mjDSBL_ISLAND
    r = j(grasps)
    assert np.mean(r.success == np.array(entry["success"])) >= 0.95


def test_verdicts_are_the_judges_without_its_metrics(sphere_case):
    hand, obj, grasps = sphere_case
    full = judge(hand, obj, grasps)
    success, failure = verdicts(hand, obj, grasps)
    np.testing.assert_array_equal(success, full.success)
    np.testing.assert_array_equal(failure, full.failure)
    success2, failure2 = verdicts(hand, obj, grasps, workers=2)
    np.testing.assert_array_equal(success2, full.success)
    np.testing.assert_array_equal(failure2, full.failure)


def test_a_hand_deep_in_the_object_does_not_overflow_mujocos_arena():
    """A LEAP prior sample 28 mm inside blob_500 makes ~300 contacts: MuJoCo's default arena
    overflowed (FatalError in mj_forward); the scene's arena holds it and the grasp is judged."""
    from optigrasp.hands import load_hand
    from optigrasp.objects import load_object

    grasps = GraspSet.load(DATA / "leap_arena_overflow.npz")
    result = judge(load_hand("leap"), load_object("blob_500"), grasps)
    assert not result.success[0] and result.penetration_depth_mm[0] > 20


def test_settled_pushes_end_early_with_the_protocols_verdicts(sphere_case):
    """With ``settle_m`` on, a push that has come to rest ends early: fewer physics chunks, the
    same verdicts on the reference grasps (DexGraspBench's), and off it is the protocol's."""
    hand, obj, grasps = sphere_case
    reference = json.loads((CASES / "dexgraspbench_reference.json").read_text())["allegro_sphere"]["dexgraspbench_success"]

    def run(config):
        j = Judge(hand, obj, config)
        chunks, original = [], j._check_stable
        j._check_stable = lambda: (chunks.append(1), original())
        success = [j.simulate(grasps, i)["success"] for i in range(len(grasps))]
        return success, len(chunks)

    protocol, protocol_chunks = run(JudgeConfig())
    settled, settled_chunks = run(JudgeConfig(settle_m=5e-4, settle_deg=0.5))
    assert protocol == settled == reference
    assert any(reference) and settled_chunks < 0.6 * protocol_chunks
    with pytest.raises(InvalidConfig, match="settle"):
        JudgeConfig(settle_m=-1.0)


def test_an_approach_that_pushes_the_object_off_ends_the_test_early(sphere_case):
    """With ``abort_beyond`` on, a grasp whose approach has already moved the object beyond that
    multiple of the limits fails at once, before any push; the reference grasps (DexGraspBench's
    verdicts) keep the protocol's verdicts, and off it is the protocol's."""
    hand, obj, grasps = sphere_case
    reference = json.loads((CASES / "dexgraspbench_reference.json").read_text())["allegro_sphere"]["dexgraspbench_success"]
    one = grasps.subset([0])
    # the wrist carried 12 cm past its grasp, through the 6 cm sphere: the palm shoves it off
    approach = (one.wrist_pos - one.pregrasp_wrist_pos) / np.linalg.norm(one.wrist_pos - one.pregrasp_wrist_pos)
    sweep = dataclasses.replace(one, wrist_pos=one.wrist_pos + 0.12 * approach)

    def run(config, g):
        j = Judge(hand, obj, config)
        pushes, original = [], j._check_stable
        j._check_stable = lambda: (pushes.append(bool(j.scene.data.xfrc_applied.any())), original())
        rows = [j.simulate(g, i) for i in range(len(g))]
        return rows, sum(pushes)

    protocol, _ = run(JudgeConfig(), sweep)
    early, pushed = run(JudgeConfig(abort_beyond=1.5), sweep)
    assert not protocol[0]["success"] and not early[0]["success"] and early[0]["failure"] == "dropped"
    assert pushed == 0 and (early[0]["object_translation_m"] >= 0.075 or early[0]["object_rotation_deg"] >= 22.5)
    assert [r["success"] for r in run(JudgeConfig(abort_beyond=1.5), grasps)[0]] == reference
    with pytest.raises(InvalidConfig, match="abort_beyond"):
        JudgeConfig(abort_beyond=0.5)
