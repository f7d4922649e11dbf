"""Point completion: frame, determinism, refusals, checkpoints, training and the shipped network."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import trimesh

from optigrasp.errors import InvalidCheckpoint, InvalidConfig, InvalidPointCloud
from optigrasp.prior import completion as C
from optigrasp.views import partial_view


@pytest.fixture(scope="module")
def box_view():
    return partial_view(trimesh.creation.box((0.06, 0.08, 0.1)), seed=3)


@pytest.fixture(scope="module")
def small_model():
    torch.manual_seed(0)
    config = C.CompletionConfig(n_input=64, n_coarse=32, n_fine=128, feature=32, fold_hidden=16)
    return C.CompletionModel(C.CompletionNet(config), {"kind": C.KIND})


def test_the_completion_stays_in_the_views_frame(small_model, box_view):
    """A view moved by t completes to the completion moved by t."""
    full = C.complete_cloud(box_view.points, seed=0, model=small_model)
    assert full.shape == (128, 3)
    shift = np.array([0.2, -0.1, 0.5])
    np.testing.assert_allclose(C.complete_cloud(box_view.points + shift, seed=0, model=small_model), full + shift, atol=1e-6)


def test_the_completion_is_deterministic_for_a_seed(small_model, box_view):
    a = C.complete_cloud(box_view.points, seed=4, model=small_model)
    np.testing.assert_array_equal(a, C.complete_cloud(box_view.points, seed=4, model=small_model))
    assert not np.array_equal(a, C.complete_cloud(box_view.points, seed=5, model=small_model))  # another subset of the view


@pytest.mark.parametrize("points,match", [
    (np.zeros((10, 3)), "at least 32 points"),
    (np.zeros((100, 2)), r"\(N, 3\)"),
    (np.full((100, 3), np.inf), "NaN or infinite"),
    ("abc", r"\(N, 3\)"),
])
def test_bad_views_are_refused(small_model, points, match):
    with pytest.raises(InvalidPointCloud, match=match):
        C.complete_cloud(points, model=small_model)


def test_a_view_in_millimetres_is_refused(small_model, box_view):
    for f in (lambda p: C.complete_cloud(p, model=small_model), C.extrude_view, C.mirror_view):
        with pytest.raises(InvalidPointCloud, match="millimetres"):
            f(box_view.points * 1000)


def test_checkpoint_mismatch_fails_clearly(tmp_path, small_model):
    from optigrasp.prior.checkpoint import save_checkpoint

    path = save_checkpoint(tmp_path / "c.pt", small_model.net.state_dict(), {"kind": C.KIND, "config": small_model.config.to_dict()})
    assert C.CompletionModel.load(path).config == small_model.config
    side = json.loads(path.with_suffix(".json").read_text())
    side["config"]["feature"] = 64
    path.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(InvalidCheckpoint, match="do not fit"):
        C.CompletionModel.load(path)
    side["kind"] = "cvae"
    path.with_suffix(".json").write_text(json.dumps(side))
    with pytest.raises(InvalidCheckpoint, match="not a 'completion'"):
        C.CompletionModel.load(path)
    with pytest.raises(InvalidCheckpoint, match="needs both"):
        C.CompletionModel.load(tmp_path / "missing.pt")


def test_config_is_checked():
    with pytest.raises(InvalidConfig, match="multiple"):
        C.CompletionConfig(n_coarse=100, n_fine=2048)


def test_chamfer_matches_its_definition():
    a, b = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]]), torch.tensor([[[0.0, 0, 0.5]]])
    # a→b: 0.5 and √1.25; b→a: 0.5
    assert C.chamfer(a, b).item() == pytest.approx(0.5 * ((0.5 + 1.25**0.5) / 2 + 0.5), abs=1e-6)


def test_geometric_completions_fill_behind_the_view(box_view):
    """Both baselines put points farther from the camera than the view's farthest."""
    for f in (C.extrude_view, C.mirror_view):
        full = f(box_view.points)
        assert len(full) > len(box_view.points) and full[:, 2].max() > box_view.points[:, 2].max() + 0.01


