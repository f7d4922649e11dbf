"""Single-view partial point clouds, the way DVGG makes them.

A depth camera at a random pose looks at the object; every pixel's ray is cast against the mesh
(``mujoco.mj_multiRay``, exact ray–triangle tests, no OpenGL needed), hits are back-projected to
points in the camera frame (OpenCV convention: x right, y down, z forward), and the origin is
moved to the centroid of the partial cloud (DVGG's two modifications). Optional Gaussian noise
perturbs each depth along its ray. Deterministic for a seed.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from optigrasp.errors import InvalidConfig, InvalidMesh

__all__ = ["CameraConfig", "PartialView", "partial_view", "camera_view_score", "single_view_score", "SINGLE_VIEW_THRESHOLD"]

SINGLE_VIEW_THRESHOLD = 0.75  # a cloud of which more is visible from the camera's side is taken for a single view


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Depth camera.

    Attributes:
        width, height: image size, pixels.
        fovy_deg: vertical field of view, degrees.
        distance_m: range (lo, hi) of the camera's distance to the object centre, m.
        depth_noise_m: standard deviation of Gaussian depth noise, m (0: none).
    """

    width: int = 320
    height: int = 240
    fovy_deg: float = 45.0
    distance_m: tuple[float, float] = (0.4, 0.6)
    depth_noise_m: float = 0.0

    def __post_init__(self):
        if self.width < 8 or self.height < 8:
            raise InvalidConfig("camera image must be at least 8×8 pixels")
        if not 1.0 <= self.fovy_deg <= 170.0:
            raise InvalidConfig(f"fovy_deg must be in [1, 170]; got {self.fovy_deg}")
        lo, hi = self.distance_m
        if not 0.05 <= lo <= hi:
            raise InvalidConfig(f"distance_m must satisfy 0.05 <= lo <= hi; got {self.distance_m}")
        if self.depth_noise_m < 0:
            raise InvalidConfig("depth_noise_m must be >= 0")

    @property
    def focal_px(self) -> float:
        """The focal length in pixels (square pixels, principal point at the image centre)."""
        return 0.5 * self.height / np.tan(np.radians(self.fovy_deg) / 2)

    def pixel_rays(self) -> np.ndarray:
        """(height × width, 3) ray through each pixel's centre, row by row, in the camera frame
        (x right, y down, z forward), scaled to z = 1: a depth d there is the point d × ray."""
        f = self.focal_px
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        return np.stack([(u - self.width / 2) / f, (v - self.height / 2) / f, np.ones_like(u)], axis=-1).reshape(-1, 3)


@dataclasses.dataclass(frozen=True)
class PartialView:
    """A partial cloud and where it came from.

    Attributes:
        points: (N, 3) points in the cloud frame: the camera frame shifted to the cloud's centroid.
        normals: (N, 3) surface normals at the points (from the mesh), cloud frame.
        camera_pose: (4, 4) pose of the camera frame in the object frame.
        centroid: (3,) centroid of the hits in the camera frame (the shift).
    """

    points: np.ndarray
    normals: np.ndarray
    camera_pose: np.ndarray
    centroid: np.ndarray

    @property
    def cloud_to_object(self) -> np.ndarray:
        """(4, 4) transform from the cloud frame to the object frame."""
        T = np.eye(4)
        T[:3, 3] = self.centroid
        return self.camera_pose @ T

    @property
    def camera_position(self) -> np.ndarray:
        """Camera centre in the cloud frame."""
        return -self.centroid


