"""The refinement NLP: every term and constraint against finite differences, the linearization
against exact distances, and the behaviours users rely on."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from optigrasp import GraspSet
from tests.fixtures import JUDGE_CASES
from optigrasp.errors import InvalidConfig, InvalidGrasp
from optigrasp.geometry import ObjectGeometry
from optigrasp.hands import load_hand
from optigrasp.rotations import rotvec_to_matrix, matrix_to_quat
from optigrasp.solvers.config import RefineConfig
from optigrasp.solvers.linearize import GraspState, Linearizer, state_from_grasp
from optigrasp.solvers.problem import RefineProblem
from optigrasp.solvers.refine import Refiner, refine


@pytest.fixture(scope="module")
def box():
    return ObjectGeometry.from_mesh(trimesh.creation.box([0.06, 0.06, 0.06]), name="box6")


@pytest.fixture(scope="module")
def allegro_problem():
    return RefineProblem(load_hand("allegro"))


# Solved and free of penetration; the box grasps of palm_facing rest the palm on a face and
# their fingers reach nothing when closing, so their status is no_contact rather than ok.
SOLVED_FREE = ("ok", "no_contact")


def palm_facing(hand, obj_half: float, gap: float, joints=None):
    """Wrist pose with the palm facing the box face x = +obj_half from ``gap`` m (negative: inside)."""
    q = matrix_to_quat(rotvec_to_matrix(np.array([0.0, -np.pi / 2, 0.0])))  # palm normal (+z) → −x
    th = hand.clip_joints(hand.open_posture + 0.4 * hand.closing) if joints is None else joints
    t = np.zeros(3)
    pts = hand.contact_points(t, q, th)
    palm = hand.contact_candidates.body == hand.palm_body
    n = hand.palm_normal_world(t, q, th)
    assert n @ np.array([-1.0, 0, 0]) > 0.99
    t = t + np.array([obj_half + gap - pts[palm, 0].min(), -pts[palm, 1].mean(), -pts[palm, 2].mean()])
    return t, q, th


def central_difference(f, x, h=1e-6):
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.asarray(f(x + e)).ravel() - np.asarray(f(x - e)).ravel()) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.fixture(scope="module")
def linearized(allegro_problem, box):
    """A parameter vector at a grasp 3 mm inside the box, and a nearby x."""
    hand = allegro_problem.hand
    ref = Refiner(hand, box, problem=allegro_problem)
    t, q, th = palm_facing(hand, 0.03, -0.003)
    state = state_from_grasp(t, q, th)
    p = ref.linearizer.parameters(state, state)
    rng = np.random.default_rng(0)
    x = ref._x(state)
    x[:6] += rng.normal(scale=0.01, size=6)
    x[6 : 6 + hand.n_joints] += rng.normal(scale=0.05, size=hand.n_joints)
    x[6 + hand.n_joints :] = rng.uniform(0, 0.01, size=len(x) - 6 - hand.n_joints)
    return ref, state, p, x


@pytest.mark.parametrize("term", ["contact_energy", "contact_distance", "touch", "proximity", "slack", "opposition", "wrench", "objective", "constraints"])
def test_term_jacobians_match_finite_differences(allegro_problem, linearized, term):
    _, _, p, x = linearized
    fn, jac = allegro_problem.terms[term], allegro_problem.jacobians[term]
    J = np.array(jac(x, p))
    J_fd = central_difference(lambda v: np.array(fn(v, p)), x)
    scale = max(1.0, np.abs(J).max())
    np.testing.assert_allclose(J, J_fd, atol=1e-5 * scale, rtol=1e-5)


def test_the_opposition_weight_is_a_parameter_of_the_problem(allegro_problem, linearized, box):
    """The objective holds ``lambda_opposition`` × the opposition term with the weight read from
    the parameter vector, which the linearizer fills with its ``opposition`` (by default the
    problem config's ``lambda_opposition``): a retry at another weight solves the same problem."""
    ref, state, p, x = linearized
    pr = allegro_problem
    assert ref.linearizer.opposition == pr.config.lambda_opposition
    P = pr.layout.unpack(p)
    assert P["opposition_weight"][0] == pr.config.lambda_opposition
    objective = lambda w: float(pr.terms["objective"](x, pr.layout.pack({**P, "opposition_weight": w})))  # noqa: E731
    opposition = float(pr.terms["opposition"](x, p))
    assert opposition > 0
    assert objective(30.0) - objective(0.0) == pytest.approx(30.0 * opposition, rel=1e-9)
    stronger = Linearizer(pr, box, share=ref.linearizer, opposition=30.0).parameters(state, state)
    assert pr.layout.unpack(stronger)["opposition_weight"][0] == 30.0
    np.testing.assert_array_equal(np.delete(stronger, pr.layout.blocks["opposition_weight"][0]), np.delete(p, pr.layout.blocks["opposition_weight"][0]))


def test_wrench_term_is_the_net_wrench_of_the_finger_forces(allegro_problem, linearized):
    ref, state, p, x = linearized
    hand = allegro_problem.hand
    assert allegro_problem.n_friction == 0  # no force variables while the term is off
    pr = RefineProblem(hand, RefineConfig(lambda_wrench=10.0))
    assert pr.nx == allegro_problem.nx + 2 * pr.n_fingers
    x = np.concatenate([x, np.random.default_rng(1).uniform(-0.5, 0.5, size=2 * pr.n_fingers)])
    P = pr.layout.unpack(p)
    assert P["finger_select"].sum() == pr.n_fingers  # a touch point per finger, active or not
    P["finger_active"][:] = 1.0  # the open fingers are over 2 cm away: switch them all on
    p = pr.layout.pack(P)
    J = np.array(pr.jacobians["wrench"](x, p))
    J_fd = central_difference(lambda v: np.array(pr.terms["wrench"](v, p)), x)
    np.testing.assert_allclose(J, J_fd, atol=1e-5 * max(1.0, np.abs(J).max()), rtol=1e-5)
    assert np.abs(J[0, 6 : 6 + hand.n_joints]).max() > 0  # moving the fingers changes the torque
    friction = pr.unpack_x(x)["friction"].reshape(-1, 2)
    pts = hand.contact_points(*_grasp_of(pr, x, P))
    f0 = pr.config.wrench_force_n
    net_f, net_tau = np.zeros(3), np.zeros(3)
    for k in range(pr.n_fingers):
        F = P["finger_active"][k] * (-f0 * P["finger_normal"][k] + friction[k] @ np.stack([P["finger_t1"][k], P["finger_t2"][k]]))
        net_f += F
        net_tau += np.cross(P["finger_select"][k] @ pts - P["object_center"], F)
    expected = (net_f @ net_f + net_tau @ net_tau / P["torque_radius"][0] ** 2) / f0**2
    assert float(pr.terms["wrench"](x, p)) == pytest.approx(expected, rel=1e-9)
    assert float(pr.terms["wrench"](x, p)) > 0
    # the friction variables are bounded by the pyramid inscribed in the cone
    lo, hi = pr.x_bounds(x)
    fmax = pr.config.wrench_friction * f0 / np.sqrt(2)
    np.testing.assert_allclose(hi[-2 * pr.n_fingers :], fmax)
    np.testing.assert_allclose(lo[-2 * pr.n_fingers :], -fmax)


def _grasp_of(pr, x, P):
    """(wrist_pos, wrist_quat, joints) of decision vector ``x`` about the prior in ``P``."""
    u = pr.unpack_x(x)
    R = P["R0"] @ rotvec_to_matrix(u["dw"])
    return P["t0"] + u["dt"], matrix_to_quat(R), u["theta"]


def test_contact_energy_is_the_exact_hinge_at_the_optimal_slacks(allegro_problem, linearized):
    pr = allegro_problem
    ref, state, p, x = linearized
    d = np.array(pr.terms["contact_distance"](x, p)).ravel()
    x = x.copy()
    n = pr.n_joints
    x[6 + n : 6 + n + pr.n_contacts] = np.maximum(0.0, d - pr.config.contact_threshold_m)  # the smallest feasible slacks
    assert float(pr.terms["contact_energy"](x, p)) == pytest.approx(np.sum(np.maximum(0.0, d - 0.02)))


def test_linearized_penetration_is_exact_at_the_point_and_first_order_nearby(allegro_problem, linearized, box):
    pr = allegro_problem
    ref, state, p, _ = linearized
    hand = pr.hand
    x0 = ref._x(state)
    pen = pr.rows["penetration"]

    # the row of the deepest pair's witness point (its plane value at x0 is the distance)
    g0 = np.array(pr.terms["constraints"](x0, p)).ravel()[pen]
    witness = int(np.argmin(g0))

    def model_min(x):
        return np.array(pr.terms["constraints"](x, p)).ravel()[pen][witness]  # slacks are zero in the probes

    def exact_min(x):
        u = pr.unpack_x(x)
        s = GraspState(state.t0, state.R0, u["dt"], u["dw"], u["theta"])
        return ref.linearizer.min_distance(s.wrist_pos, s.wrist_quat, s.theta)

    assert exact_min(x0) < 0  # the palm is inside
    assert model_min(x0) == pytest.approx(exact_min(x0), abs=1e-7)
    assert g0.min() == pytest.approx(exact_min(x0), abs=1e-7)  # no key point reads deeper at x0
    rng = np.random.default_rng(1)
    direction = np.zeros(pr.nx)
    direction[:6 + hand.n_joints] = rng.normal(size=6 + hand.n_joints) * np.r_[np.full(3, 0.01), np.full(3, 0.1), np.full(hand.n_joints, 0.1)]
    errors = [abs(model_min(x0 + h * direction) - exact_min(x0 + h * direction)) for h in (0.02, 0.01, 0.005)]
    # second-order error: halving the step divides it by ~4
    assert errors[2] < 1e-4 and errors[1] < errors[0] * 0.5 and errors[2] < errors[1] * 0.5


def test_hand_5mm_inside_a_box_ends_within_epsilon(allegro_problem, box):
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, -0.005)
    res = Refiner(hand, box, dataclasses.replace(allegro_problem.config, retry_residual=0.0), problem=allegro_problem).refine_one(t, q, th)
    assert res["before"].penetration > 0.004
    assert res["after"].penetration <= allegro_problem.config.epsilon_m
    # the palm rests on the face, but no finger reaches the box when closing: nothing is held
    assert res["status"] == "no_contact"
    # the retries (a grasp that is not ok is refined again) end within epsilon too
    retried = Refiner(hand, box, problem=allegro_problem).refine_one(t, q, th)
    assert retried["after"].penetration <= allegro_problem.config.epsilon_m and retried["outer_iterations"] > res["outer_iterations"]