def test_one_training_epoch_lowers_the_chamfer(tmp_path):
    from optigrasp.prior.completion_train import CompletionTrainConfig, ViewConfig, train_completion

    config = C.CompletionConfig(n_input=64, n_coarse=32, n_fine=128, feature=32, fold_hidden=16)
    views = ViewConfig(views_per_object=4, keep_points=128, surface_points=512)
    train = CompletionTrainConfig(epochs=6, batch_size=4, target_points=128, lr=3e-3)
    path = train_completion(tmp_path / "run", ["box_v00", "sphere_v00", "cylinder_v00"], config, views, train, progress=False)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(log) == 6 and log[-1]["train_loss_mm"] < log[0]["train_loss_mm"]
    assert C.CompletionModel.load(path).complete(partial_view(trimesh.creation.box((0.05, 0.05, 0.05)), seed=0).points).shape == (128, 3)
    # the same command again resumes a finished run: no epoch is trained twice, the views are reused
    before = (tmp_path / "run" / "views" / "box_v00.npz").stat().st_mtime_ns
    train_completion(tmp_path / "run", ["box_v00", "sphere_v00", "cylinder_v00"], config, views, train, progress=False)
    assert len((tmp_path / "run" / "log.jsonl").read_text().splitlines()) == 6
    assert (tmp_path / "run" / "views" / "box_v00.npz").stat().st_mtime_ns == before
    with pytest.raises(InvalidConfig, match="other settings"):
        train_completion(tmp_path / "run", ["box_v00", "sphere_v00"], config, views, train, progress=False)
    # fine-tuning starts from the checkpoint's weights: its first epoch is already near the end
    one = CompletionTrainConfig(epochs=1, batch_size=4, target_points=128, lr=1e-4)
    tuned = train_completion(tmp_path / "tuned", ["box_v00", "sphere_v00", "cylinder_v00"], config, views, one, progress=False, init=path)
    first = json.loads((tmp_path / "tuned" / "log.jsonl").read_text().splitlines()[0])
    assert first["train_loss_mm"] < 0.5 * (log[0]["train_loss_mm"] + log[-1]["train_loss_mm"])
    assert C.CompletionModel.load(tuned).sidecar["init"] == str(path)
    with pytest.raises(InvalidConfig, match="other sizes"):
        train_completion(tmp_path / "wider", ["box_v00", "sphere_v00", "cylinder_v00"], dataclasses.replace(config, feature=64), views, one,
                         progress=False, init=path)


def test_the_shipped_network_completes_views_of_objects_it_never_saw():
    """On views of validation objects, the shipped completion is closer to the true surface than
    the view alone (symmetric Chamfer-L1), and its points reach the hidden side."""
    from scipy.spatial import cKDTree

    from optigrasp.objects import object_path

    model = C.shipped_completion()
    assert model.sidecar["kind"] == C.KIND and model.config == C.CompletionConfig()
    gains = []
    for i, name in enumerate(["box_v00", "cylinder_v00", "blob_500", "mug_v00"]):
        mesh = trimesh.load(object_path(name), force="mesh")
        view = partial_view(mesh, seed=10 + i)
        T = np.linalg.inv(view.cloud_to_object)
        truth = trimesh.sample.sample_surface(mesh, 4096, seed=i)[0] @ T[:3, :3].T + T[:3, 3]

        def chamfer_mm(points):
            return 500 * (cKDTree(truth).query(points)[0].mean() + cKDTree(points).query(truth)[0].mean())

        full = C.complete_cloud(view.points, seed=0)
        gains.append(chamfer_mm(view.points) - chamfer_mm(full))
        assert full[:, 2].max() > view.points[:, 2].max() + 0.01, name  # behind what the camera saw
    assert min(gains) > 0 and np.mean(gains) > 1.0, gains
