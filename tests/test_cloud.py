"""PointCloud validation: every bad input gets its own error (or the documented repair)."""

from __future__ import annotations

import numpy as np
import pytest

from optigrasp.cloud import MIN_POINTS, PointCloud
from optigrasp.errors import InvalidPointCloud, OptigraspError


@pytest.fixture
def good(rng):
    p = rng.normal(size=(500, 3))
    return 0.04 * p / np.linalg.norm(p, axis=1, keepdims=True)


def test_good_cloud(good):
    c = PointCloud(good)
    assert c.points.shape == (500, 3) and c.points.dtype == np.float64 and c.n_duplicates_dropped == 0
    with pytest.raises(ValueError):
        c.points[0, 0] = 1.0
    assert PointCloud(good.astype(np.float32)).points.dtype == np.float64
    ints = np.unique(np.random.default_rng(0).integers(-50, 50, size=(300, 3)), axis=0)
    assert PointCloud(ints / 1000).points.dtype == np.float64
    with pytest.raises(InvalidPointCloud, match="millimetres"):  # integer millimetres are caught
        PointCloud(ints)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda g: g[:, :2], r"shape \(N, 3\)"),
        (lambda g: g.reshape(-1), r"shape \(N, 3\)"),
        (lambda g: g.astype(complex), "real numbers"),
        (lambda g: g > 0, "real numbers"),
        (lambda g: np.array([["a", "b", "c"]] * 100), "real numbers"),
        (lambda g: np.where(np.arange(500)[:, None] == 7, np.nan, g), "NaN or inf.*row 7"),
        (lambda g: np.where(np.arange(500)[:, None] == 3, np.inf, g), "NaN or inf"),
        (lambda g: g[: MIN_POINTS - 1], f"at least {MIN_POINTS}"),
        (lambda g: np.repeat(g[:1], 500, axis=0) + 1e-9 * np.arange(500)[:, None], "coincident"),
        (lambda g: np.outer(np.linspace(0, 0.1, 500), [1, 2, 3]), "collinear"),
        (lambda g: np.c_[g[:, :2], np.zeros(500)], "planar"),
        (lambda g: g * 1000, "millimetres"),
    ],
    ids=["2d", "flat", "complex", "bool", "strings", "nan", "inf", "too-few", "coincident", "collinear", "planar", "mm"],
)
def test_bad_clouds(good, make, match):
    with pytest.raises(InvalidPointCloud, match=match) as e:
        PointCloud(make(good))
    assert isinstance(e.value, OptigraspError)


def test_ragged_input():
    with pytest.raises(InvalidPointCloud):
        PointCloud([[0, 0, 0], [1, 2]])


def test_duplicates_are_dropped(good):
    c = PointCloud(np.concatenate([good, good[:40]]))
    assert len(c) == 500 and c.n_duplicates_dropped == 40
    np.testing.assert_array_equal(c.points, good)  # order of first appearance kept


def test_too_few_after_duplicates(good):
    with pytest.raises(InvalidPointCloud, match="distinct"):
        PointCloud(np.repeat(good[:10], 20, axis=0))


def test_stray_points_are_found_and_surface_samples_kept(rng):
    import trimesh

    from optigrasp.cloud import stray_points
    from optigrasp.objects import object_path
    from optigrasp.views import CameraConfig, partial_view
    from tests.fixtures import far_from

    mesh = trimesh.load(object_path("mug_v00"), force="mesh")
    surface = np.asarray(trimesh.sample.sample_surface(mesh, 2048, seed=3)[0])
    assert not stray_points(surface).any()
    for seed in range(3):  # a depth view (grazing parts, 2 mm of depth noise) and strays 1.5 cm or more off it
        view = partial_view(mesh, seed=seed, config=CameraConfig(depth_noise_m=0.002 * (seed == 2))).points
        assert stray_points(view).mean() < 0.005
        stray = far_from(view, 0.015, rng)
        flagged = stray_points(np.concatenate([view, stray]))
        assert flagged[len(view):].all() and flagged[: len(view)].mean() < 0.005


def test_a_small_group_of_strays_is_found_and_a_large_one_kept(rng):
    from optigrasp.cloud import stray_points

    p = rng.normal(size=(2000, 3))
    sphere = 0.04 * p / np.linalg.norm(p, axis=1, keepdims=True)
    spacing = np.median(np.sort(np.linalg.norm(sphere[:200, None] - sphere[None], axis=2), axis=1)[:, 1])
    # three points beside each other, 3 cm off the sphere: each has two near neighbours, the group is small
    group = np.array([0.07, 0.0, 0.0]) + spacing * np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    flagged = stray_points(np.concatenate([sphere, group]))
    assert flagged[len(sphere):].all() and not flagged[: len(sphere)].any()
    assert not stray_points(np.concatenate([sphere, group]), min_group=1)[len(sphere):].any()
    # a second sphere of 200 points is a group of its own, not strays
    other = np.array([0.2, 0.0, 0.0]) + 0.01 * p[:200] / np.linalg.norm(p[:200], axis=1, keepdims=True)
    assert not stray_points(np.concatenate([sphere, other])).any()
