"""``PointCloud``: the one validated entry for object point clouds.

Every API path that takes a cloud goes through :func:`PointCloud.__init__`, so a bad cloud fails
here with a specific :class:`InvalidPointCloud`, never deep inside a solver.

Rules (all lengths in metres):

- an (N, 3) array of real numbers (int or float; bool, complex, object and strings are refused);
- every coordinate finite (no NaN or inf);
- at least ``MIN_POINTS`` = 64 distinct points;
- exact duplicate points are **dropped** (a documented repair: ``n_duplicates_dropped``);
- not degenerate: points coincident (spread below 0.1 mm), collinear or planar (the smallest
  principal spread below 1e-3 of the largest) are refused — there is no volume to grasp;
- largest extent at most ``MAX_EXTENT_M`` = 1.0 m: larger clouds are not graspable objects, and
  usually millimetres read as metres.
"""

from __future__ import annotations

import numpy as np

from optigrasp.errors import InvalidPointCloud

__all__ = ["PointCloud", "principal_frame", "stray_points", "MIN_POINTS", "MAX_EXTENT_M"]

MIN_POINTS = 64
MAX_EXTENT_M = 1.0
MIN_SPREAD_M = 1e-4
DEGENERACY_RATIO = 1e-3


class PointCloud:
    """A validated object point cloud, (N, 3) float64, read-only.

    Attributes:
        points: (N, 3) the distinct points, in the order first seen, m.
        n_duplicates_dropped: how many exact duplicate points were removed.
    """

    def __init__(self, points):
        if isinstance(points, PointCloud):
            self.points, self.n_duplicates_dropped = points.points, points.n_duplicates_dropped
            return
        try:
            arr = np.asarray(points)
        except Exception as e:  # ragged lists and the like
            raise InvalidPointCloud(f"point cloud must be an (N, 3) array of numbers: {e}") from None
        if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise InvalidPointCloud(f"point cloud must hold real numbers (float or int); got dtype {arr.dtype}")
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InvalidPointCloud(f"point cloud must have shape (N, 3); got {arr.shape}")
        arr = arr.astype(np.float64)
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            raise InvalidPointCloud(f"point cloud has {int(bad.sum())} points with NaN or inf coordinates (first at row {int(np.argmax(bad))})")
        _, first = np.unique(arr, axis=0, return_index=True)
        keep = np.sort(first)
        self.n_duplicates_dropped = int(len(arr) - len(keep))
        arr = arr[keep]
        if len(arr) < MIN_POINTS:
            raise InvalidPointCloud(f"point cloud has {len(arr)} distinct points; at least {MIN_POINTS} are needed")
        extent = float((arr.max(0) - arr.min(0)).max())
        if extent > MAX_EXTENT_M:
            raise InvalidPointCloud(
                f"point cloud spans {extent:.3g} m, more than the {MAX_EXTENT_M} m of any graspable object; "
                "are the coordinates in millimetres? Clouds are in metres"
            )
        spread = np.linalg.svd(arr - arr.mean(0), compute_uv=False) / np.sqrt(len(arr))
        if spread[0] < MIN_SPREAD_M:
            raise InvalidPointCloud(f"point cloud points are all coincident (spread {spread[0]:.2g} m)")
        if spread[1] < DEGENERACY_RATIO * spread[0]:
            raise InvalidPointCloud("point cloud points are collinear: there is no surface to grasp")
        if spread[2] < DEGENERACY_RATIO * spread[0]:
            raise InvalidPointCloud("point cloud points are planar: there is no volume to grasp")
        arr.setflags(write=False)
        self.points = arr

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return f"PointCloud({len(self)} points, extent {float((self.points.max(0) - self.points.min(0)).max()):.3f} m)"


def stray_points(points, spacing_factor: float = 5.0, min_group: int = 5) -> np.ndarray:
    """(N,) bool: the points that lie apart from the surface the others sample.

    The cloud's spacing is the median distance from a point to its nearest other point. A point
    is a stray when its second-nearest neighbour lies farther than ``spacing_factor`` spacings
    (a flying pixel or a segmentation leftover floats alone), or when it belongs to a group of
    fewer than ``min_group`` points that no other point comes within ``spacing_factor``
    spacings of (a few flying pixels beside each other at a like depth). A surface sample, from
    a depth camera or a mesh, has neighbours within a few spacings and belongs to one large
    group; the exceptions are a depth view's sparsest points, where it meets its outline at a
    grazing angle (0.05 % of the validation objects' views' points). Large groups of strays (a
    patch of the table) are not found this way. A plain rule over scipy's k-d tree and graph
    components: the libraries at hand (trimesh, scipy) have no outlier filter for clouds.

    Args:
        points: (N, 3), N >= 3.
        spacing_factor: the reach, in spacings, of a point's neighbours and of a group's links.
        min_group: the fewest points of a group that is not strays (1: no group is).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=float)
    tree = cKDTree(p)
    d, _ = tree.query(p, k=3)
    apart = d[:, 1][d[:, 1] > 0]  # exact duplicates say nothing of the spacing
    if len(apart) == 0:
        return np.zeros(len(p), dtype=bool)
    reach = spacing_factor * float(np.median(apart))
    stray = d[:, 2] > reach
    if min_group > 1:
        pairs = tree.query_pairs(reach, output_type="ndarray")
        pairs = pairs[~stray[pairs].any(axis=1)]  # links between the points kept so far
        links = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
        _, group = connected_components(links, directed=False)
        stray |= np.bincount(group)[group] < min_group
    return stray


def principal_frame(points: np.ndarray) -> np.ndarray:
    """4×4 pose, in the points' frame, of the principal frame of (N, 3) ``points``.

    Origin at the centroid; axes along the principal axes, largest spread first, each pointing
    toward the side where the points' third moment is positive, the third one completing a
    right-handed frame. Rotating and moving the points moves the frame with them (exactly, up
    to rounding), except where the points are symmetric: equal spreads or a vanishing third
    moment leave an axis free, and the points look (nearly) the same in either choice. ``T⁻¹ · p``
    gives the points in this frame. The prior's canonical frame and the solid of
    ``ObjectGeometry.from_cloud`` are built in it.
    """
    p = np.asarray(points, dtype=float)
    centre = p.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((p - centre).T))
    axes = axes[:, ::-1]
    skew = np.sum(((p - centre) @ axes) ** 3, axis=0)
    axes = axes * np.where(skew < 0, -1.0, 1.0)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = axes, centre
    return T