def spy_on_solves(ref) -> list:
    """Make ``ref`` solve through a spy of its problem; returns the list that collects each
    solve's (positional arguments, result)."""
    problem, solves = ref.problem, []

    class Spy:
        def __getattr__(self, name):
            return getattr(problem, name)

        def solve(self, *args, **kwargs):
            out = problem.solve(*args, **kwargs)
            solves.append((args, out))
            return out

    ref.problem = Spy()
    return solves


@pytest.mark.parametrize("warm", [False, True])
def test_ipopt_warm_start_hands_on_the_multipliers(allegro_problem, box, warm):
    """``ipopt_warm_start=True`` (the default): every solve after the first starts from the
    previous one's multipliers; off, none is handed on. Either way the grasp ends free."""
    hand = allegro_problem.hand
    cfg = dataclasses.replace(allegro_problem.config, ipopt_warm_start=warm, repair_residual=0.0, retry_residual=0.0)
    problem = allegro_problem if warm == allegro_problem.config.ipopt_warm_start else RefineProblem(hand, cfg)
    ref = Refiner(hand, box, cfg, problem=problem)
    solves = spy_on_solves(ref)
    res = ref.refine_one(*palm_facing(hand, 0.03, -0.005))
    handed = [len(args) > 4 and args[4] is not None for args, _ in solves]
    assert len(handed) >= 2
    assert handed == [False] + [warm] * (len(handed) - 1)
    assert res["status"] in SOLVED_FREE and res["after"].penetration <= cfg.epsilon_m


