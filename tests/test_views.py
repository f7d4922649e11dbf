"""Partial views: only surface seen from the camera; camera frame; origin at the centroid."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from optigrasp.errors import InvalidConfig
from optigrasp.views import CameraConfig, partial_view


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(4, radius=0.04)


def to_object(view):
    T = view.cloud_to_object
    return view.points @ T[:3, :3].T + T[:3, 3]


def test_view_is_visible_surface_only(sphere):
    view = partial_view(sphere, seed=0)
    assert len(view.points) > 500
    p = to_object(view)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.04, atol=2e-4)  # on the surface
    cam = view.camera_pose[:3, 3]
    # every hit is on a triangle facing the camera (normals from the mesh, cloud frame)
    assert np.all(np.einsum("ij,ij->i", view.camera_position - view.points, view.normals) > 0)
    # and nothing from the far side: every point is on the camera's hemisphere
    assert np.all(p @ (cam / np.linalg.norm(cam)) > 0)


def test_view_frame_and_origin(sphere):
    view = partial_view(sphere, seed=1)
    np.testing.assert_allclose(view.points.mean(axis=0), 0.0, atol=1e-12)  # origin at the centroid
    pts_cam = view.points + view.centroid
    assert np.all(pts_cam[:, 2] > 0)  # OpenCV camera frame: z forward
    R = view.camera_pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    # the camera's optical axis points at the object
    to_obj = -view.camera_pose[:3, 3]
    assert R[:, 2] @ to_obj / np.linalg.norm(to_obj) > 0.999
    np.testing.assert_allclose(view.camera_position, -view.centroid)


def test_view_is_deterministic_for_a_seed(sphere):
    a, b, c = partial_view(sphere, seed=5), partial_view(sphere, seed=5), partial_view(sphere, seed=6)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


def test_depth_noise(sphere):
    clean = partial_view(sphere, seed=2)
    noisy = partial_view(sphere, seed=2, config=CameraConfig(depth_noise_m=0.002))
    r = np.linalg.norm(to_object(noisy), axis=1) - 0.04
    assert 0.0005 < r.std() < 0.004
    assert len(noisy.points) == len(clean.points)


def test_bad_camera_config():
    with pytest.raises(InvalidConfig):
        CameraConfig(fovy_deg=0.0)
    with pytest.raises(InvalidConfig):
        CameraConfig(distance_m=(0.5, 0.2))


def test_camera_view_score_tells_a_view_from_a_complete_thin_walled_bowl():
    """A single view in its camera frame is nearly all visible from the camera's side; a complete
    bowl is not, in frames where its opening faces away, though from its opening (the best of
    many viewpoints) it is."""
    from scipy.spatial.transform import Rotation

    from optigrasp.objects import object_path
    from optigrasp.views import SINGLE_VIEW_THRESHOLD, camera_view_score, single_view_score

    bowl = trimesh.load(object_path("bowl_v00"), force="mesh")
    surface = np.asarray(trimesh.sample.sample_surface(bowl, 2048, seed=0)[0])
    frames = Rotation.random(8, random_state=3).as_matrix()
    complete = [camera_view_score(surface @ R.T) for R in frames]
    views = [partial_view(bowl, seed=s).points for s in range(4)]
    assert min(camera_view_score(v) for v in views) > SINGLE_VIEW_THRESHOLD
    assert np.median(complete) < 0.65 and sum(c > SINGLE_VIEW_THRESHOLD for c in complete) <= 2
    assert single_view_score(surface)[0] > SINGLE_VIEW_THRESHOLD  # the direction-free score is fooled