def _look_at(position: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    z = target - position
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = position
    return T


def partial_view(mesh, seed: int, config: CameraConfig | None = None, direction=None) -> PartialView:
    """One depth view of ``mesh`` (a ``trimesh.Trimesh`` in the object frame) from a random camera.

    ``direction``: the unit vector (object frame) from the mesh's centre toward the camera, e.g.
    one above a table; None: uniform over the sphere. The distance and the roll stay random."""
    config = config or CameraConfig()
    rng = np.random.default_rng(seed)
    if direction is not None:
        direction = np.asarray(direction, dtype=float).reshape(-1)
        if direction.shape != (3,) or not np.isfinite(direction).all() or np.linalg.norm(direction) < 1e-9:
            raise InvalidConfig(f"a view direction is a non-zero 3-vector; got {direction.tolist()}")
    spec = mujoco.MjSpec()
    spec.add_mesh(name="object", uservert=np.asarray(mesh.vertices, float).ravel(), userface=np.asarray(mesh.faces, int).ravel())
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object")
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    centre = np.asarray(mesh.bounds, dtype=float).mean(axis=0)
    drawn = rng.normal(size=3)  # drawn either way: a given direction leaves the other draws as they were
    direction = drawn if direction is None else direction
    direction = direction / np.linalg.norm(direction)
    position = centre + rng.uniform(*config.distance_m) * direction
    T_cam = _look_at(position, centre, roll=rng.uniform(-np.pi, np.pi))

    rays_cam = config.pixel_rays()
    rays_unit = rays_cam / np.linalg.norm(rays_cam, axis=1, keepdims=True)
    rays_world = rays_unit @ T_cam[:3, :3].T
    n = len(rays_world)
    geomid = np.zeros(n, dtype=np.int32)
    dist = np.zeros(n)
    normal = np.zeros(3 * n)
    mujoco.mj_multiRay(model, data, position, rays_world.ravel(), None, True, -1, geomid, dist, normal, n, 10.0)
    hit = dist >= 0
    if hit.sum() < 3:
        raise InvalidMesh("the camera sees nothing of the object")
    depth = dist[hit] * rays_unit[hit, 2]
    if config.depth_noise_m > 0:
        depth = depth + rng.normal(scale=config.depth_noise_m, size=depth.shape)
    points_cam = rays_cam[hit] * depth[:, None]
    normals_cam = normal.reshape(-1, 3)[hit] @ T_cam[:3, :3]
    centroid = points_cam.mean(axis=0)
    return PartialView(points=points_cam - centroid, normals=normals_cam, camera_pose=T_cam, centroid=centroid)


def _fibonacci_directions(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    polar, azimuth = np.arccos(1 - 2 * i / n), np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def _visible_share(q: np.ndarray, reach: float, direction: np.ndarray) -> float:
    """Share of the centred points ``q`` visible from ``4 reach`` along ``direction``: hidden point
    removal (Katz, Tal and Basri 2007: spherical flipping about the viewpoint, then the convex
    hull; scipy's Qhull)."""
    from scipy.spatial import ConvexHull

    v = q - 4 * reach * direction
    r = np.linalg.norm(v, axis=1)
    radius = 10**2.5 * r.max()
    flipped = v + 2 * (radius - r)[:, None] * v / r[:, None]
    visible = np.unique(ConvexHull(np.vstack([flipped, np.zeros(3)])).vertices)
    return float(np.count_nonzero(visible < len(q)) / len(q))


def _centred_subset(points, max_points: int) -> tuple[np.ndarray, float]:
    p = np.asarray(points, dtype=float)
    p = p[:: max(1, int(np.ceil(len(p) / max_points)))]
    q = p - p.mean(axis=0)
    return q, float(np.linalg.norm(q, axis=1).max())


def camera_view_score(points, max_points: int = 1024) -> float:
    """Share of the points visible from the camera's side: from a viewpoint on the −z axis, four
    radii out (hidden point removal).

    A single depth view given in its camera frame (z away from the camera, what completion
    needs) is nearly all visible from there: 0.90–1.0 on one view of each validation object,
    0.82 and above on 315 views of training objects. A complete surface in any frame shows about
    half of itself: at most 0.64 on the validation objects; of 315 complete clouds of training
    objects in random frames, 4 scored above 0.75, all thin-walled bowls whose opening happened
    to face the camera side (a bowl's inside and outside are both seen from its opening).
    :func:`single_view_score`'s best of 32 viewpoints finds that opening in every frame (bowls:
    0.90–0.97). Every ``len/max_points``-th point is used, so the score does not depend on a
    random draw.
    """
    q, reach = _centred_subset(points, max_points)
    return _visible_share(q, reach, np.array([0.0, 0.0, -1.0]))


def single_view_score(points, n_directions: int = 32, max_points: int = 1024) -> tuple[float, np.ndarray]:
    """(largest share of the points visible from one viewpoint, the direction of that viewpoint),
    of ``n_directions`` viewpoints around the cloud, four radii out (hidden point removal).

    Unlike :func:`camera_view_score` it does not need the camera frame: a single depth view in
    any frame is nearly all visible from its camera (measured on views of the validation objects:
    0.73–1.0, median 0.99); a complete surface shows about half of itself to any viewpoint
    (0.42–0.57), but a thin-walled bowl shows nearly all of itself to a viewpoint facing its
    opening (0.90–0.97). Every ``len/max_points``-th point is used.
    """
    q, reach = _centred_subset(points, max_points)
    best, best_dir = 0.0, np.zeros(3)
    for d in _fibonacci_directions(n_directions):
        share = _visible_share(q, reach, d)
        if share > best:
            best, best_dir = share, d
    return best, best_dir