@pytest.mark.parametrize("max_outer", [1, 2])
def test_a_first_solve_can_stop_early_and_the_loop_goes_on(allegro_problem, box, max_outer):
    """``ipopt_first_max_iter``: the first solve of a loop with more linearizations to come stops
    after that many IPOPT iterations and never ends the loop; the grasp still ends free. With one
    linearization (``max_outer`` 1) no solve is cut short."""
    hand = allegro_problem.hand
    cfg = dataclasses.replace(allegro_problem.config, ipopt_first_max_iter=3, max_outer=max_outer, repair_residual=0.0, retry_residual=0.0)
    problem = RefineProblem(hand, cfg)
    ref = Refiner(hand, box, cfg, problem=problem)
    solves = spy_on_solves(ref)
    res = ref.refine_one(*palm_facing(hand, 0.03, -0.005))
    calls = [(out["iterations"], out["capped"], out["return_status"]) for _, out in solves]
    assert res["status"] in SOLVED_FREE and res["after"].penetration <= cfg.epsilon_m
    if max_outer == 1:
        assert not any(capped for _, capped, _ in calls) and calls[0][0] > 3
    else:
        assert calls[0] == (3, True, "Maximum_Iterations_Exceeded")
        assert len(calls) >= 2 and not any(capped for _, capped, _ in calls[1:])
        assert res["ipopt_status"] != "Maximum_Iterations_Exceeded"


def crossed_fingers(hand):
    """The palm 5 mm from the box face with the first and middle fingers abducted into each other."""
    t, q, th = palm_facing(hand, 0.03, 0.005)
    th = th.copy()
    th[hand.joint_names.index("ffj0")], th[hand.joint_names.index("mfj0")] = -0.25, 0.25
    return t, q, hand.clip_joints(th)


def test_fingers_inside_one_another_end_apart(allegro_problem, box):
    """Self collision is a constraint like penetration: a start with two fingers deep in each
    other ends with them apart (within ``self_epsilon_m`` by exact distance)."""
    hand, cfg = allegro_problem.hand, allegro_problem.config
    res = Refiner(hand, box, problem=allegro_problem).refine_one(*crossed_fingers(hand))
    assert res["before"].self_penetration > 0.005
    assert res["after"].self_penetration <= cfg.self_epsilon_m
    assert res["after"].penetration <= cfg.epsilon_m
    assert res["status"] in SOLVED_FREE


def test_a_repair_never_pushes_fingers_into_one_another(allegro_problem, box):
    """The repair (the wrench term) may find a better balanced grip with fingers pushed into one
    another (here: every repair solve crosses two fingers, and such a grip is reported perfectly
    balanced); such a repair is not taken."""
    from optigrasp.solvers.linearize import Linearizer

    hand = allegro_problem.hand
    g = GraspSet.load(JUDGE_CASES / "allegro_cyl.npz")  # a wrap in contact: its status is ok, so it is repaired
    cyl = ObjectGeometry.from_mesh(JUDGE_CASES / "cyl6x12.obj")
    cfg = dataclasses.replace(allegro_problem.config, repair_residual=1e-12)  # every grasp is repaired
    ref = Refiner(hand, cyl, cfg, problem=allegro_problem)
    problem, _ = ref._repair_problem()
    crossed = crossed_fingers(hand)[2]
    abduction = [hand.joint_names.index("ffj0"), hand.joint_names.index("mfj0")]

    repair_solves = []

    class Crossing:  # the repair problem, but every solve ends with the two fingers crossed
        def __getattr__(self, name):
            return getattr(problem, name)

        def solve(self, *args, **kwargs):
            repair_solves.append(1)
            out = problem.solve(*args, **kwargs)
            out["x"] = out["x"].copy()
            out["x"][6 + np.array(abduction)] = crossed[abduction]
            return out

    spy = Crossing()
    ref._repair = (spy, Linearizer(spy, cyl))
    finish = ref._finish

    def flattering_finish(solved, before):  # a crossed grasp's grip is reported perfectly balanced
        out = finish(solved, before)
        if out["after"].self_penetration > cfg.self_epsilon_m:
            out["grip_residual"] = 0.0
        return out

    ref._finish = flattering_finish
    res = ref.refine_one(g.wrist_pos[2], g.wrist_quat[2], g.joints[2])
    assert repair_solves  # the repair ran
    assert res["after"].self_penetration <= cfg.self_epsilon_m
    assert res["status"] == "ok"


def test_the_repair_linearizes_from_the_main_solves_geometry(allegro_problem, box):
    """The repair starts where the main solve's exact check left the grasp: its linearizer reads
    that grasp's kinematics and surface query from the main linearizer's memo and gives the
    parameters a linearizer of its own gives; it shares only with one of the same hand and object."""
    hand = allegro_problem.hand
    ref = Refiner(hand, box, problem=allegro_problem)
    problem, shared = ref._repair_problem()
    state = state_from_grasp(*palm_facing(hand, 0.03, 0.003))
    ref.linearizer.exact_check(state.wrist_pos, state.wrist_quat, state.theta)
    assert shared._memo is ref.linearizer._memo
    p = shared.parameters(state, state)
    assert shared.opposition == 0.0  # the repair solves without the opposition term
    np.testing.assert_array_equal(p, Linearizer(problem, box, opposition=0.0).parameters(state, state))
    other = ObjectGeometry.from_mesh(trimesh.creation.box([0.05, 0.05, 0.05]), name="box5")
    with pytest.raises(InvalidConfig, match="same hand and object"):
        Linearizer(problem, other, share=ref.linearizer)


def test_refining_needs_the_grasps_hand_and_a_whole_number_of_workers(box):
    allegro, leap = load_hand("allegro"), load_hand("leap")
    other = GraspSet.from_grasps(leap, [[0.0, 0.0, 0.1]], [[1.0, 0.0, 0.0, 0.0]], leap.clip_joints(leap.open_posture)[None])
    with pytest.raises(InvalidGrasp, match="'leap'.*'allegro'"):
        refine(allegro, box, other)
    own = GraspSet.from_grasps(allegro, [[0.0, 0.0, 0.1]], [[1.0, 0.0, 0.0, 0.0]], allegro.clip_joints(allegro.open_posture)[None])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InvalidConfig, match="workers"):
            refine(allegro, box, own, workers=bad)


def test_feasible_grasp_in_contact_stays_close(allegro_problem):
    """A wrap of a cylinder (DexGraspBench accepts it) that is free of penetration and in contact."""

    cases = JUDGE_CASES
    g = GraspSet.load(cases / "allegro_cyl.npz")
    obj = ObjectGeometry.from_mesh(cases / "cyl6x12.obj")
    hand = allegro_problem.hand
    ref = Refiner(hand, obj, problem=allegro_problem)
    before = ref.linearizer.exact_check(g.wrist_pos[2], g.wrist_quat[2], g.joints[2])
    assert before.penetration < 1e-4 and before.contact_distance.min() < 0.002
    res = ref.refine_one(g.wrist_pos[2], g.wrist_quat[2], g.joints[2])
    assert res["status"] == "ok"
    assert np.linalg.norm(res["wrist_pos"] - g.wrist_pos[2]) < 0.01
    assert np.max(np.abs(res["joints"] - g.joints[2])) < 0.2


