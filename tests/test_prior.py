"""The learned grasp prior (CVAE): its frames, encoders, losses, training, checkpoints and sampling."""

from __future__ import annotations

import dataclasses
import json
import zipfile

import numpy as np
import pytest
import torch
import trimesh

from optigrasp import GraspSet
from optigrasp.cloud import principal_frame
from optigrasp.contacts import farthest_point_sampling
from optigrasp.errors import InvalidCheckpoint, InvalidConfig, InvalidPointCloud
from optigrasp.prior.checkpoint import load_checkpoint, save_checkpoint
from optigrasp.prior.cvae import LOSS_NAMES, CVAEConfig, GraspCodec, GraspCVAE, HandPoints, cvae_losses, grid_signed_distance, support_conditions
from optigrasp.prior.data import TrainingSet, augment, build_sdf_grids
from optigrasp.prior.sampler import KIND, GraspPrior
from optigrasp.prior.train import batch_tensors
from optigrasp.rotations import quat_to_matrix, random_quat
from tests.fixtures import JUDGE_CASES, loss_before_and_after_a_step


def blob_cloud(n=1500, seed=0):
    """Surface samples of an asymmetric object (a stretched, sheared box with a knob)."""
    box = trimesh.creation.box([0.09, 0.06, 0.04])
    knob = trimesh.creation.icosphere(radius=0.02).apply_translation([0.04, 0.02, 0.015])
    mesh = trimesh.util.concatenate([box, knob])
    mesh.apply_transform(np.array([[1, 0.2, 0, 0], [0, 1, 0.1, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    points, faces = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points), np.asarray(mesh.face_normals[faces])


def random_rigid(rng):
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(random_quat(rng))
    T[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return T


@pytest.fixture(scope="module")
def tiny_prior(tmp_path_factory):
    """A prior of random weights, saved and loaded as a checkpoint (the shipped one is not needed)."""
    from optigrasp.hands import load_hand

    hand = load_hand("allegro")
    torch.manual_seed(0)
    config = CVAEConfig(width=64, object_features=64, n_points=256, n_basis=128)
    model = GraspCVAE(config, GraspCodec(hand.joint_lower, hand.joint_upper).size)
    path = tmp_path_factory.mktemp("ckpt") / f"{KIND}_allegro.pt"
    save_checkpoint(path, model.state_dict(), {"kind": KIND, "hand": hand.name, "joint_names": list(hand.joint_names), "config": config.to_dict()})
    return GraspPrior.load(hand, path)


def test_hand_points_equal_the_foundation_kinematics(allegro, rng):
    """The torch hand layer of the losses gives the numpy kinematics' contact points (≤ 1e-6 m)."""
    points = HandPoints(allegro)
    for _ in range(3):
        t, q = rng.uniform(-0.2, 0.2, 3), random_quat(rng)
        th = rng.uniform(allegro.joint_lower, allegro.joint_upper)
        got = points(*(torch.tensor(x[None], dtype=torch.float64) for x in (t, quat_to_matrix(q), th)))[0].numpy()
        np.testing.assert_allclose(got[: points.n_contact], allegro.contact_points(t, q, th), atol=1e-6)
        poses = allegro.geom_poses(t, q, th)
        want = np.concatenate([g.key_points @ T[:3, :3].T + T[:3, 3] for g, T in zip(allegro.geoms, poses)])
        np.testing.assert_allclose(got[points.n_contact:], want, atol=1e-6)


def test_the_canonical_frame_moves_with_the_cloud(rng):
    p, _ = blob_cloud()
    T = principal_frame(p)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0
    for _ in range(3):
        M = random_rigid(rng)
        moved = p @ M[:3, :3].T + M[:3, 3]
        np.testing.assert_allclose(principal_frame(moved), M @ T, atol=1e-9)
        np.testing.assert_array_equal(np.sort(farthest_point_sampling(moved, 200)), np.sort(farthest_point_sampling(p, 200)))


@pytest.mark.parametrize("encoder", ["bps", "pointnet"])
def test_the_object_encoder_ignores_the_order_of_the_points(encoder, rng):
    torch.manual_seed(0)
    model = GraspCVAE(CVAEConfig(encoder=encoder, width=32, object_features=32, n_basis=64), 25)
    p = torch.tensor(blob_cloud(300)[0], dtype=torch.float32)[None]
    a = model.object_encoder(p)
    b = model.object_encoder(p[:, torch.tensor(rng.permutation(300))])
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def tiny_set(hand, rng, k=24):
    """A TrainingSet of sphere wraps (the DexGraspBench reference grasps) in canonical frames."""
    g = GraspSet.load(JUDGE_CASES / "allegro_sphere.npz")
    mesh = trimesh.load(JUDGE_CASES / "sphere6cm.obj", force="mesh")
    points, faces = trimesh.sample.sample_surface(mesh, 512, seed=0)
    T = principal_frame(points)
    R, c = T[:3, :3], T[:3, 3]
    idx = np.arange(k) % len(g)
    return TrainingSet(
        np.array(["sphere"]), ((points - c) @ R)[None].astype(np.float32), (mesh.face_normals[faces] @ R)[None].astype(np.float32),
        np.zeros(k, dtype=int), (g.wrist_pos[idx] - c) @ R, R.T @ quat_to_matrix(g.wrist_quat[idx]), g.joints[idx],
    )


def planes_under(cloud: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """(B, 5) support conditions: a random unit normal per cloud, the plane touching it from below."""
    from optigrasp.prior.cvae import TRANSLATION_SCALE

    n = torch.randn(cloud.shape[0], 3, generator=g)
    n = n / n.norm(dim=1, keepdim=True)
    d = torch.einsum("bi,bni->bn", n, cloud).min(dim=1).values
    return torch.cat([torch.ones(len(n), 1), n, d[:, None] / TRANSLATION_SCALE], dim=1)


@pytest.mark.parametrize("name", LOSS_NAMES)
def test_a_training_step_on_a_loss_lowers_it(allegro, rng, name):
    ts = tiny_set(allegro, rng)
    codec = GraspCodec(allegro.joint_lower, allegro.joint_upper)
    points = HandPoints(allegro)
    torch.manual_seed(1)
    config = CVAEConfig(width=64, object_features=64, n_points=256, n_basis=128, support=name == "sample_support")
    model = GraspCVAE(config, codec.size)
    cloud, normals, grasp = batch_tensors(ts, np.arange(len(ts)), codec, 256, np.random.default_rng(0), 0.2)
    noise = torch.randn(len(ts), config.latent, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)

    prior_noise = torch.randn(len(ts), config.latent, generator=torch.Generator().manual_seed(1))
    cond = None
    if config.support:  # planes touching the sphere from below along random directions (its wraps clear none)
        cond = planes_under(cloud, torch.Generator().manual_seed(2))

    def loss():
        pred, mu, logvar, sampled = model(cloud, grasp, noise, prior_noise, cond)
        return cvae_losses(points, codec, pred, grasp, mu, logvar, cloud, normals, sampled, condition=cond)[name]

    before, after = loss_before_and_after_a_step(loss, opt)
    if name in ("penetration", "sample_penetration") and before == 0:
        pytest.skip("no hand point inside the object at these weights")
    assert after < before


def test_signed_distance_grids_read_a_spheres_distance(allegro, rng):
    """The grid of the 6 cm sphere's cloud gives |p| - r (3 cm) to within its spacing, negative inside."""
    ts = tiny_set(allegro, rng, k=2)
    sdf = build_sdf_grids(ts, resolution=40)
    assert sdf.values.shape == (1, 40, 40, 40) and np.all(sdf.lo < ts.clouds.min(1)) and np.all(sdf.hi > ts.clouds.max(1))
    q = rng.uniform(sdf.lo[0] + 0.005, sdf.hi[0] - 0.005, size=(1, 400, 3))
    f = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    got = grid_signed_distance(f(sdf.values), f(sdf.lo), f(sdf.hi), f(q))[0].numpy()
    centre = ts.clouds[0].mean(0)
    truth = np.linalg.norm(q[0] - centre, axis=1) - 0.03
    spacing = float((sdf.hi - sdf.lo).max() / 39)
    assert np.abs(got - truth).max() < spacing
    assert np.all(np.sign(got[np.abs(truth) > spacing]) == np.sign(truth[np.abs(truth) > spacing]))
    far = grid_signed_distance(f(sdf.values), f(sdf.lo), f(sdf.hi), f(np.full((1, 1, 3), 1.0)))
    assert float(far) > 0  # beyond the grid: its border, outside the object


@pytest.mark.parametrize("name", ["sample_penetration", "sample_contact"])
def test_a_training_step_lowers_the_sample_terms_on_the_grids(allegro, rng, name):
    """The terms on prior samples, read from the signed distance grids, under rotated batches."""
    from optigrasp.prior.train import sdf_lookup

    ts = tiny_set(allegro, rng)
    sdf = build_sdf_grids(ts, resolution=32)
    codec = GraspCodec(allegro.joint_lower, allegro.joint_upper)
    points = HandPoints(allegro)
    torch.manual_seed(1)
    config = CVAEConfig(width=64, object_features=64, n_points=256, n_basis=128)
    model = GraspCVAE(config, codec.size)
    cloud, normals, grasp, obj, A = batch_tensors(ts, np.arange(len(ts)), codec, 256, np.random.default_rng(0), 0.2, with_frames=True)
    g = torch.Generator().manual_seed(0)
    noise, prior_noise = torch.randn(len(ts), config.latent, generator=g), torch.randn(len(ts), config.latent, generator=g)
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)

    def loss():
        pred, mu, logvar, sampled = model(cloud, grasp, noise, prior_noise)
        return cvae_losses(points, codec, pred, grasp, mu, logvar, cloud, normals, sampled, sdf_lookup(sdf, obj, A))[name]

    before, after = loss_before_and_after_a_step(loss, opt)
    assert before > 0
    assert after < before
    # the lookup undoes each grasp's rotation: the true grasps' contact candidates lie on the sphere
    t, R, _, th = codec.decode(grasp)
    touching = sdf_lookup(sdf, obj, A)(points(t, R, th))[:, : points.n_contact].abs().min(dim=1).values
    assert float(touching.max()) < 0.004


def test_the_grasp_vector_can_hold_the_contacts_centre_instead_of_the_wrist(allegro, rng):
    """``origin="contacts"``: the vector's translation is that of the contact candidates' centre
    (fixed in the wrist frame): the wrist comes back exactly, and on the sphere's wraps the point
    lies nearer the object than the wrist does."""
    from optigrasp.prior.cvae import grasp_codec

    ts = tiny_set(allegro, rng, k=8)
    wrist, contacts = grasp_codec(allegro, "wrist"), grasp_codec(allegro, "contacts")
    f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    t, R, th = f(ts.wrist_pos), f(ts.wrist_rot), f(ts.joints)
    g_w, g_c = wrist.encode(t, R, th), contacts.encode(t, R, th)
    torch.testing.assert_close(g_w[:, 3:], g_c[:, 3:])  # rotation and joints as before
    back = contacts.decode(g_c)
    torch.testing.assert_close(back[0], t, atol=1e-6, rtol=0)
    torch.testing.assert_close(back[1], R, atol=1e-6, rtol=0)
    assert float(g_c[:, :3].norm(dim=1).mean()) < float(g_w[:, :3].norm(dim=1).mean())
    with pytest.raises(InvalidConfig, match="origin"):
        CVAEConfig(origin="palm")


def test_augmentation_rotates_cloud_and_grasp_together(allegro, rng):
    """The hand's contact points keep their distances to the cloud under the augmentation."""
    ts = tiny_set(allegro, rng, k=4)
    codec = GraspCodec(allegro.joint_lower, allegro.joint_upper)
    points = HandPoints(allegro)
    plain = batch_tensors(ts, np.arange(4), codec, 512, np.random.default_rng(3), -1.0)
    rotated = batch_tensors(ts, np.arange(4), codec, 512, np.random.default_rng(3), 0.25)
    d = []
    for cloud, _, grasp in (plain, rotated):
        t, R, _, th = codec.decode(grasp)
        H = points(t, R, th)[:, : points.n_contact]
        d.append(torch.cdist(H, cloud).min(dim=2).values)
    torch.testing.assert_close(d[0], d[1], atol=1e-5, rtol=0)
    R = augment(np.random.default_rng(0), 50)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_sampling_is_deterministic_for_a_seed(tiny_prior):
    p, _ = blob_cloud()
    a = tiny_prior.sample(p, 16, seed=3)
    b = tiny_prior.sample(p, 16, seed=3)
    c = tiny_prior.sample(p, 16, seed=4)
    np.testing.assert_array_equal(a.wrist_pos, b.wrist_pos)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert not np.allclose(a.wrist_pos, c.wrist_pos)
    assert len(a) == 16 and a.hand == "allegro" and a.meta["producer"] == "cvae"
    hand = tiny_prior.hand
    assert np.all(a.joints >= hand.joint_lower) and np.all(a.joints <= hand.joint_upper)
    np.testing.assert_allclose(a.squeeze_joints, hand.squeeze_joints(a.joints))


def test_a_lower_temperature_draws_grasps_nearer_together(tiny_prior):
    from optigrasp.prior.sampler import shipped_prior

    p, _ = blob_cloud()
    prior = shipped_prior(tiny_prior.hand)
    default, one = prior.sample(p, 32, seed=1), prior.sample(p, 32, seed=1, temperature=1.0)
    np.testing.assert_array_equal(default.wrist_pos, one.wrist_pos)
    cold = prior.sample(p, 32, seed=1, temperature=0.25)
    assert cold.meta["temperature"] == 0.25
    assert np.linalg.norm(cold.wrist_pos.std(axis=0)) < 0.75 * np.linalg.norm(one.wrist_pos.std(axis=0))
    for bad in (0.0, -1.0, "warm", 11.0):
        with pytest.raises(InvalidConfig, match="temperature"):
            prior.sample(p, 4, temperature=bad)


def test_a_moved_cloud_gives_moved_grasps(tiny_prior, rng):
    """The canonical frame makes the prior exactly equivariant: the same grasps, moved with the cloud."""
    p, _ = blob_cloud()
    a = tiny_prior.sample(p, 8, seed=0)
    M = random_rigid(rng)
    shuffled = rng.permutation(len(p))
    b = tiny_prior.sample((p @ M[:3, :3].T + M[:3, 3])[shuffled], 8, seed=0)
    np.testing.assert_allclose(b.wrist_pos, a.wrist_pos @ M[:3, :3].T + M[:3, 3], atol=1e-5)
    np.testing.assert_allclose(quat_to_matrix(b.wrist_quat), M[:3, :3] @ quat_to_matrix(a.wrist_quat), atol=1e-5)
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-5)


def test_bad_inputs_are_refused(tiny_prior):
    p, _ = blob_cloud()
    with pytest.raises(InvalidPointCloud, match="millimetres"):
        tiny_prior.sample(p * 1000, 4)
    with pytest.raises(InvalidPointCloud, match="at least 64"):
        tiny_prior.sample(p[:10], 4)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(InvalidConfig, match="num_grasps"):
            tiny_prior.sample(p, bad)


def test_checkpoints_of_another_hand_or_joint_order_are_refused(tiny_prior, tmp_path):
    from optigrasp.hands import load_hand

    state = tiny_prior.model.state_dict()
    hand = tiny_prior.hand
    sidecar = dict(tiny_prior.sidecar)
    save_checkpoint(tmp_path / "leap.pt", state, {**sidecar, "hand": "leap"})
    with pytest.raises(InvalidCheckpoint, match="made for hand 'leap', not 'allegro'"):
        GraspPrior.load(hand, tmp_path / "leap.pt")
    names = list(hand.joint_names)
    save_checkpoint(tmp_path / "order.pt", state, {**sidecar, "joint_names": names[1:] + names[:1]})
    with pytest.raises(InvalidCheckpoint, match="joint order"):
        GraspPrior.load(hand, tmp_path / "order.pt")
    with pytest.raises(InvalidCheckpoint, match="made for hand 'allegro', not 'leap'"):
        GraspPrior.load(load_hand("leap"), tmp_path / "order.pt")
    save_checkpoint(tmp_path / "refine.pt", state, {**sidecar, "kind": "refine"})
    with pytest.raises(InvalidCheckpoint, match="not a 'cvae' one"):
        GraspPrior.load(hand, tmp_path / "refine.pt")
    with pytest.raises(InvalidCheckpoint, match="needs both"):
        GraspPrior.load(hand, tmp_path / "missing.pt")


def test_checkpoints_hold_tensors_only(tiny_prior, tmp_path):
    """No pickle of objects: the state dict loads with weights_only=True, and the sidecar is JSON."""
    path = save_checkpoint(tmp_path / "c.pt", tiny_prior.model.state_dict(), tiny_prior.sidecar)
    state = torch.load(path, weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    json.loads(path.with_suffix(".json").read_text())
    state, sidecar = load_checkpoint(path, KIND, tiny_prior.hand)
    assert sidecar["hand"] == "allegro"
    with zipfile.ZipFile(path) as z:
        pickled = [n for n in z.namelist() if n.endswith(".pkl")]
        assert len(pickled) == 1  # torch's own index of the tensors, read by the weights-only loader


def test_bad_configs_are_refused():
    with pytest.raises(InvalidConfig, match="encoder"):
        CVAEConfig(encoder="transformer")
    with pytest.raises(InvalidConfig, match="unknown loss weights"):
        CVAEConfig(weights=(("style", 1.0),))
    with pytest.raises(InvalidConfig, match="latent"):
        CVAEConfig(latent=0)
    assert dataclasses.replace(CVAEConfig(), latent=8).latent == 8


@pytest.mark.slow
def test_training_resumes_where_it_stopped_and_ships_a_loadable_checkpoint(tmp_path, allegro, monkeypatch):
    """A run killed during its second epoch and started again with the same command ends with
    the weights of a run that was never stopped."""
    import pathlib

    from optigrasp.prior import train as training

    dataset = pathlib.Path(__file__).resolve().parents[1] / "assets" / "datasets" / "allegro"
    config = CVAEConfig(width=32, object_features=32, n_points=128, n_basis=64)
    train = training.TrainConfig(epochs=2, batch_size=128, fraction=0.02, threads=1, kl_warmup_epochs=1)
    evaluate, calls = training.evaluate, []

    def killed_in_epoch_two(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(training, "evaluate", killed_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        training.train_cvae(allegro, dataset, tmp_path / "a", config, train, progress=False)
    assert len((tmp_path / "a" / "log.jsonl").read_text().splitlines()) == 1
    monkeypatch.setattr(training, "evaluate", evaluate)
    path = training.train_cvae(allegro, dataset, tmp_path / "a", config, train, progress=False)
    assert len((tmp_path / "a" / "log.jsonl").read_text().splitlines()) == 2
    once = training.train_cvae(allegro, dataset, tmp_path / "b", config, train, progress=False)
    a, b = torch.load(path, weights_only=True), torch.load(once, weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)
    prior = GraspPrior.load(allegro, path)
    sidecar = json.loads(path.with_suffix(".json").read_text())
    assert sidecar["hand"] == "allegro" and sidecar["latent"] == 4 and sidecar["encoder"] == "bps" and len(sidecar["dataset_hash"]) == 64
    assert set(sidecar["final_val_losses"]) >= set(LOSS_NAMES)
    assert len(prior.sample(blob_cloud()[0], 3)) == 3
    with pytest.raises(InvalidConfig, match="other settings"):
        training.train_cvae(allegro, dataset, tmp_path / "a", dataclasses.replace(config, latent=2), train, progress=False)
    # another thread count continues the run (it does not enter the model)
    threads = torch.get_num_threads()
    again = training.train_cvae(allegro, dataset, tmp_path / "a", config, dataclasses.replace(train, threads=2), progress=False)
    torch.set_num_threads(threads)
    assert again == path


def test_fine_tuning_needs_a_model_of_the_same_sizes(tmp_path, tiny_prior, allegro):
    import pathlib

    from optigrasp.prior.train import TrainConfig, train_cvae

    dataset = pathlib.Path(__file__).resolve().parents[1] / "assets" / "datasets" / "allegro"
    path = save_checkpoint(tmp_path / "c.pt", tiny_prior.model.state_dict(), tiny_prior.sidecar)
    with pytest.raises(InvalidConfig, match="other sizes"):
        train_cvae(allegro, dataset, tmp_path / "run", CVAEConfig(), TrainConfig(epochs=1, fraction=0.02, threads=1), progress=False, init=path)


# --- a support plane as a condition (a table under the object) ---------------------------------


def support_prior(tiny_prior, tmp_path, widened: bool = False) -> GraspPrior:
    """A tiny prior that reads a support plane: random weights, or ``widened`` from ``tiny_prior``."""
    from optigrasp.prior.checkpoint import load_init

    config = dataclasses.replace(tiny_prior.config, support=True)
    torch.manual_seed(3)
    model = GraspCVAE(config, tiny_prior.codec.size)
    if widened:
        plain = save_checkpoint(tmp_path / "plain.pt", tiny_prior.model.state_dict(), tiny_prior.sidecar)
        load_init(model, plain, KIND, config.to_dict(), tiny_prior.hand, ignore=("support",), widen=True)
    path = save_checkpoint(tmp_path / "support.pt", model.state_dict(), {**tiny_prior.sidecar, "config": config.to_dict()})
    return GraspPrior.load(tiny_prior.hand, path)


def test_a_plain_prior_widened_to_read_a_plane_starts_as_it_was(tiny_prior, tmp_path):
    """Fine-tuning a plain checkpoint into one that reads a support plane: the new inputs start at
    zero, so the grasps are the plain prior's, with a plane or without; a plain prior refuses one."""
    p, _ = blob_cloud()
    plane = (0.0, 0.0, 1.0, -float(p[:, 2].min()))
    wide = support_prior(tiny_prior, tmp_path, widened=True)
    assert wide.reads_support and not tiny_prior.reads_support
    a = tiny_prior.sample(p, 8, seed=0)
    for b in (wide.sample(p, 8, seed=0), wide.sample(p, 8, seed=0, support_plane=plane)):
        np.testing.assert_allclose(b.wrist_pos, a.wrist_pos, atol=1e-6)
        np.testing.assert_allclose(b.joints, a.joints, atol=1e-6)
    with pytest.raises(InvalidConfig, match="trained without a support plane"):
        tiny_prior.sample(p, 4, support_plane=plane)
    with pytest.raises(InvalidConfig, match="must not be zero"):
        wide.sample(p, 4, support_plane=(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(InvalidConfig, match="sample_support"):
        CVAEConfig(weights=(("sample_support", 1.0),))


def test_a_moved_cloud_and_its_plane_give_moved_grasps(tiny_prior, tmp_path, rng):
    """The plane enters in the canonical frame: moved with the cloud, the same grasps moved; another
    plane, other grasps."""
    from optigrasp.support import SupportPlane

    prior = support_prior(tiny_prior, tmp_path)
    p, _ = blob_cloud()
    plane = SupportPlane(np.array([0.0, 0.6, 0.8]), float((p @ [0.0, 0.6, 0.8]).min()))
    a = prior.sample(p, 8, seed=0, support_plane=plane)
    M = random_rigid(rng)
    b = prior.sample(p @ M[:3, :3].T + M[:3, 3], 8, seed=0, support_plane=plane.transformed(M))
    np.testing.assert_allclose(b.wrist_pos, a.wrist_pos @ M[:3, :3].T + M[:3, 3], atol=1e-5)
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-5)
    assert b.meta["support_plane"] == pytest.approx(list(plane.transformed(M).coefficients))
    other = prior.sample(p, 8, seed=0, support_plane=SupportPlane(np.array([1.0, 0.0, 0.0]), float(p[:, 0].min())))
    assert np.abs(other.wrist_pos - a.wrist_pos).max() > 1e-4


def test_training_planes_lie_under_the_object_and_clear_the_true_hand(allegro, rng):
    """Each grasp's drawn plane touches its object from below (no cloud point beneath it) and its
    true hand clears it; deterministic for a generator's seed."""
    from optigrasp.prior.cvae import SUPPORT_CLEARANCE_M, TRANSLATION_SCALE

    ts = tiny_set(allegro, rng)
    codec = GraspCodec(allegro.joint_lower, allegro.joint_upper)
    points = HandPoints(allegro)
    cloud, _, grasp = batch_tensors(ts, np.arange(len(ts)), codec, 256, np.random.default_rng(0), 0.2)
    t, R, _, th = codec.decode(grasp)
    H = points(t, R, th)
    # the sphere's wraps reach below every plane under it: each grasp's hand pushed 3 cm off
    # the sphere along its own direction becomes a grasp from one side (planes on the far side clear it)
    away = torch.tensor(rng.normal(size=(len(ts), 1, 3)), dtype=torch.float32)
    away = away / away.norm(dim=-1, keepdim=True)
    H = H + 0.08 * away
    cond = support_conditions(cloud, H, points.radius, torch.Generator().manual_seed(0), none_share=0.25)
    again = support_conditions(cloud, H, points.radius, torch.Generator().manual_seed(0), none_share=0.25)
    torch.testing.assert_close(cond, again, rtol=0, atol=0)
    given = cond[:, 0] == 1
    assert 0.3 < float(given.float().mean()) < 1.0  # some planes, and a share without
    assert torch.all(cond[~given] == 0)
    n, d = cond[given, 1:4], cond[given, 4] * TRANSLATION_SCALE
    torch.testing.assert_close(n.norm(dim=1), torch.ones(len(n)))
    heights = torch.einsum("bi,bni->bn", n, cloud[given]) - d[:, None]
    assert float(heights.min()) >= -1e-6 and float(heights.min(dim=1).values.max()) < 0.004  # touches, 3 mm gap at most
    clear = (torch.einsum("bi,bhi->bh", n, H[given]) - points.radius).min(dim=1).values - d
    assert float(clear.min()) >= SUPPORT_CLEARANCE_M - 1e-6
