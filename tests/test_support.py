"""The support plane: a table under the object that the hand must stay above."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import optigrasp
from optigrasp.errors import InvalidConfig
from optigrasp.rotations import quat_to_matrix, random_quat
from optigrasp.support import SupportPlane
from tests.test_planner import run


def rigid(rng):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = quat_to_matrix(random_quat(rng)), rng.uniform(-0.3, 0.3, 3)
    return T


@pytest.fixture(scope="module")
def box():
    from optigrasp.objects import load_object, object_path

    mesh = trimesh.load(object_path("box_v00"), force="mesh")
    return mesh, load_object("box_v00")


def table_under(mesh) -> SupportPlane:
    """The plane under the box's lowest face (its frame's −z side), normal up."""
    return SupportPlane(np.array([0.0, 0.0, 1.0]), float(mesh.bounds[0, 2]))


def test_a_plane_from_coefficients_is_normalized_and_bad_ones_are_refused():
    plane = SupportPlane.from_coefficients((0.0, 0.0, 2.0, -0.2))  # 2 z − 0.2 = 0: z = 0.1
    assert np.allclose(plane.normal, [0, 0, 1]) and plane.offset == pytest.approx(0.1)
    assert plane.signed_distance([[1.0, 2.0, 0.15], [0.0, 0.0, 0.05]]) == pytest.approx([0.05, -0.05])
    assert np.allclose(plane.coefficients, [0, 0, 1, -0.1])
    for bad, match in (((0, 0, 1), "four"), ((0, 0, 0, 1), "must not be zero"), ((0, np.nan, 1, 0), "finite"), ("up", "a x")):
        with pytest.raises(InvalidConfig, match=match):
            SupportPlane.from_coefficients(bad)
    with pytest.raises(InvalidConfig, match="unit length"):
        SupportPlane(np.array([0.0, 0.0, 2.0]), 0.0)


def test_a_moved_plane_keeps_the_heights_of_moved_points(rng):
    plane = SupportPlane.from_coefficients(rng.normal(size=4))
    points = rng.normal(size=(50, 3)) * 0.1
    T = rigid(rng)
    moved = points @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(plane.transformed(T).signed_distance(moved), plane.signed_distance(points), atol=1e-12)
    assert np.allclose(plane.scaled(2.0).signed_distance(2 * points), 2 * plane.signed_distance(points), atol=1e-12)


def test_the_hand_geoms_heights_above_the_plane_are_exact(allegro, rng):
    # the lowest point of a box, a capsule, a sphere or a convex mesh is one of its key points
    # (grown by the radius): coal's half-space distance must give the same height
    plane = SupportPlane.from_coefficients(np.append(rng.normal(size=3), 0.0))
    for _ in range(3):
        t, q = rng.uniform(-0.05, 0.05, 3), random_quat(rng)
        joints = rng.uniform(allegro.joint_lower, allegro.joint_upper)
        poses = allegro.geom_poses(t, q, joints)
        for geom, T in zip(allegro.geoms, poses):
            if geom.kind not in ("box", "capsule", "sphere", "mesh"):
                continue
            keys = geom.key_points @ T[:3, :3].T + T[:3, 3]
            expected = float(np.min(plane.signed_distance(keys))) - geom.radius
            assert plane.geom_distance(geom, T)[0] == pytest.approx(expected, abs=1e-7), geom.name
        assert plane.clearance(allegro, t, q, joints) == pytest.approx(plane.geom_distances(allegro.geoms, poses).min())


def test_the_exact_check_counts_the_hand_below_the_plane_as_penetration(allegro, box):
    from optigrasp.solvers.linearize import Linearizer
    from optigrasp.solvers.refine import _problem
    from optigrasp.solvers.config import RefineConfig

    mesh, obj = box
    problem = _problem(allegro, RefineConfig.for_hand(allegro))
    # the wrist 30 cm from the box: nothing touches the box, so only the plane can be in the hand
    t, q, joints = np.array([0.0, 0.0, 0.3]), np.array([1.0, 0.0, 0.0, 0.0]), allegro.open_posture.copy()
    low = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0).clearance(allegro, t, q, joints)  # the height of the hand's lowest point
    for height in (low - 0.01, low + 0.005):  # a table 1 cm below the hand's lowest point, then 5 mm above it
        lin = Linearizer(problem, obj.with_support(SupportPlane(np.array([0.0, 0.0, 1.0]), height)))
        check = lin.exact_check(t, q, joints)
        assert check.penetration == pytest.approx(max(0.0, height - low), abs=1e-7)
        assert lin.min_distance(t, q, joints, cutoff=0.05) == pytest.approx(low - height, abs=1e-7)
        assert lin.min_distance(t, q, joints, cutoff=0.05, support=False) == np.inf  # the box alone is far
    assert Linearizer(problem, obj).exact_check(t, q, joints).penetration == 0.0


def test_a_plane_moves_and_scales_with_its_geometry(box, rng):
    _, obj = box
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), -0.03)
    on = obj.with_support(plane)
    assert obj.support is None and on.support is plane and on.pieces is obj.pieces
    T = rigid(rng)
    moved = on.transformed(T)
    p = rng.normal(size=(5, 3)) * 0.05
    assert np.allclose(moved.support.signed_distance(p @ T[:3, :3].T + T[:3, 3]), plane.signed_distance(p))
    assert on.scaled(2.0).support.offset == pytest.approx(-0.06)
    with pytest.raises(InvalidConfig, match="SupportPlane"):
        obj.with_support((0, 0, 1, 0))


def test_refinement_keeps_the_grasp_its_squeeze_and_its_pregrasp_above_the_plane(allegro, box):
    from optigrasp.prior.sampler import shipped_prior
    from optigrasp.solvers.refine import refine

    mesh, obj = box
    plane = table_under(mesh)
    cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=0)[0])
    raw = shipped_prior(allegro).sample(cloud, 24, seed=0)
    blind = refine(allegro, obj, raw)
    told = refine(allegro, obj.with_support(plane), raw)
    ok = told.status == "ok"
    assert ok.sum() >= 6
    clear = plane.motion_clearance(allegro, told.grasps.subset(np.flatnonzero(ok)))
    assert clear.min() >= -told.config.epsilon_m - 1e-6  # the NLP's tolerance, as for the object
    assert told.penetration[ok].max() <= told.config.epsilon_m
    # the same samples refined without the plane mostly reach below it
    assert np.mean(plane.motion_clearance(allegro, blind.grasps) < -0.005) > 0.5


def test_a_grasp_whose_approach_reaches_below_the_plane_is_not_ok(allegro):
    """``refine()`` on its own (not only the planner) calls a grasp ``ok`` only when the motion
    the judge plays — pregrasp, the way to the grasp, the squeeze — stays within ``epsilon_m``
    of the plane and the object: a blob on a table where one sample's only pregrasps sweep below
    it (measured: without the rule one of the 8 samples was ``ok`` with its approach 1.8 mm below)."""
    from optigrasp.objects import load_object, object_path
    from optigrasp.planner import SUPPORT_LIFT_CLEARANCE_M
    from optigrasp.prior.sampler import shipped_prior
    from optigrasp.solvers.refine import refine

    mesh = trimesh.load(object_path("blob_508"), force="mesh")
    poses, _ = mesh.compute_stable_poses()
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0).transformed(np.linalg.inv(poses[0]))
    cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=2)[0])
    raw = shipped_prior(allegro).sample(cloud, 8, seed=0)
    raw = plane.lifted(raw, plane.grasp_clearances(allegro, raw), SUPPORT_LIFT_CLEARANCE_M)
    res = refine(allegro, load_object("blob_508").with_support(plane), raw)
    ok = res.status == "ok"
    assert ok.sum() >= 4
    eps = res.config.epsilon_m
    assert plane.motion_clearance(allegro, res.grasps.subset(np.flatnonzero(ok))).min() >= -eps - 1e-6
    assert res.pregrasp_penetration[ok].max() <= eps


def test_the_shipped_table_aware_prior_draws_its_samples_above_the_table(allegro):
    """Bundled validation objects in their most probable stable pose, in a random frame: the
    prior told of the table keeps many times more of its samples above it than the plain one."""
    from optigrasp.objects import object_path, resolve_object_names
    from optigrasp.prior.sampler import shipped_prior, shipped_support_prior

    told, plain = shipped_support_prior(allegro), shipped_prior(allegro)
    assert told is not None and told.reads_support and not plain.reads_support
    rng = np.random.default_rng(0)
    near = {"told": [], "plain": []}
    for name in resolve_object_names("validation")[::16]:
        mesh = trimesh.load(object_path(name), force="mesh")
        poses, probability = mesh.compute_stable_poses()
        table = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0).transformed(np.linalg.inv(poses[np.argmax(probability)]))
        T = rigid(rng)
        cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=0)[0]) @ T[:3, :3].T + T[:3, 3]
        plane = table.transformed(T)
        for key, g in (("told", told.sample(cloud, 32, seed=0, support_plane=plane)), ("plain", plain.sample(cloud, 32, seed=0))):
            near[key].extend(plane.grasp_clearances(allegro, g) >= -0.01)
    # measured: 58.8 % against 6.9 % of the 160 samples within 1 cm (none on the flat blob_533 lying on its face)
    assert np.mean(near["told"]) >= 0.4 and np.mean(near["told"]) >= 3 * np.mean(near["plain"])


def test_the_planner_draws_from_the_table_aware_prior_when_asked(box):
    """``PlanConfig(support_prior=True)`` draws the candidates with the plane (``meta`` says so);
    the default draws from the plain prior and screens; a plain checkpoint given as the
    table-aware one is refused."""
    from optigrasp import PlanConfig
    from optigrasp.prior.checkpoint import shipped_checkpoint

    mesh, _ = box
    plane = table_under(mesh)
    cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=1)[0])
    plain = optigrasp.plan_grasp(cloud, num_grasps=1, refine="none", verify=None, seed=0, support_plane=plane)
    told = optigrasp.plan_grasp(cloud, num_grasps=1, refine="none", verify=None, seed=0, support_plane=plane,
                                config=PlanConfig(support_prior=True))
    assert told.meta["support_prior"] and not plain.meta["support_prior"]
    with pytest.raises(InvalidConfig, match="trained without a support plane"):
        optigrasp.plan_grasp(cloud, num_grasps=1, refine="none", verify=None, support_plane=plane,
                             config=PlanConfig(support_prior=True, support_prior_checkpoint=str(shipped_checkpoint("cvae", "allegro"))))
    with pytest.raises(InvalidConfig, match="support_prior"):
        PlanConfig(support_prior="yes")


@pytest.mark.slow
def test_plan_grasp_on_a_table_keeps_every_grasp_above_it(allegro, box, rng):
    mesh, obj = box
    plane = table_under(mesh)
    T = rigid(rng)  # the cloud and its table in another frame
    cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=1)[0]) @ T[:3, :3].T + T[:3, 3]
    told = plane.transformed(T)
    grasps = optigrasp.plan_grasp(cloud, num_grasps=3, seed=0, support_plane=told.coefficients)
    assert (grasps.status == "verified").sum() >= 2
    assert told.motion_clearance(allegro, grasps).min() >= -0.001 - 1e-6
    assert np.allclose(grasps.meta["support_plane"], told.coefficients)
    verdict = optigrasp.judge(allegro, obj, grasps.transformed(np.linalg.inv(T)).subset(grasps.status == "verified"))
    assert verdict.success.mean() >= 0.5


def test_a_completed_view_does_not_reach_below_its_table(box):
    from optigrasp.planner import planning_cloud
    from optigrasp.views import partial_view

    mesh, _ = box
    table = table_under(mesh)
    view = partial_view(mesh, seed=3, direction=[0.3, 0.2, 1.0])  # from above the table
    told = table.transformed(np.linalg.inv(view.cloud_to_object))
    free = planning_cloud(view.points, seed=0)
    made = planning_cloud(view.points, seed=0, support_plane=told.coefficients)
    assert made.view["completed"]
    assert told.signed_distance(made.guessed).min() >= 0 and told.signed_distance(made.planned_on).min() >= 0
    assert made.geometry.support is not None and free.geometry.support is None
    assert len(made.guessed) < len(free.guessed)  # the guess at the hidden side went through the table


def test_a_plane_the_cloud_lies_below_is_refused(box):
    mesh, _ = box
    cloud = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=1)[0])
    flipped = SupportPlane(np.array([0.0, 0.0, -1.0]), -float(mesh.bounds[0, 2]))  # the normal into the table
    with pytest.raises(InvalidConfig, match="toward the object"):
        optigrasp.plan_grasp(cloud, support_plane=flipped, verify=None)
    with pytest.raises(InvalidConfig, match="four"):
        optigrasp.plan_grasp(cloud, support_plane=(0, 0, 1), verify=None)


def test_the_plan_command_takes_a_support_plane(tmp_path, box):
    mesh, _ = box
    path = tmp_path / "box.npy"
    np.save(path, np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=1)[0]))
    for args, says in ((["--support-plane", "0,0,1"], "A,B,C,D"), (["--support-plane", f"0,0,-1,{mesh.bounds[0, 2]}"], "toward the object")):
        r = run("plan", str(path), *args, "--no-verify", "--num", "1")
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("optigrasp: error: ") and says in lines[0], r.stderr


def test_a_view_is_taken_from_the_direction_asked_for(box):
    from optigrasp.views import partial_view

    mesh, _ = box
    direction = np.array([0.0, 0.6, 0.8])
    view = partial_view(mesh, seed=0, direction=direction)
    camera = view.camera_pose[:3, 3] - mesh.bounds.mean(axis=0)
    assert np.allclose(camera / np.linalg.norm(camera), direction, atol=1e-9)
    with pytest.raises(InvalidConfig, match="non-zero"):
        partial_view(mesh, seed=0, direction=[0.0, 0.0, 0.0])