def test_hand_a_few_centimetres_away_is_pulled_into_the_band(allegro_problem, box):
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, 0.04)
    res = Refiner(hand, box, problem=allegro_problem).refine_one(t, q, th)
    before, after = res["before"], res["after"]
    palm = hand.contact_candidates.body == hand.palm_body
    assert before.contact_distance[palm].min() > 0.035
    assert after.contact_distance[palm].min() < 0.02  # within the 2 cm band
    assert after.contact_energy < before.contact_energy
    assert after.penetration <= allegro_problem.config.epsilon_m


def test_joint_limits_and_couplings_hold():
    hand = load_hand("shadow")
    obj = ObjectGeometry.from_mesh(trimesh.creation.box([0.06, 0.06, 0.06]))
    rng = np.random.default_rng(2)
    th = hand.clip_joints(rng.uniform(hand.joint_lower, hand.joint_upper))
    q = matrix_to_quat(rotvec_to_matrix(np.array([0.0, 0.0, 0.0])))
    t = np.array([-0.3, 0.0, 0.05])
    res = Refiner(hand, obj).refine_one(t, q, th)
    j = res["joints"]
    assert np.all(j >= hand.joint_lower - 1e-9) and np.all(j <= hand.joint_upper + 1e-9)
    for c in hand.couplings:
        assert j[c.follower] == pytest.approx(c.ratio * j[c.leader], abs=1e-6)


def test_infeasible_start_ends_with_a_failure_status(allegro_problem):
    hand = allegro_problem.hand
    big = ObjectGeometry.from_mesh(trimesh.creation.box([0.8, 0.8, 0.8]))
    t, q, th = palm_facing(hand, 0.4, -0.4)  # the whole hand deep inside: no trust-region path out
    res = Refiner(hand, big, problem=allegro_problem).refine_one(t, q, th)
    assert res["status"] != "ok"
    assert res["after"].penetration > allegro_problem.config.epsilon_m


def test_a_free_start_never_ends_penetrating(allegro_problem, box):
    """When every solve lands inside the object (here: forced to end 2 cm nearer the box than
    the prior, 1.5 cm inside it), the refinement returns the latest iterate that passed the exact
    check — the free prior — never the penetrating one."""
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, 0.005)
    # no repair solve and no retry: they would use their own (not sinking) problems
    ref = Refiner(hand, box, dataclasses.replace(allegro_problem.config, repair_residual=0.0, retry_residual=0.0), problem=allegro_problem)
    assert ref.linearizer.exact_check(t, q, th).penetration == 0.0

    class Sinking:  # the problem, but every solve ends with the wrist inside the box
        def __getattr__(self, name):
            return getattr(allegro_problem, name)

        def solve(self, *args, **kwargs):
            out = allegro_problem.solve(*args, **kwargs)
            out["x"] = out["x"].copy()
            out["x"][0] = -0.02  # δt along x: toward the box, from the prior
            return out

    ref.problem = Sinking()
    res = ref.refine_one(t, q, th)
    assert res["outer_iterations"] == allegro_problem.config.max_outer_recovery  # it kept trying
    assert res["after"].penetration <= allegro_problem.config.epsilon_m
    assert res["status"] in SOLVED_FREE
    np.testing.assert_allclose(res["wrist_pos"], t, atol=1e-12)  # the prior, the only free iterate


@pytest.mark.parametrize("retreat", [True, False])
def test_a_grasp_left_in_the_object_is_solved_again_from_a_retreat(allegro_problem, box, retreat):
    """When the first solve cannot leave the object (here: its every iterate held at the start,
    1 cm inside the box), the grasp is solved once more from the prior opened and backed off
    along −palm normal until free (``retreat_tries``); that solve ends free. Without retreat
    tries the grasp keeps its penetration status."""
    hand, cfg = allegro_problem.hand, allegro_problem.config
    t, q, th = palm_facing(hand, 0.03, -0.01)
    tries = cfg.retreat_tries if retreat else ()
    ref = Refiner(hand, box, dataclasses.replace(cfg, repair_residual=0.0, retry_residual=0.0, retreat_tries=tries), problem=allegro_problem)
    calls = []

    class Stuck:  # the problem, but the first solve's every iterate stays where it started
        def __getattr__(self, name):
            return getattr(allegro_problem, name)

        def solve(self, x_start, *args, **kwargs):
            out = allegro_problem.solve(x_start, *args, **kwargs)
            calls.append(1)
            if len(calls) <= cfg.max_outer_recovery:
                out["x"] = np.array(x_start, float)
            return out

    ref.problem = Stuck()
    res = ref.refine_one(t, q, th)
    assert res["before"].penetration > 0.009
    if retreat:
        assert res["after"].penetration <= cfg.epsilon_m and res["status"] in SOLVED_FREE
        assert res["outer_iterations"] > cfg.max_outer_recovery  # both solves' effort counts
    else:
        assert res["status"] == "penetration" and res["outer_iterations"] == cfg.max_outer_recovery


def test_same_input_same_output(allegro_problem, box):
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, -0.002)
    g = GraspSet.from_grasps(hand, t, q, th)
    a = refine(hand, box, GraspSet.concatenate([g, g]))
    b = refine(hand, box, GraspSet.concatenate([g, g]), workers=2)
    np.testing.assert_array_equal(a.grasps.wrist_pos, b.grasps.wrist_pos)
    np.testing.assert_array_equal(a.grasps.joints, b.grasps.joints)
    np.testing.assert_array_equal(a.grasps.joints[0], a.grasps.joints[1])
    assert list(a.status) == list(b.status)
    assert a.grasps.status.tolist() == a.status.tolist()
    assert np.all(a.pregrasp_penetration == 0.0)
    # the time split: IPOPT calls within the grasp's time, function evaluations within them
    assert np.all(a.function_seconds > 0) and np.all(a.function_seconds < a.solver_seconds)
    assert np.all(a.solver_seconds < a.seconds)


