"""A support plane (the table an object stands on) that the hand must stay above.

A cloud seen on a table is an object the hand cannot reach from below. :class:`SupportPlane`
holds that plane in the cloud's frame: the points x with ``normal · x ≥ offset`` are free, the
half-space below is solid. The refinement keeps every collision geom above it (the same
separating-plane rows as for the object's pieces, ``optigrasp.solvers.linearize``), its exact
checks count a geom below it as penetration, the pregrasp's way is checked against it, and the
planner drops completed points below it (``plan_grasp(support_plane=...)``).

Distances of hand geoms to the plane are coal's (a ``coal.Halfspace`` against each geom's own
shape: exact for boxes, capsules, cylinders, spheres, ellipsoids and convex meshes).
"""

from __future__ import annotations

import dataclasses

import coal
import numpy as np

from optigrasp.collision import IDENTITY, coal_transform, signed_distance
from optigrasp.errors import InvalidConfig
from optigrasp.rotations import slerp

__all__ = ["SupportPlane", "support_plane_of"]


@dataclasses.dataclass(frozen=True, eq=False)
class SupportPlane:
    """The plane ``normal · x = offset``; ``normal`` (unit) points into the free side.

    Build it with :meth:`from_coefficients` from the ``(a, b, c, d)`` of ``a x + b y + c z + d = 0``
    (as a RANSAC plane fit gives it), with ``(a, b, c)`` pointing from the table toward the object.
    """

    normal: np.ndarray
    offset: float

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float).reshape(-1)
        if n.shape != (3,) or not np.isfinite(n).all() or not np.isfinite(self.offset):
            raise InvalidConfig(f"a support plane needs a finite 3-vector normal and a finite offset; got {self.normal!r}, {self.offset!r}")
        if not abs(np.linalg.norm(n) - 1.0) < 1e-6:
            raise InvalidConfig(f"a support plane's normal must have unit length; got length {np.linalg.norm(n):.6g} "
                                "(SupportPlane.from_coefficients normalizes (a, b, c, d))")
        n = n.copy()
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "offset", float(self.offset))
        # the solid below the plane, as coal's half-space {x : n·x ≤ offset}
        object.__setattr__(self, "_shape", coal.Halfspace(n, float(self.offset)))

    @classmethod
    def from_coefficients(cls, plane) -> "SupportPlane":
        """The plane ``a x + b y + c z + d = 0`` from ``(a, b, c, d)``, metres; (a, b, c) need not
        be unit and points to the free side."""
        try:
            abcd = np.asarray(plane, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise InvalidConfig(f"a support plane is (a, b, c, d) of a x + b y + c z + d = 0; got {plane!r}") from None
        if abcd.shape != (4,) or not np.isfinite(abcd).all():
            raise InvalidConfig(f"a support plane is four finite numbers (a, b, c, d) of a x + b y + c z + d = 0; got {plane!r}")
        length = float(np.linalg.norm(abcd[:3]))
        if length < 1e-9:
            raise InvalidConfig(f"a support plane's (a, b, c) must not be zero; got {plane!r}")
        return cls(abcd[:3] / length, -abcd[3] / length)

    @property
    def coefficients(self) -> np.ndarray:
        """(a, b, c, d) with (a, b, c) the unit normal."""
        return np.append(self.normal, -self.offset)

    def signed_distance(self, points) -> np.ndarray:
        """(N,) height of each point above the plane (negative: below), m."""
        return np.atleast_2d(np.asarray(points, dtype=float)) @ self.normal - self.offset

    def transformed(self, T) -> "SupportPlane":
        """The plane moved rigidly by the 4×4 transform ``T`` (as the points it supports)."""
        T = np.asarray(T, dtype=float)
        n = T[:3, :3] @ self.normal
        n = n / np.linalg.norm(n)  # unit already, to rounding
        return SupportPlane(n, self.offset + float(n @ T[:3, 3]))

    def scaled(self, factor: float) -> "SupportPlane":
        """The plane of the points scaled by ``factor`` about the origin."""
        return SupportPlane(self.normal, self.offset * float(factor))

    def geom_distance(self, geom, pose) -> tuple[float, np.ndarray, np.ndarray]:
        """(signed distance m, witness point on the geom, witness point on the plane) of one hand
        geom (:class:`optigrasp.collision.HandGeom`) at a 4×4 pose: negative below the plane."""
        d, p1, p2, _ = signed_distance(geom.shape, coal_transform(pose), self._shape, IDENTITY)
        return d, p1, p2

    def geom_distances(self, geoms, poses) -> np.ndarray:
        """(G,) signed distance of each geom at its pose (``poses``: (G, 4, 4))."""
        return np.array([self.geom_distance(g, T)[0] for g, T in zip(geoms, poses)])

    def clearance(self, hand, wrist_pos, wrist_quat, joints) -> float:
        """Smallest height of any of the hand's collision geoms above the plane at one posture
        (negative: the hand reaches below it), m."""
        return float(self.geom_distances(hand.geoms, hand.geom_poses(wrist_pos, wrist_quat, joints)).min())

    def grasp_clearances(self, hand, grasps) -> np.ndarray:
        """(K,) :meth:`clearance` of each grasp of ``grasps`` (a GraspSet) at its grasp posture."""
        return np.array([self.clearance(hand, grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i]) for i in range(len(grasps))])

    def lifted(self, grasps, clearances, to_m: float):
        """``grasps`` with each one whose ``clearances`` (:meth:`grasp_clearances`) is below
        ``to_m`` moved along the normal, wrist and pregrasp wrist, until it clears by ``to_m``."""
        lift = np.maximum(0.0, to_m - np.asarray(clearances, dtype=float))[:, None] * self.normal
        return dataclasses.replace(grasps, wrist_pos=grasps.wrist_pos + lift, pregrasp_wrist_pos=grasps.pregrasp_wrist_pos + lift)

    def motion_clearance(self, hand, grasps, steps: int = 10) -> np.ndarray:
        """(K,) smallest clearance of each grasp of ``grasps`` along the motion the judge plays:
        the pregrasp, ``steps`` postures to the grasp (wrist linearly and by slerp, joints
        linearly) and ``steps`` more to the squeeze."""
        out = np.empty(len(grasps))
        for i in range(len(grasps)):
            t0, q0, j0 = grasps.pregrasp_wrist_pos[i], grasps.pregrasp_wrist_quat[i], grasps.pregrasp_joints[i]
            t1, q1, j1, j2 = grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i], grasps.squeeze_joints[i]
            best = self.clearance(hand, t0, q0, j0)
            for a in np.linspace(0.0, 1.0, steps + 1)[1:]:
                best = min(best, self.clearance(hand, (1 - a) * t0 + a * t1, slerp(q0, q1, a), (1 - a) * j0 + a * j1),
                           self.clearance(hand, t1, q1, (1 - a) * j1 + a * j2))
            out[i] = best
        return out


def support_plane_of(plane):
    """A :class:`SupportPlane` from ``plane`` (one, ``(a, b, c, d)``, or None)."""
    if plane is None:
        return None
    return plane if isinstance(plane, SupportPlane) else SupportPlane.from_coefficients(plane)
