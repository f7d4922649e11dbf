"""The learned refinement (DVGG's refinement network): losses, a training step, the refiner, its checkpoints and training."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import torch
import trimesh

from optigrasp import GraspSet
from optigrasp.cloud import principal_frame
from optigrasp.errors import InvalidCheckpoint, InvalidConfig
from optigrasp.geometry import ObjectGeometry
from optigrasp.prior.checkpoint import save_checkpoint
from optigrasp.prior.cvae import GraspCodec, HandPoints
from optigrasp.prior.refine_net import (KIND, LOSS_NAMES, LearnedRefiner, RefineNet, RefineNetConfig, candidate_features,
                                        refine_losses, total_loss)
from optigrasp.rotations import quat_to_matrix
from tests.fixtures import JUDGE_CASES, loss_before_and_after_a_step

CONFIG = RefineNetConfig(width=64, n_points=256)


def sphere_batch(hand, k=16, inward_m=0.01):
    """Grasp vectors of the reference sphere wraps moved ``inward_m`` towards the sphere (so the
    hand penetrates it), and the sphere's cloud and normals, all in the cloud's canonical frame."""
    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz")
    mesh = trimesh.load(JUDGE_CASES / "sphere6cm.obj", force="mesh")
    points, faces = trimesh.sample.sample_surface(mesh, CONFIG.n_points, seed=0)
    T = principal_frame(points)
    R, c = T[:3, :3], T[:3, 3]
    idx = np.arange(k) % len(g)
    t = (g.wrist_pos[idx] - c) @ R
    t = t - inward_m * t / np.linalg.norm(t, axis=1, keepdims=True)
    codec = GraspCodec(hand.joint_lower, hand.joint_upper)
    f = lambda a: torch.tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    grasp = codec.encode(f(t), f(R.T @ quat_to_matrix(g.wrist_quat[idx])), f(g.joints[idx]))
    cloud = f((points - c) @ R)[None].expand(k, -1, -1)
    normals = f(mesh.face_normals[faces] @ R)[None].expand(k, -1, -1)
    return codec, grasp, cloud, normals


def random_net(hand, seed=1, last_std=0.01):
    """A network whose last layer is not zero (so every loss has a gradient at the start)."""
    torch.manual_seed(seed)
    net = RefineNet(CONFIG, GraspCodec(hand.joint_lower, hand.joint_upper).size, len(hand.contact_candidates))
    torch.nn.init.normal_(net.mlp[-1].weight, std=last_std)
    return net


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_a_training_step_on_a_loss_lowers_it(allegro, name):
    codec, g_in, cloud, normals = sphere_batch(allegro)
    points = HandPoints(allegro)
    net = random_net(allegro)
    opt = torch.optim.SGD(net.parameters(), lr=1e-2)
    features = candidate_features(points, codec, g_in, cloud, normals)

    def loss():
        return refine_losses(points, codec, g_in, net(g_in, features), cloud, normals, CONFIG)[name]

    before, after = loss_before_and_after_a_step(loss, opt)
    assert before > 0
    assert after < before


def test_an_untrained_step_returns_its_input(allegro):
    codec, g_in, cloud, normals = sphere_batch(allegro)
    net = RefineNet(CONFIG, codec.size, len(allegro.contact_candidates))
    out = net(g_in, candidate_features(HandPoints(allegro), codec, g_in, cloud, normals))
    torch.testing.assert_close(out, g_in)


def test_the_learned_step_lowers_mean_penetration(allegro):
    """Trained for a few steps on hands pushed 2 cm into a sphere, one step halves their penetration."""
    codec, g_in, cloud, normals = sphere_batch(allegro, inward_m=0.02)
    points = HandPoints(allegro)
    net = random_net(allegro, last_std=0.0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    features = candidate_features(points, codec, g_in, cloud, normals)
    before = refine_losses(points, codec, g_in, g_in, cloud, normals, CONFIG)["penetration"].item()
    for _ in range(30):
        loss = total_loss(refine_losses(points, codec, g_in, net(g_in, features), cloud, normals, CONFIG), CONFIG)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = refine_losses(points, codec, g_in, net(g_in, features), cloud, normals, CONFIG)["penetration"].item()
    assert before > 2e-4 and after < 0.5 * before


@pytest.fixture(scope="module")
def tiny_refiner(tmp_path_factory):
    from optigrasp.hands import load_hand

    hand = load_hand("allegro")
    net = random_net(hand, last_std=0.002)
    path = tmp_path_factory.mktemp("refine") / f"{KIND}_allegro.pt"
    save_checkpoint(path, net.state_dict(), {"kind": KIND, "hand": hand.name, "joint_names": list(hand.joint_names), "config": CONFIG.to_dict()})
    return LearnedRefiner.load(hand, path), path


def sphere_grasps_and_geometry():
    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz")
    mesh = trimesh.load(JUDGE_CASES / "sphere6cm.obj", force="mesh")
    points, _ = trimesh.sample.sample_surface(mesh, 1500, seed=3)
    return g, np.asarray(points)


def test_the_refiner_keeps_the_frame_and_counts_its_steps(tiny_refiner, rng):
    from optigrasp.rotations import random_quat

    refiner, _ = tiny_refiner
    g, points = sphere_grasps_and_geometry()
    geometry = ObjectGeometry.from_cloud(points)
    one, two = refiner.refine(geometry, g, steps=1), refiner.refine(geometry, g, steps=2)
    assert len(one) == len(g) and set(one.status) == {"learned"} and one.meta["refine"] == "learned x1"
    assert np.abs(one.joints - g.joints).max() > 1e-6 and np.abs(two.joints - one.joints).max() > 1e-6
    assert np.all(one.joints >= refiner.hand.joint_lower - 1e-9) and np.all(one.joints <= refiner.hand.joint_upper + 1e-9)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(random_quat(rng))
    T[:3, 3] = [0.3, -0.2, 0.1]
    moved = refiner.refine(ObjectGeometry.from_cloud(points @ T[:3, :3].T + T[:3, 3]), g.transformed(T), steps=1)
    back = moved.transformed(np.linalg.inv(T))
    np.testing.assert_allclose(back.wrist_pos, one.wrist_pos, atol=2e-4)
    np.testing.assert_allclose(back.joints, one.joints, atol=2e-3)
    for steps in (0, 4, 1.5):
        with pytest.raises(InvalidConfig, match="steps"):
            refiner.refine(geometry, g, steps=steps)


def test_refinement_checkpoints_of_another_kind_hand_or_size_are_refused(tiny_refiner, tmp_path):
    from optigrasp.hands import load_hand

    refiner, path = tiny_refiner
    with pytest.raises(InvalidCheckpoint, match="joint order|made for hand"):
        LearnedRefiner.load(load_hand("leap"), path)
    side = json.loads(path.with_suffix(".json").read_text())
    other = tmp_path / "other.pt"
    other.write_bytes(path.read_bytes())
    other.with_suffix(".json").write_text(json.dumps({**side, "kind": "cvae"}))
    with pytest.raises(InvalidCheckpoint, match="not a 'refine' one"):
        LearnedRefiner.load(refiner.hand, other)
    other.with_suffix(".json").write_text(json.dumps({**side, "config": {**side["config"], "width": 32}}))
    with pytest.raises(InvalidCheckpoint, match="do not fit"):
        LearnedRefiner.load(refiner.hand, other)


def test_the_shipped_refinement_network_loads_and_is_small():
    from optigrasp import assets

    path = assets.path("checkpoints", f"{KIND}_allegro.pt")
    assert path.stat().st_size < 20e6
    refiner = LearnedRefiner.load("allegro")
    side = refiner.sidecar
    assert side["hand"] == "allegro" and side["command"].startswith("optigrasp train refine")
    assert torch.load(path, weights_only=True).keys() == refiner.model.state_dict().keys()


@pytest.mark.slow
def test_refine_training_resumes_where_it_stopped(tmp_path, allegro, monkeypatch):
    """A run killed during its second epoch and started again ends with the weights of a run that was never stopped."""
    from optigrasp.prior import refine_train as training

    dataset = pathlib.Path(__file__).resolve().parents[1] / "assets" / "datasets" / "allegro"
    train = training.RefineTrainConfig(epochs=2, steps_per_epoch=2, batch_size=8, val_samples=1, threads=1)
    evaluate, calls = training.evaluate, []

    def killed_in_epoch_two(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(training, "evaluate", killed_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        training.train_refine(allegro, dataset, tmp_path / "a", CONFIG, train, progress=False)
    assert len((tmp_path / "a" / "log.jsonl").read_text().splitlines()) == 1
    monkeypatch.setattr(training, "evaluate", evaluate)
    path = training.train_refine(allegro, dataset, tmp_path / "a", CONFIG, train, progress=False)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "trainset.npz").write_bytes((tmp_path / "a" / "trainset.npz").read_bytes())  # the same clouds, not built twice
    once = training.train_refine(allegro, dataset, tmp_path / "b", CONFIG, train, progress=False)
    a, b = torch.load(path, weights_only=True), torch.load(once, weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    side = json.loads(path.with_suffix(".json").read_text())
    assert side["kind"] == KIND and set(side["final_val_losses"]) == {"step0", "step1", "step2", "step3"}
    assert LearnedRefiner.load(allegro, path).config == CONFIG
    with pytest.raises(InvalidConfig, match="other settings"):
        training.train_refine(allegro, dataset, tmp_path / "a", RefineNetConfig(width=32, n_points=256), train, progress=False)