def test_the_refinement_and_its_judge_run_without_torch(tmp_path):
    """The NLP never needs torch: with torch unimportable, a grasp is refined and judged."""
    import os
    import subprocess
    import sys

    script = """
import sys

class NoTorch:  # any import of torch raises ModuleNotFoundError
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r}")

sys.meta_path.insert(0, NoTorch())
import numpy as np, trimesh
from optigrasp import GraspSet, load_hand
from optigrasp.evaluation.judge import judge
from optigrasp.geometry import ObjectGeometry
from optigrasp.rotations import matrix_to_quat, rotvec_to_matrix
from optigrasp.solvers.refine import refine
from optigrasp.solvers.config import RefineConfig
hand = load_hand("allegro")
box = ObjectGeometry.from_mesh(trimesh.creation.box([0.06, 0.06, 0.06]), name="box6")
q = matrix_to_quat(rotvec_to_matrix(np.array([0.0, -np.pi / 2, 0.0])))
th = hand.clip_joints(hand.open_posture + 0.4 * hand.closing)
g = GraspSet.from_grasps(hand, np.array([0.13, 0.0, 0.0]), q, th)
res = refine(hand, box, g, RefineConfig(jit=False, max_outer=1, max_outer_recovery=1, repair_residual=0.0, retry_residual=0.0))
verdict = judge(hand, box, res.grasps)
print(res.status[0], len(verdict.success), "torch" in sys.modules)
"""
    env = {**os.environ, "MUJOCO_GL": "egl", "OPTIGRASP_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    status, judged, torch_loaded = out.stdout.split()
    assert status in ("ok", "penetration", "solver_failed", "no_contact") and judged == "1" and torch_loaded == "False"


def test_min_distance_and_exact_penetration_are_the_brute_force_minimum(allegro_problem, box):
    """The pruned searches give the minimum over every (geom, piece) pair."""
    from optigrasp.collision import IDENTITY, signed_distance

    from optigrasp.objects import load_object

    hand = allegro_problem.hand
    mug = load_object("mug_v00")  # many convex pieces
    for obj in (box, mug):
        ref = Refiner(hand, obj, problem=allegro_problem)
        for gap in (-0.004, 0.0005, 0.01, 0.04):
            t, q, th = palm_facing(hand, 0.03, gap)
            poses = hand.geom_poses(t, q, th)
            brute = min(signed_distance(g.shape, poses[i], p.shape, IDENTITY)[0] for i, g in enumerate(hand.geoms) for p in obj.pieces)
            d = ref.linearizer.min_distance(t, q, th)
            assert d == pytest.approx(brute, abs=1e-9) if brute <= 0.05 else d == np.inf
            assert ref.linearizer.exact_check(t, q, th).penetration == pytest.approx(max(0.0, -brute), abs=1e-9)


def test_distance_bounds_never_exceed_the_exact_signed_distance(allegro_problem):
    """The bounds that let searches skip coal queries are lower bounds of the signed distances,
    penetrating pairs included; the self-collision rows they prune are those of every pair."""
    from optigrasp.collision import IDENTITY, signed_distance

    from optigrasp.objects import load_object

    hand = allegro_problem.hand
    mug = load_object("mug_v00")  # many convex pieces
    ref = Refiner(hand, mug, problem=allegro_problem)
    lin = ref.linearizer
    rng = np.random.default_rng(3)
    c = mug.surface_points.mean(axis=0)
    deepest = 0.0
    for _ in range(12):
        t, q, th = palm_facing(hand, 0.0, rng.uniform(-0.03, 0.01), hand.clip_joints(hand.open_posture + rng.uniform(0, 1.2) * hand.closing))
        t = t + c + rng.normal(scale=0.01, size=3)
        poses = hand.geom_poses(t, q, th)
        bounds = lin.piece_bounds(poses)
        exact = np.array([[signed_distance(g.shape, poses[i], p.shape, IDENTITY)[0] for p in mug.pieces] for i, g in enumerate(hand.geoms)])
        assert np.all(bounds <= exact + 1e-9)
        deepest = min(deepest, exact.min())
        for cutoff in (0.0, 0.02):
            rows = lin._self_distances(poses, cutoff, witness=False)
            brute = sorted(d for a, b in lin.pairs if (d := signed_distance(hand.geoms[a].shape, poses[a], hand.geoms[b].shape, poses[b])[0]) < cutoff)
            np.testing.assert_allclose([r[0] for r in rows], brute, atol=1e-12)
    assert deepest < -0.005  # penetrating configurations were among them


def test_pregrasp_way_to_the_grasp_is_checked(allegro_problem, box):
    """A pregrasp candidate that is free itself but whose way to the grasp meets the object is
    passed over for the next one; without path checks the first free candidate is taken; when
    every way is blocked, a free candidate is still preferred to a penetrating one."""
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, 0.01)
    ref = Refiner(hand, box, problem=allegro_problem)
    tries = ref.config.pregrasp_tries
    n = hand.palm_normal_world(t, q, th)
    calls = []

    def fake_min_distance(wrist_pos, wrist_quat, joints, cutoff=0.05):  # blocked a quarter of the way from the first candidate
        calls.append((np.array(wrist_pos), np.array(joints)))
        return -0.002 if len(calls) == 2 else 0.01

    ref.linearizer.min_distance = fake_min_distance
    (pos, _, joints), pen = ref.pregrasp(t, q, th)
    assert pen == 0.0 and len(calls) == 2 * (1 + ref.config.pregrasp_path_checks)  # two candidates, each with its way
    np.testing.assert_allclose(pos, t - tries[1][1] * n, atol=1e-12)  # the second candidate
    first_joints = calls[0][1]
    np.testing.assert_allclose(calls[1][1], 0.75 * first_joints + 0.25 * th, atol=1e-12)  # on the way, as the judge moves
    assert not any(np.allclose(c[1], th) for c in calls)  # the grasp itself is not a check
    calls.clear()
    ref.config = dataclasses.replace(ref.config, pregrasp_path_checks=0)
    (pos, _, _), pen = ref.pregrasp(t, q, th)
    assert len(calls) == 1 and pen == 0.0
    np.testing.assert_allclose(pos, t - tries[0][1] * n, atol=1e-12)
    # every way blocked; the first candidate penetrates, the second is free with the shallowest way
    ref.config = dataclasses.replace(ref.config, pregrasp_path_checks=3)
    calls.clear()

    def blocked(wrist_pos, wrist_quat, joints, cutoff=0.05):
        calls.append(1)
        k = len(calls)
        if k == 1:
            return -0.003  # the first candidate itself
        return 0.01 if (k - 2) % 4 == 0 else -0.001 * (1 + abs(k - 5))  # later candidates free, their ways not

    ref.linearizer.min_distance = blocked
    (pos, _, _), pen = ref.pregrasp(t, q, th)
    assert pen == 0.0
    np.testing.assert_allclose(pos, t - tries[1][1] * n, atol=1e-12)


