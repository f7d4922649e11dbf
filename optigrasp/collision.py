"""The hand's collision geometry, as coal shapes placed in the bodies of the kinematic tree.

The geoms are exactly the MuJoCo model's colliding geoms (``contype`` or ``conaffinity`` set);
a mesh geom enters as the convex hull of its compiled vertices, as MuJoCo collides it.
"""

from __future__ import annotations

import dataclasses
import threading

import coal
import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from optigrasp.errors import UnsupportedHandModel
from optigrasp.rotations import quat_to_matrix

__all__ = ["HandGeom", "hand_geoms", "coal_convex", "coal_transform", "signed_distance", "signed_distance_value", "IDENTITY"]

_GT = mujoco.mjtGeom
_REQUESTS: dict[float, coal.DistanceRequest] = {}  # read-only after creation, one per tolerance


@dataclasses.dataclass(frozen=True, eq=False)
class HandGeom:
    """One collision geom of the hand.

    Attributes:
        name: geom name (or ``<body>/geom<k>`` when the MJCF leaves it unnamed).
        geom_id: index in the hand's MjModel.
        body: index of its body in the kinematic tree.
        rot: (3, 3) orientation in the body frame.
        pos: (3,) position in the body frame, m.
        kind: ``box``, ``capsule``, ``cylinder``, ``sphere``, ``ellipsoid`` or ``mesh``.
        size: MuJoCo's geom size (half extents / radius, half length), m.
        shape: the coal shape, in the geom frame.
        key_points: (k, 3) points in the geom frame that span the shape's support: box corners,
            capsule and cylinder end-cap centres, hull vertices; the refinement linearizes
            non-penetration at these.
        radius: inflation of the key points (capsule and sphere radius, 0 for polytopes), m.
    """

    name: str
    geom_id: int
    body: int
    rot: np.ndarray
    pos: np.ndarray
    kind: str
    size: np.ndarray
    shape: coal.CollisionGeometry
    key_points: np.ndarray
    radius: float

    def pose_in_body(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rot, self.pos
        return T


def coal_convex(points: np.ndarray) -> coal.ConvexBase:
    """coal convex hull of an (N, 3) point set."""
    v = coal.StdVec_Vec3s()
    for p in np.asarray(points, dtype=float):
        v.append(p)
    return coal.Convex.convexHull(v, False, None)


def coal_transform(T) -> coal.Transform3s:
    """coal transform of a 4×4 homogeneous matrix (a coal transform is returned as it is)."""
    if isinstance(T, coal.Transform3s):
        return T
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


IDENTITY = coal.Transform3s()  # the pose of shapes given in the world frame (object pieces)


def signed_distance(shape1, T1, shape2, T2, tolerance: float = 1e-8):
    """Signed distance between two coal shapes at poses (4×4 matrices or coal transforms, e.g.
    ``IDENTITY``), with witness points and normal.

    Returns (distance m, point on 1, point on 2, unit normal from 1 to 2). Negative distance is
    penetration depth; exact (to ``tolerance``, m, of GJK and EPA) for convex shapes: use convex
    pieces, never a mesh BVH. Known faults of coal 3.0.3: its dedicated sphere–cylinder routine
    misreports depth for about 30 % of sphere centres inside the cylinder (−19.6 mm for a true
    −11.1 mm; it is exact whenever the centre is outside); and its EPA can fail on a penetrating
    pair (measured: a Shadow knuckle's cylinder 2.3 mm inside a convex piece), returning
    −DBL_MAX with witness points near ±1e307. Such a result is computed again with the shapes in
    the other order (that pair: −2.2779 mm), then at a 100× looser tolerance (−2.2776 mm).
    """
    T1, T2 = coal_transform(T1), coal_transform(T2)
    res = _result()
    d = coal.distance(shape1, T1, shape2, T2, _request(tolerance), res)
    if _epa_failed(d):
        res = coal.DistanceResult()
        d = coal.distance(shape2, T2, shape1, T1, _request(tolerance), res)
        if not _epa_failed(d):
            return float(d), res.getNearestPoint2(), res.getNearestPoint1(), -res.normal
        res = coal.DistanceResult()
        d = coal.distance(shape1, T1, shape2, T2, _request(100 * tolerance), res)
    # the nearest points come back as new arrays, the normal as a view of the result (reused)
    return float(d), res.getNearestPoint1(), res.getNearestPoint2(), res.normal.copy()


def _epa_failed(d: float) -> bool:
    """coal's sign of a failed EPA: a distance of ±DBL_MAX (no pair of shapes here is 1 km apart)."""
    return not abs(d) < 1e3


_RESULT = threading.local()  # one reusable DistanceResult per thread


def _result() -> coal.DistanceResult:
    """This thread's DistanceResult, cleared (coal keeps the smallest distance a result has
    seen): reusing one saves a third of a short query's overhead, which counts in loops of
    thousands of queries."""
    res = getattr(_RESULT, "res", None)
    if res is None:
        res = _RESULT.res = coal.DistanceResult()
    res.clear()
    return res


def signed_distance_value(shape1, T1, shape2, T2, tolerance: float = 1e-8) -> float:
    """The distance of :func:`signed_distance` alone (the same value), without the witness
    points."""
    d = float(coal.distance(shape1, coal_transform(T1), shape2, coal_transform(T2), _request(tolerance), _result()))
    return signed_distance(shape1, T1, shape2, T2, tolerance)[0] if _epa_failed(d) else d


def _request(tolerance: float) -> coal.DistanceRequest:
    req = _REQUESTS.get(tolerance)
    if req is None:
        req = coal.DistanceRequest()
        req.enable_signed_distance = True
        req.gjk_tolerance = tolerance
        req.epa_tolerance = tolerance
        _REQUESTS[tolerance] = req
    return req


def hand_geoms(model: mujoco.MjModel, body_index: dict[int, int]) -> list[HandGeom]:
    """Colliding geoms of ``model`` on the bodies mapped by ``body_index`` (MjModel id -> tree index)."""
    geoms = []
    for g in range(model.ngeom):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        b = int(model.geom_bodyid[g])
        if b not in body_index:
            continue
        kind, size = int(model.geom_type[g]), model.geom_size[g].copy()
        if kind == _GT.mjGEOM_BOX:
            shape = coal.Box(*(2 * size))
            keys = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
            radius, name = 0.0, "box"
        elif kind == _GT.mjGEOM_CAPSULE:
            shape = coal.Capsule(size[0], 2 * size[1])
            keys, radius, name = np.array([[0, 0, -size[1]], [0, 0, size[1]]]), float(size[0]), "capsule"
        elif kind == _GT.mjGEOM_CYLINDER:
            shape = coal.Cylinder(size[0], 2 * size[1])
            ring = np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
            keys = np.concatenate([np.c_[size[0] * ring, np.full(8, z)] for z in (-size[1], size[1])])
            radius, name = 0.0, "cylinder"
        elif kind == _GT.mjGEOM_SPHERE:
            shape = coal.Sphere(size[0])
            keys, radius, name = np.zeros((1, 3)), float(size[0]), "sphere"
        elif kind == _GT.mjGEOM_ELLIPSOID:
            shape = coal.Ellipsoid(*size)
            keys = np.concatenate([np.diag(size), -np.diag(size)])
            radius, name = 0.0, "ellipsoid"
        elif kind == _GT.mjGEOM_MESH:
            mid = int(model.geom_dataid[g])
            start, count = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
            verts = np.array(model.mesh_vert[start : start + count], dtype=float)
            keys = verts[ConvexHull(verts).vertices]
            shape = coal_convex(keys)
            radius, name = 0.0, "mesh"
        else:
            raise UnsupportedHandModel(
                f"geom {model.geom(g).name or g!r} of type {_GT(kind).name} is not supported as hand collision geometry"
            )
        geoms.append(
            HandGeom(
                name=model.geom(g).name or f"{model.body(b).name}/geom{g}",
                geom_id=g,
                body=body_index[b],
                rot=quat_to_matrix(model.geom_quat[g]),
                pos=model.geom_pos[g].copy(),
                kind=name,
                size=size,
                shape=shape,
                key_points=np.asarray(keys, dtype=float),
                radius=radius,
            )
        )
    return geoms