def test_pregrasp_keeps_fingers_out_of_one_another(allegro_problem, box):
    """A free pregrasp candidate whose opened fingers overlap each other beyond what the grasp
    itself has is passed over for the next one; the grasp's own self contact is allowed."""
    hand = allegro_problem.hand
    t, q, th = palm_facing(hand, 0.03, 0.01)
    ref = Refiner(hand, box, problem=allegro_problem)
    tries = ref.config.pregrasp_tries
    n = hand.palm_normal_world(t, q, th)

    def fake_self_penetration(wrist_pos, wrist_quat, joints, grasp=0.0, first=0.004):
        # 4 mm at the first candidate (no back-off, fingers opened), ``grasp`` elsewhere
        if np.allclose(wrist_pos, t) and np.allclose(joints, th):
            return grasp
        return first if np.allclose(wrist_pos, t - tries[0][1] * n) else grasp

    ref.linearizer.self_penetration = fake_self_penetration
    (pos, _, _), pen = ref.pregrasp(t, q, th)
    assert pen == 0.0
    np.testing.assert_allclose(pos, t - tries[1][1] * n, atol=1e-12)  # the second candidate
    # a grasp already 5 mm in itself: the first candidate (4 mm) is no worse, and is taken
    ref.linearizer.self_penetration = lambda *a: fake_self_penetration(*a, grasp=0.005)
    (pos, _, _), _ = ref.pregrasp(t, q, th)
    np.testing.assert_allclose(pos, t - tries[0][1] * n, atol=1e-12)


def test_an_acceptable_stop_holds_the_constraints_as_a_solved_one(allegro_problem, box):
    """IPOPT stops at the first acceptable iterate (``ipopt_acceptable_iter`` 1): that iterate
    violates no constraint by more than ``ipopt_constr_viol_tol``, and without the acceptable
    stop IPOPT goes on to an optimum of the same problem whose objective is under 0.1 % lower."""
    pr, cfg = allegro_problem, allegro_problem.config
    assert cfg.ipopt_acceptable_iter == 1
    ref = Refiner(pr.hand, box, problem=pr)
    state = state_from_grasp(*palm_facing(pr.hand, 0.03, 0.005))  # 5 mm from the box
    p = ref.linearizer.parameters(state, state)
    x0 = pr.feasible_slacks(ref._x(state), p)
    lbx, ubx = pr.x_bounds(x0)
    out = pr.solve(x0, p, lbx, ubx)
    assert out["return_status"] == "Solved_To_Acceptable_Level"
    violation = np.maximum(pr.lbg - out["g"], out["g"] - pr.ubg).max()
    assert violation <= cfg.ipopt_constr_viol_tol
    assert np.all(out["x"] >= lbx) and np.all(out["x"] <= ubx)
    strict = RefineProblem(pr.hand, dataclasses.replace(cfg, ipopt_acceptable_iter=0))
    full = strict.solve(x0, p, lbx, ubx)
    assert full["return_status"] == "Solve_Succeeded"
    assert full["iterations"] > out["iterations"]
    assert full["f"] <= out["f"] <= full["f"] + 1e-3 * abs(full["f"])


def test_a_solve_can_be_saved_and_reproduced(allegro_problem, linearized, tmp_path):
    pr = allegro_problem
    ref, state, p, _ = linearized
    x0 = pr.feasible_slacks(ref._x(state), p)
    lbx, ubx = pr.x_bounds(x0)
    pr.save_instance(tmp_path / "case.npz", x0, p, lbx, ubx)
    inst = RefineProblem.load_instance(tmp_path / "case.npz")
    assert inst["hand"] == "allegro" and inst["config"] == pr.config
    a = pr.solve(inst["x0"], inst["p"], inst["lbx"], inst["ubx"])
    b = pr.solve(x0, p, lbx, ubx)
    np.testing.assert_array_equal(a["x"], b["x"])
    assert a["return_status"] == b["return_status"]


@pytest.mark.slow
def test_a_compiled_problem_solves_like_the_interpreted_one(allegro_problem, linearized, monkeypatch, caplog):
    """jit=True: the compiled functions give bitwise the same iterates; the library is built
    once and the next problem loads it from the cache, as jit="auto" does when allowed. The
    build says once which problem it compiles, how to skip it (in the API's and the command's
    spelling) and how long it took."""
    import time

    from optigrasp.solvers.problem import compiled_problem_dir

    pr = allegro_problem
    assert not pr.compiled  # the suite runs with OPTIGRASP_JIT=0 (conftest)
    with caplog.at_level("WARNING", logger="optigrasp.solvers.problem"):
        compiled = RefineProblem(pr.hand, dataclasses.replace(pr.config, jit=True))
    assert compiled.compiled
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert lines[0].startswith("compiling the allegro main refinement problem") and "`optigrasp refine --set jit=false`" in lines[0]
    assert lines[1].startswith("compiled the allegro main refinement problem in ")
    ref, state, p, _ = linearized
    x0 = pr.feasible_slacks(ref._x(state), p)
    lbx, ubx = pr.x_bounds(x0)
    lam = ()
    for _ in range(2):  # the first solve of a grasp, then one warm-started from its multipliers
        a, b = pr.solve(x0, p, lbx, ubx, *lam), compiled.solve(x0, p, lbx, ubx, *lam)
        np.testing.assert_array_equal(b["x"], a["x"])
        np.testing.assert_array_equal(b["lam_g"], a["lam_g"])
        assert a["iterations"] == b["iterations"] and a["return_status"] == b["return_status"]
        lam = (a["lam_x"], a["lam_g"])
    libraries = list(compiled_problem_dir().glob("refine_*.so"))
    assert len(libraries) == 1
    monkeypatch.setenv("OPTIGRASP_JIT", "1")
    t = time.perf_counter()
    auto = RefineProblem(pr.hand, dataclasses.replace(pr.config, jit="auto"))
    assert time.perf_counter() - t < 10.0  # loaded, not rebuilt (a build takes ~25 s)
    assert auto.compiled
    assert list(compiled_problem_dir().glob("refine_*.so")) == libraries


def test_a_missing_compiler_is_a_clear_error(allegro_problem, monkeypatch, tmp_path):
    from optigrasp.errors import CompilerUnavailable

    monkeypatch.setenv("OPTIGRASP_CACHE_DIR", str(tmp_path))  # nothing cached: it must build
    monkeypatch.setenv("CC", "no-such-compiler")
    with pytest.raises(CompilerUnavailable, match="no-such-compiler"):
        RefineProblem(allegro_problem.hand, dataclasses.replace(allegro_problem.config, jit=True))


def test_without_a_compiler_auto_stays_interpreted(allegro_problem, monkeypatch, tmp_path, caplog):
    """jit="auto" (the default) never fails for want of a compiler: it warns and evaluates the
    functions interpreted, with the same iterates."""
    monkeypatch.setenv("OPTIGRASP_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-compiler")
    monkeypatch.setenv("OPTIGRASP_JIT", "1")
    with caplog.at_level("WARNING", logger="optigrasp.solvers.problem"):
        pr = RefineProblem(allegro_problem.hand, dataclasses.replace(allegro_problem.config, jit="auto"))
    assert not pr.compiled
    assert "no-such-compiler" in caplog.text
    assert not list(tmp_path.rglob("*.so"))


def test_without_a_writable_cache_auto_stays_interpreted(allegro_problem, monkeypatch, tmp_path, caplog):
    blocked = tmp_path / "not-a-directory"
    blocked.write_text("")
    monkeypatch.setenv("OPTIGRASP_CACHE_DIR", str(blocked))  # the library could not be kept
    monkeypatch.setenv("OPTIGRASP_JIT", "1")
    with caplog.at_level("WARNING", logger="optigrasp.solvers.problem"):
        pr = RefineProblem(allegro_problem.hand, dataclasses.replace(allegro_problem.config, jit="auto"))
    assert not pr.compiled
    assert "interpreted" in caplog.text


def test_bad_config():
    with pytest.raises(InvalidConfig):
        RefineConfig(epsilon_m=0.0005, solver_margin_m=0.001)
    with pytest.raises(InvalidConfig, match="touch_links"):
        RefineConfig(touch_links="palm")
    with pytest.raises(InvalidConfig, match="ipopt_first_max_iter"):
        RefineConfig(ipopt_first_max_iter=-1)
    with pytest.raises(InvalidConfig, match="squeeze"):
        RefineConfig(squeeze="tight")
    with pytest.raises(InvalidConfig, match="squeeze_force_n"):
        RefineConfig(squeeze_force_n=0.0)
    with pytest.raises(InvalidConfig, match="grasp_clearance_m"):
        RefineConfig(grasp_clearance_m=-0.001)
    with pytest.raises(InvalidConfig, match="squeeze_search_steps"):
        RefineConfig(squeeze_search_steps=0)
    with pytest.raises(InvalidConfig, match="pregrasp_path_checks"):
        RefineConfig(pregrasp_path_checks=-1)
    with pytest.raises(InvalidConfig, match="retreat_tries"):
        RefineConfig(retreat_tries=((0.1, -0.01),))
    with pytest.raises(InvalidConfig, match="retreat_tries"):
        RefineConfig(retreat_tries=((0.1,),))
    assert RefineConfig(retreat_tries=[]).retreat_tries == ()  # empty: no retreat
    with pytest.raises(InvalidConfig, match="jit"):
        RefineConfig(jit="yes")
    with pytest.raises(InvalidConfig, match="jit"):
        RefineConfig(jit=1)
    with pytest.raises(InvalidConfig, match="ipopt_warm_start"):
        RefineConfig(ipopt_warm_start=1)
    with pytest.raises(InvalidConfig, match="repair_max_outer_recovery"):
        RefineConfig(repair_max_outer_recovery=0)
    with pytest.raises(InvalidConfig, match="ipopt_acceptable_iter"):
        RefineConfig(ipopt_acceptable_iter=-1)
    with pytest.raises(InvalidConfig, match="ipopt_obj_scaling"):
        RefineConfig(ipopt_obj_scaling=0.0)


def test_config_from_its_dict_form():
    cfg = RefineConfig(max_outer=3, pregrasp_tries=((0.1, 0.01),), ipopt_extra=(("max_soc", 0),))
    assert RefineConfig.from_dict(json_roundtrip(cfg.to_dict())) == cfg
    assert RefineConfig.from_dict({}) == RefineConfig()
    with pytest.raises(InvalidConfig, match="unknown RefineConfig field.*lambda_foo"):
        RefineConfig.from_dict({"lambda_foo": 1.0})
    with pytest.raises(InvalidConfig, match="bad RefineConfig value"):
        RefineConfig.from_dict({"epsilon_m": "small"})
    with pytest.raises(InvalidConfig, match="mapping"):
        RefineConfig.from_dict([("epsilon_m", 0.001)])
    with pytest.raises(InvalidConfig, match="solver_margin_m"):
        RefineConfig.from_dict({"self_epsilon_m": 0.0})  # the solver's margin must fit inside it


def test_a_hand_takes_the_general_defaults_with_its_measured_departures():
    """RefineConfig.for_hand: the general defaults, with HAND_DEFAULTS' fields for the hand and
    the given fields over both."""
    from optigrasp.solvers.config import HAND_DEFAULTS

    assert RefineConfig.for_hand("allegro") == RefineConfig()
    assert RefineConfig.for_hand("shadow") == dataclasses.replace(RefineConfig(), lambda_opposition=30.0, retry_oppositions=())
    leap = RefineConfig.for_hand(load_hand("leap"))
    assert leap == dataclasses.replace(RefineConfig(), **HAND_DEFAULTS["leap"]) != RefineConfig()
    assert RefineConfig.for_hand("leap", {"max_outer": 3}) == dataclasses.replace(leap, max_outer=3)
    assert RefineConfig.for_hand("leap", {"repair_max_outer": 1}).repair_max_outer == 1  # the given fields win
    with pytest.raises(InvalidConfig, match="unknown RefineConfig field.*lambda_foo"):
        RefineConfig.for_hand("leap", {"lambda_foo": 1.0})


def test_a_refinement_without_config_runs_the_hand_defaults():
    """refine(hand, obj, grasps) with no config: the hand's defaults, as its result and the
    refined grasps' metadata record; Refiner(hand, obj, problem=...) with no config: the
    problem's."""
    import pathlib

    from optigrasp.dataset import GraspDataset
    from optigrasp.objects import load_object

    ds = GraspDataset(pathlib.Path(__file__).resolve().parents[1] / "assets" / "datasets" / "leap")
    hand = load_hand(ds.hand)
    name = ds.objects[0]
    grasps = ds.load_shard(name, ds.shard_indices(name)[0]).grasps.subset(slice(0, 1))
    obj = load_object(name)
    res = refine(hand, obj, grasps)
    assert res.config == RefineConfig.for_hand("leap")
    assert RefineConfig.from_dict(res.grasps.meta["refinement"]["config"]) == res.config
    # a Refiner given a problem and no config runs the problem's config
    problem = RefineProblem(hand, RefineConfig.for_hand("leap", {"max_outer": 3}))
    assert Refiner(hand, obj, problem=problem).config is problem.config


def test_configurations_that_differ_only_at_run_time_share_one_problem(box):
    """The fields of RUNTIME_FIELDS are read by the Refiner alone (never by the problem or its
    linearization, checked in their sources), so Refiners that differ only in them share the
    cached problem; so do those that differ in PARAMETER_FIELDS (the opposition weight, a
    parameter of the problem); any other field gets a problem of its own."""
    import inspect
    import re

    from optigrasp.solvers import linearize, problem, refine as refine_module

    names = {f.name for f in dataclasses.fields(RefineConfig)}
    assert set(refine_module.RUNTIME_FIELDS) <= names
    source = inspect.getsource(problem) + inspect.getsource(linearize)
    read = {n for n in names if re.search(rf"\b(cfg|config)\.{n}\b", source)}
    assert not read & set(refine_module.RUNTIME_FIELDS)
    assert names - read == set(refine_module.RUNTIME_FIELDS)  # a new field is sorted in one way or the other
    hand = load_hand("allegro")
    base = RefineConfig.for_hand(hand)
    other = dataclasses.replace(base, repair_residual=0.0, squeeze_force_n=8.0, max_outer=base.max_outer + 1)
    a, b = Refiner(hand, box, base), Refiner(hand, box, other)
    assert a.problem is b.problem and b.config is other
    # the opposition weight is the problem's parameter (never read by the problem itself): the
    # retries and another weight share it too, each with its own linearizer
    assert not re.search(r"\b(cfg|config)\.(" + "|".join(refine_module.PARAMETER_FIELDS) + r")\b", inspect.getsource(problem))
    stronger = Refiner(hand, box, dataclasses.replace(base, lambda_opposition=30.0))
    assert stronger.problem is a.problem and stronger.linearizer.opposition == 30.0 and a.linearizer.opposition == base.lambda_opposition
    assert a._retry and all(lin.problem is a.problem and lin.opposition == w for w, lin in a._retry.items())
    assert Refiner(hand, box, dataclasses.replace(base, grasp_clearance_m=0.0015)).problem is not a.problem


def json_roundtrip(d):
    import json

    return json.loads(json.dumps(d))


def test_a_grasp_that_touches_nothing_is_not_ok(allegro_problem):
    """Refined 60 m from the object, the hand is free of it but holds nothing: status no_contact."""
    g = GraspSet.load(JUDGE_CASES / "allegro_cyl.npz")
    obj = ObjectGeometry.from_mesh(JUDGE_CASES / "cyl6x12.obj")
    ref = Refiner(allegro_problem.hand, obj, problem=allegro_problem)
    far = ref.refine_one(g.wrist_pos[2] + [60.0, 0, 0], g.wrist_quat[2], g.joints[2])
    assert far["status"] == "no_contact" and far["after"].penetration == 0.0
    near = ref.refine_one(g.wrist_pos[2], g.wrist_quat[2], g.joints[2])
    assert near["status"] == "ok"


_INTERRUPT_SCRIPT = r"""
import os, signal, sys, threading
import numpy as np
from optigrasp import GraspSet, load_hand
from optigrasp.geometry import ObjectGeometry
from optigrasp.solvers.refine import Refiner
cases = sys.argv[1]
g = GraspSet.load(cases + "/allegro_cyl.npz")
g = GraspSet.concatenate([g] * 20)
ref = Refiner(load_hand("allegro"), ObjectGeometry.from_mesh(cases + "/cyl6x12.obj"))
ref.refine_one(g.wrist_pos[0], g.wrist_quat[0], g.joints[0])  # warm: the next grasps take ~0.1 s each
threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
try:
    ref(g)
except KeyboardInterrupt:
    print("interrupted")
    sys.exit(130)
print("finished all", len(g))
"""


def test_ctrl_c_stops_a_one_worker_refinement():
    """SIGINT during IPOPT: CasADi would swallow it; the refinement stops within one grasp."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _INTERRUPT_SCRIPT, str(JUDGE_CASES)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 130, (r.stdout, r.stderr[-2000:])
    assert r.stdout.strip() == "interrupted"


def test_the_contact_energy_counts_distance_above_the_configured_threshold(allegro_problem, linearized):
    """The hinge's bend sits at config.contact_threshold_m (2 cm): slacks of max(0, d − 2 cm)
    meet the contact-energy rows exactly, and 1 mm less slack on a point farther than 2 cm
    violates its row by 1 mm."""
    pr = allegro_problem
    assert pr.config.contact_threshold_m == 0.02
    _, _, p, x = linearized
    d = np.array(pr.terms["contact_distance"](x, p)).ravel()
    n, nc = pr.n_joints, pr.n_contacts
    x = x.copy()
    x[6 + n : 6 + n + nc] = np.maximum(0.0, d - 0.02)
    rows = pr.rows["contact_energy"]
    g = np.array(pr.terms["constraints"](x, p)).ravel()[rows]
    short = np.maximum(0.0, pr.lbg[rows] - g)
    assert short.max() < 1e-12
    far = int(np.argmax(d))
    assert d[far] > 0.021
    x[6 + n + far] -= 0.001
    g = np.array(pr.terms["constraints"](x, p)).ravel()[rows]
    assert np.max(pr.lbg[rows] - g) == pytest.approx(0.001, abs=1e-9)


def test_work_is_split_so_that_every_worker_gets_some():
    from optigrasp.checks import work_chunks

    assert work_chunks(4, 2) == [[0, 1], [2, 3]]
    assert work_chunks(9, 2) == [[0, 1, 2, 3], [4, 5, 6, 7], [8]]
    assert work_chunks(3, 1) == [[0, 1, 2]]
    assert work_chunks(1, 2) == [[0]]
