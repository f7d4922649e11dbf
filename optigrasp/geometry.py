"""``ObjectGeometry``: what the planner, the judge and the learning need to know about an object.

Built from a mesh (:meth:`ObjectGeometry.from_mesh`) or from a point cloud alone
(:meth:`ObjectGeometry.from_cloud`, the real-robot case). Either way it holds

- ``pieces``: convex pieces as coal shapes — penetration is always measured against these
  (coal's signed distance is exact for convex pairs, wrong for mesh BVHs under penetration);
- ``surface_points`` / ``surface_normals``: dense surface samples with outward normals, in a
  KD-tree, for the distance of query points to the surface (:meth:`query`);
- mass properties for the simulator.

Distances of query points (:meth:`query`) come from the nearest surface sample s with normal n:
the offset p − s splits into a normal part n·(p − s) and a tangential part t; up to the sample
spacing h (99th percentile of the distance from a surface point to its nearest sample), t is
sampling error, so

    |d| = sqrt((n·(p − s))² + max(0, |t| − h)²),

exact on flat faces and within ~h of the Euclidean distance near edges and corners. The sign
is a vote of the 8 nearest samples, Σ_k n_k·(p − s_k) / (|p − s_k| + h) < 0 meaning inside,
checked against the convex pieces: for a mesh, a point outside every piece is outside (the
pieces cover the mesh); for a cloud, a point inside a piece is inside (conservative).
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time

import coal
import numpy as np
import trimesh
from scipy import ndimage
from scipy.cluster.vq import kmeans2
from scipy.spatial import ConvexHull, QhullError, cKDTree

from optigrasp.cloud import PointCloud, principal_frame
from optigrasp.collision import IDENTITY, coal_convex, coal_transform, signed_distance, signed_distance_value
from optigrasp.contacts import farthest_point_sampling
from optigrasp.convex import CoacdConfig, decompose
from optigrasp.errors import InvalidConfig, InvalidMesh

__all__ = ["ObjectGeometry", "ConvexPiece", "SurfaceQuery", "MassProperties", "CloudGeometryConfig", "cloud_normals", "load_mesh"]

log = logging.getLogger(__name__)
_SIGN_NEIGHBOURS = 8
_STACKED_CONTAINS = 512  # ObjectGeometry.contains tests up to this many points against all halfspaces at once


@dataclasses.dataclass(frozen=True, eq=False)
class ConvexPiece:
    """One convex piece: hull vertices (m, 3), halfspaces (k, 4) with n·x + b ≤ 0 inside, coal shape."""

    vertices: np.ndarray
    equations: np.ndarray
    volume: float
    shape: coal.ConvexBase

    @classmethod
    def from_points(cls, points: np.ndarray) -> "ConvexPiece":
        hull = ConvexHull(np.asarray(points, dtype=float))
        v = hull.points[hull.vertices]
        return cls(vertices=v, equations=hull.equations, volume=float(hull.volume), shape=coal_convex(v))

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(N,) True where points lie inside the piece (within ``tol`` m of it)."""
        return np.all(points @ self.equations[:, :3].T + self.equations[:, 3] <= tol, axis=1)


@dataclasses.dataclass(frozen=True)
class SurfaceQuery:
    """Distances of N query points to the object surface.

    Attributes:
        distance: (N,) signed distance, m; negative inside the object.
        nearest: (N, 3) nearest surface point.
        normal: (N, 3) outward unit surface normal at ``nearest``.
    """

    distance: np.ndarray
    nearest: np.ndarray
    normal: np.ndarray


@dataclasses.dataclass(frozen=True)
class MassProperties:
    """mass kg, volume m³, centre of mass (3,) m, inertia (3, 3) about the centre of mass, kg m²."""

    mass: float
    volume: float
    center_of_mass: np.ndarray
    inertia: np.ndarray


@dataclasses.dataclass(frozen=True)
class CloudGeometryConfig:
    """How a point cloud becomes geometry (:meth:`ObjectGeometry.from_cloud`).

    Attributes:
        normal_neighbours: neighbours for PCA normals.
        voxel_pitch_m: voxel size of the solid reconstruction; ``None``: from the point spacing
            (1.2 × the 90th percentile of neighbour distances), at least extent / 40 and 2.5 mm.
        max_pieces: number of convex pieces (k-means clusters of the solid voxels).
        seed: k-means seed.
        orientation_dilations: dilations that close the voxel shell that orients the normals
            (then filled and eroded back as many times). 1 (default): the solid's own, which
            leaves 20-45 % of the normals of a randomly sampled primitive's 2048 points pointing
            in (22 % over the 65 validation objects); 2: none of a primitive's (8.5 % over the
            65, mostly on blobs). 2 planned no better (docs/objects.md), so 1 stays the default.
    """

    normal_neighbours: int = 16
    voxel_pitch_m: float | None = None
    max_pieces: int = 24
    seed: int = 0
    orientation_dilations: int = 1

    def __post_init__(self):
        if self.normal_neighbours < 5:
            raise InvalidConfig("normal_neighbours must be at least 5")
        if self.voxel_pitch_m is not None and not 5e-4 <= self.voxel_pitch_m <= 0.05:
            raise InvalidConfig(f"voxel_pitch_m must be in [0.0005, 0.05] m; got {self.voxel_pitch_m}")
        if self.max_pieces < 1:
            raise InvalidConfig("max_pieces must be at least 1")
        if not 1 <= self.orientation_dilations <= 4:
            raise InvalidConfig(f"orientation_dilations must be in 1..4; got {self.orientation_dilations}")


MAX_MESH_EXTENT_M = 1.0  # as for clouds: a larger object is not graspable, and usually millimetres


def load_mesh(mesh_or_path) -> trimesh.Trimesh:
    """A trimesh from a path (any format trimesh reads) or a Trimesh; raises InvalidMesh.

    Refused: unreadable files, meshes without faces, non-finite vertices, and meshes larger than
    ``MAX_MESH_EXTENT_M`` (meshes are in metres). Messages name the file.
    """
    if isinstance(mesh_or_path, trimesh.Trimesh):
        mesh, label = mesh_or_path.copy(), "mesh"
    else:
        path = pathlib.Path(mesh_or_path)
        label = str(path)
        if not path.is_file():
            raise InvalidMesh(f"{path}: no such mesh file")
        try:
            # process=False: merging near-duplicate vertices can break a watertight mesh
            mesh = trimesh.load(path, force="mesh", process=False)
        except ImportError:  # trimesh reaches for an optional decoder when the bytes are no mesh it knows
            raise InvalidMesh(f"{path}: not a mesh file trimesh can read (its content is not valid {path.suffix or 'mesh'} data)") from None
        except Exception as e:  # trimesh raises many types for unreadable files
            raise InvalidMesh(f"{path}: cannot read a mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InvalidMesh(f"{label}: mesh has no faces")
    if not np.isfinite(mesh.vertices).all():
        raise InvalidMesh(f"{label}: mesh has NaN or inf vertices")
    extent = float(np.max(mesh.vertices.max(0) - mesh.vertices.min(0)))
    if extent > MAX_MESH_EXTENT_M:
        raise InvalidMesh(
            f"{label}: mesh spans {extent:.3g} m, more than the {MAX_MESH_EXTENT_M} m of any graspable object; "
            "is it in millimetres? Meshes are in metres (scale it, e.g. mesh.apply_scale(0.001))"
        )
    return mesh


class ObjectGeometry:
    """Geometry of one object in its own frame (see the module docstring).

    Attributes:
        name: a label.
        mesh: the (watertight) mesh, or ``None`` for geometry built from a cloud.
        pieces: convex pieces (list of :class:`ConvexPiece`).
        surface_points, surface_normals: (M, 3) surface samples and outward unit normals.
        spacing: typical distance between neighbouring surface samples, m.
        conservative: for cloud geometry: a point inside any piece reads inside (negative).
        timings: seconds spent in each construction step.
        support: a :class:`optigrasp.support.SupportPlane` the hand must stay above (the table
            the object stands on), or ``None``; see :meth:`with_support`.
    """

    def __init__(self, name, mesh, pieces, surface_points, surface_normals, conservative=False, timings=None, spacing=None):
        self.name = name
        self.mesh = mesh
        self.pieces = list(pieces)
        self.surface_points = np.asarray(surface_points, dtype=float)
        self.surface_normals = np.asarray(surface_normals, dtype=float)
        for arr in (self.surface_points, self.surface_normals):
            arr.setflags(write=False)
        self.conservative = conservative
        self.timings = dict(timings or {})
        self.support = None
        # sliding-midpoint splits, node boxes not shrunk to their points: the same neighbours,
        # found 2–3× faster for the refinement's queries (hand points a few cm off the surface)
        self._tree = cKDTree(self.surface_points, balanced_tree=False, compact_nodes=False)
        if spacing is None:  # without an independent sample: twice the median neighbour distance
            nn, _ = self._tree.query(self.surface_points, k=2)
            spacing = 2.0 * float(np.median(nn[:, 1]))
        self.spacing = float(spacing)
        lo = np.min([p.vertices.min(0) for p in self.pieces], axis=0)
        hi = np.max([p.vertices.max(0) for p in self.pieces], axis=0)
        self.bounds = np.stack([np.minimum(lo, self.surface_points.min(0)), np.maximum(hi, self.surface_points.max(0))])
        self._piece_lo = np.array([p.vertices.min(0) for p in self.pieces])
        self._piece_hi = np.array([p.vertices.max(0) for p in self.pieces])
        # every piece's halfspaces stacked, for one product per query (:meth:`piece_face_bounds`)
        self._faces = np.concatenate([p.equations for p in self.pieces])
        self._face_start = np.cumsum([0] + [len(p.equations) for p in self.pieces[:-1]])

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_mesh(cls, mesh_or_path, name: str | None = None, coacd: CoacdConfig | None = None, n_surface: int = 20000, seed: int = 0) -> "ObjectGeometry":
        """Geometry of a mesh (a path or a ``trimesh.Trimesh``), in the mesh's frame.

        The mesh must be watertight; holes trimesh can fill are filled. Convex pieces come from
        coacd through the content-hash cache (:mod:`optigrasp.convex`).
        """
        timings = {}
        t0 = time.perf_counter()
        mesh = load_mesh(mesh_or_path)
        label = name or (str(mesh_or_path) if not isinstance(mesh_or_path, trimesh.Trimesh) else "mesh")
        if not mesh.is_watertight:
            mesh.merge_vertices()
            trimesh.repair.fill_holes(mesh)
            trimesh.repair.fix_normals(mesh)
            if not mesh.is_watertight:
                raise InvalidMesh(
                    f"{label}: mesh is not watertight and trimesh cannot repair it; "
                    "an object needs a closed surface (repair it, or build geometry from its points with from_cloud)"
                )
        if mesh.volume <= 0:
            trimesh.repair.fix_inversion(mesh)
        if mesh.volume <= 0:
            raise InvalidMesh(f"{label}: mesh encloses no volume")
        timings["load"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pieces = [ConvexPiece.from_points(v) for v in decompose(mesh, coacd)]
        timings["convex_pieces"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        points, face = trimesh.sample.sample_surface(mesh, n_surface, seed=seed)
        # h: 99th percentile of the distance from a surface point to its nearest sample
        probe, _ = trimesh.sample.sample_surface(mesh, 2000, seed=seed + 1)
        spacing = float(np.percentile(cKDTree(points).query(probe)[0], 99))
        timings["surface_samples"] = time.perf_counter() - t0
        if name is None and not isinstance(mesh_or_path, trimesh.Trimesh):
            name = pathlib.Path(mesh_or_path).stem
        return cls(name or "mesh", mesh, pieces, points, mesh.face_normals[face], timings=timings, spacing=spacing)

    @classmethod
    def from_cloud(cls, points, viewpoint=None, config: CloudGeometryConfig | None = None, name: str = "cloud") -> "ObjectGeometry":
        """Geometry from a point cloud alone (no mesh).

        Solid reconstruction: the cloud's voxels (pitch ``voxel_pitch_m``), closed by one dilation,
        interior cavities filled, eroded back (keeping every occupied voxel). Convex pieces are
        hulls of k-means clusters of solid voxel centres plus the cloud points they hold, so a
        hand link inside the cloud's volume reads inside (conservative). Normals: PCA over
        neighbours, oriented out of the solid (toward ``viewpoint`` for a single view when given);
        where one dilation leaves the shell open, the solid is that shell and a share of them
        point in (``CloudGeometryConfig.orientation_dilations``).
        """
        config = config or CloudGeometryConfig()
        world_pts, axes, centre, pts, pitch, origin, solid, normals, timings = _cloud_solid_and_normals(points, viewpoint, config)

        t0 = time.perf_counter()
        centres = origin + (np.argwhere(solid) + 0.5) * pitch
        n_clusters = int(max(1, min(config.max_pieces, len(centres) // 8)))
        if n_clusters > 1:
            _, labels = kmeans2(centres, n_clusters, seed=np.random.default_rng(config.seed), minit="++", iter=20)
        else:
            labels = np.zeros(len(centres), dtype=int)
        _, near = cKDTree(centres).query(pts)
        point_labels = labels[near]
        solid_idx = np.argwhere(solid)
        label_grid = np.full(solid.shape, -1)
        label_grid[tuple(solid_idx.T)] = labels
        pieces = []
        for c in np.unique(labels):
            # a cluster's hull spans its voxels grown by one (within the solid), so that
            # neighbouring pieces overlap and leave no gap inside the volume; grown in the
            # cluster's box widened by one voxel, which holds all of the growth (the same
            # voxels, in the same order, as growing it in the whole grid, at a fraction of the cost)
            own = solid_idx[labels == c]
            lo, hi = np.maximum(own.min(0) - 1, 0), np.minimum(own.max(0) + 2, solid.shape)
            box = tuple(slice(a, b) for a, b in zip(lo, hi))
            grown = ndimage.binary_dilation(label_grid[box] == c, iterations=1) & solid[box]
            members = np.concatenate([origin + (np.argwhere(grown) + lo + 0.5) * pitch, pts[point_labels == c]])
            try:
                hull = ConvexHull(members)
                piece_pts = hull.points[hull.vertices]
            except (QhullError, ValueError):  # a flat or tiny cluster: fatten it by half a voxel
                jitter = np.array([[dx, dy, dz] for dx in (-1, 1) for dy in (-1, 1) for dz in (-1, 1)]) * pitch / 2
                piece_pts = (members[:, None] + jitter[None]).reshape(-1, 3)
            pieces.append(ConvexPiece.from_points(piece_pts @ axes.T + centre))
        timings["convex_pieces"] = time.perf_counter() - t0
        geometry = cls(name, None, pieces, world_pts, normals @ axes.T, conservative=True, timings=timings)
        geometry.voxel_pitch = pitch
        return geometry

    # ------------------------------------------------------------------ queries

    def query(self, points) -> SurfaceQuery:
        """Signed distance, nearest surface point and outward normal for (N, 3) query points."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        dist_k, idx_k = self._tree.query(p, k=_SIGN_NEIGHBOURS)
        i = idx_k[:, 0]
        s, n = self.surface_points[i], self.surface_normals[i]
        v = p - s
        normal_part = np.einsum("ij,ij->i", v, n)
        tangential = v - normal_part[:, None] * n
        t_norm = np.linalg.norm(tangential, axis=1)
        excess = np.maximum(0.0, t_norm - self.spacing)
        magnitude = np.sqrt(normal_part**2 + excess**2)
        # The sign votes over the nearest samples, weighted by closeness: near an edge the
        # nearest sample may lie on a face seen edge-on (normal part ~0), its neighbour not.
        votes = np.einsum("nkj,nkj->nk", p[:, None] - self.surface_points[idx_k], self.surface_normals[idx_k])
        sign = np.where(np.sum(votes / (dist_k + self.spacing), axis=1) < 0, -1.0, 1.0)
        if self.conservative:  # cloud geometry: inside the pieces reads inside
            sign = np.where(self.contains(p), -1.0, sign)
        else:  # mesh geometry: the pieces cover the mesh, so outside them is outside (thin spikes
            neg = np.flatnonzero(sign < 0)  # can mislead the vote far from the surface)
            if len(neg):
                sign[neg[~self.contains(p[neg])]] = 1.0
        # nearest point: the query's foot on the sample's tangent plane, kept within h of s
        nearest = s + tangential * (1.0 - excess / np.maximum(t_norm, 1e-300))[:, None]
        return SurfaceQuery(distance=sign * magnitude, nearest=nearest, normal=n)

    def contains(self, points, tol: float = 0.0) -> np.ndarray:
        """(N,) True where points lie inside some convex piece (within ``tol`` m)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if len(p) <= _STACKED_CONTAINS:
            # a point is inside a piece where its largest halfspace value is ≤ tol: all pieces'
            # halfspaces in one product (the refinement asks about ~50 points at a time, where a
            # product per piece spends most of its time in numpy's per-call cost)
            if not len(p):
                return np.zeros(0, dtype=bool)
            return np.any(self.piece_face_bounds(p) <= tol, axis=1)
        inside = np.zeros(len(p), dtype=bool)
        # a piece is tested only on the points not yet found inside and within its bounding box
        # (grown by tol, and by 1 nm against rounding; with tol > 0 the grown halfspaces reach
        # farther than tol past sharp corners, so every point is tested then)
        margin = 1e-9 + tol
        for k, piece in enumerate(self.pieces):
            test = ~inside
            if tol <= 0:
                test &= np.all((p >= self._piece_lo[k] - margin) & (p <= self._piece_hi[k] + margin), axis=1)
            idx = np.flatnonzero(test)
            if len(idx):
                inside[idx] = piece.contains(p[idx], tol)
        return inside

    def piece_box_distances(self, points) -> np.ndarray:
        """(..., P) Euclidean distance of each point (..., 3) to each convex piece's bounding box
        (0 inside): a lower bound of its distance to the piece."""
        c = np.asarray(points, dtype=float)[..., None, :]
        gap = np.maximum(0.0, np.maximum(self._piece_lo - c, c - self._piece_hi))
        return np.sqrt(np.einsum("...i,...i->...", gap, gap))

    def piece_face_bounds(self, points) -> np.ndarray:
        """(N, P) lower bounds of the signed distance of each point (N, 3) to each convex piece:
        its largest halfspace value (the distance to the plane of the face it lies farthest
        outside of; inside, minus the distance to the nearest face's plane, the exact depth)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        return np.maximum.reduceat(p @ self._faces[:, :3].T + self._faces[:, 3], self._face_start, axis=1)

    def box_box_distances(self, lo, hi) -> np.ndarray:
        """(G, P) Euclidean distance of each axis-aligned box [lo, hi] ((G, 3) each) to each
        convex piece's bounding box (0 where they overlap): a lower bound of the distance of
        anything inside the box to the piece."""
        lo, hi = np.asarray(lo, dtype=float)[:, None], np.asarray(hi, dtype=float)[:, None]
        gap = np.maximum(0.0, np.maximum(self._piece_lo - hi, lo - self._piece_hi))
        return np.sqrt(np.einsum("gpi,gpi->gp", gap, gap))

    def shape_distance(self, shape, T: np.ndarray, reach: float, cutoff: float = np.inf, witness: bool = True, bounds=None):
        """Smallest signed distance of a coal ``shape`` at pose ``T`` to the convex pieces.

        Pieces whose bounding box is farther than ``reach`` (the shape's bounding radius about its
        origin) plus ``cutoff`` from the shape's origin are skipped, and so are those that cannot
        beat the best distance found (nearest boxes first). Returns (distance m, point on the
        shape, point on the object, unit normal from shape to object, piece index), or
        (inf, None, None, None, -1) when every piece was skipped. ``witness=False``:
        the distance and piece only (points and normal None), the same distance in less time.
        ``bounds``: (P,) lower bounds of the distances to the pieces, in place of the box
        distances less ``reach`` (any valid bounds give the same distance; tighter ones skip more).
        """
        bound = self.piece_box_distances(T[:3, 3]) - reach if bounds is None else bounds
        best = (np.inf, None, None, None, -1)
        if not bound.min(initial=np.inf) <= cutoff:  # every piece is beyond the cutoff
            return best
        order = np.argsort(bound)
        Tc = None
        for k in order:
            if bound[k] > cutoff or bound[k] >= best[0]:
                break
            Tc = coal_transform(T) if Tc is None else Tc
            if witness:
                d, p1, p2, n = signed_distance(shape, Tc, self.pieces[k].shape, IDENTITY)
            else:
                d, p1, p2, n = signed_distance_value(shape, Tc, self.pieces[k].shape, IDENTITY), None, None, None
            if d < best[0]:
                best = (d, p1, p2, n, int(k))
        return best

    def sample(self, n: int = 2048) -> np.ndarray:
        """(n, 3) surface points by farthest point sampling of the surface samples (deterministic).

        The candidates are the first 4n surface samples (they are uniformly random already), which
        keeps the sampling O(n²) instead of O(n · samples).
        """
        candidates = self.surface_points[: max(4 * n, 1)]
        return candidates[farthest_point_sampling(candidates, n)]

    @property
    def extent(self) -> float:
        """Largest side of the bounding box, m."""
        return float((self.bounds[1] - self.bounds[0]).max())

    @property
    def pieces_volume(self) -> float:
        """Sum of the pieces' volumes (overlaps counted twice, as a simulator does), m³."""
        return float(sum(p.volume for p in self.pieces))

    def mass_properties(self, mass: float = 0.1) -> MassProperties:
        """Mass properties at uniform density giving ``mass`` kg (from the mesh, else the pieces)."""
        if self.mesh is not None:
            volume = float(self.mesh.volume)
            props = self.mesh.mass_properties
            com, inertia = np.asarray(props["center_mass"]), np.asarray(props["inertia"]) * (mass / volume) / props["density"]
        else:
            meshes = [trimesh.Trimesh(p.vertices, ConvexHull(p.vertices).simplices).convex_hull for p in self.pieces]
            volume = float(sum(m.volume for m in meshes))
            com = sum(m.volume * m.center_mass for m in meshes) / volume
            inertia = np.zeros((3, 3))
            for m in meshes:
                m_i = mass * m.volume / volume
                d = m.center_mass - com
                inertia += m.moment_inertia * m_i / m.volume + m_i * (d @ d * np.eye(3) - np.outer(d, d))
        return MassProperties(mass=mass, volume=volume, center_of_mass=com, inertia=inertia)

    def transformed(self, T: np.ndarray) -> "ObjectGeometry":
        """The same geometry moved rigidly by the 4×4 transform ``T``."""
        T = np.asarray(T, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        mesh = None
        if self.mesh is not None:
            mesh = self.mesh.copy()
            mesh.apply_transform(T)
        pieces = [ConvexPiece.from_points(p.vertices @ R.T + t) for p in self.pieces]
        g = ObjectGeometry(self.name, mesh, pieces, self.surface_points @ R.T + t, self.surface_normals @ R.T, self.conservative, self.timings, self.spacing)
        if hasattr(self, "voxel_pitch"):
            g.voxel_pitch = self.voxel_pitch
        g.support = self.support.transformed(T) if self.support is not None else None
        return g

    def with_support(self, plane) -> "ObjectGeometry":
        """This geometry standing on ``plane`` (a :class:`optigrasp.support.SupportPlane`, or
        ``None`` for none): the refinement keeps the hand above it. The pieces and samples are
        shared, not copied."""
        from optigrasp.support import SupportPlane

        if plane is not None and not isinstance(plane, SupportPlane):
            raise InvalidConfig(f"a support plane is a SupportPlane (SupportPlane.from_coefficients((a, b, c, d))); got {type(plane).__name__}")
        g = object.__new__(ObjectGeometry)
        g.__dict__.update(self.__dict__)
        g.support = plane
        return g

    def scaled(self, factor: float) -> "ObjectGeometry":
        """The same geometry ``factor`` times as large about the frame's origin (the convex
        pieces a decomposition of the scaled mesh would give, as coacd works on a normalised mesh)."""
        if not (isinstance(factor, (int, float)) and 0.1 <= factor <= 10):
            raise InvalidConfig(f"a geometry's scale factor must be a number in [0.1, 10]; got {factor!r}")
        f = float(factor)
        mesh = None
        if self.mesh is not None:
            mesh = self.mesh.copy()
            mesh.apply_scale(f)
        pieces = [ConvexPiece.from_points(p.vertices * f) for p in self.pieces]
        g = ObjectGeometry(self.name, mesh, pieces, self.surface_points * f, self.surface_normals, self.conservative, self.timings, self.spacing * f)
        if hasattr(self, "voxel_pitch"):
            g.voxel_pitch = self.voxel_pitch * f
        g.support = self.support.scaled(f) if self.support is not None else None
        return g


def _cloud_solid_and_normals(points, viewpoint, config: CloudGeometryConfig):
    """The first two steps of :meth:`ObjectGeometry.from_cloud`: the validated points, the cloud's
    principal frame (axes, centre), the points in it, the voxel pitch and origin, the solid, the
    oriented normals (principal frame) and the timings."""
    timings = {}
    t0 = time.perf_counter()
    cloud = PointCloud(points)
    world_pts = cloud.points
    # Work in the cloud's principal frame (axes signed by the third moment), so that a
    # rigidly moved cloud gets the same voxels, clusters and pieces, moved.
    frame = principal_frame(world_pts)
    axes, centre = frame[:3, :3], frame[:3, 3]
    # rounded to 1 nm so that float noise of the rotation cannot change a later decision
    pts = np.round((world_pts - centre) @ axes, 9)
    extent = float((pts.max(0) - pts.min(0)).max())
    if config.voxel_pitch_m is None:
        # The shell of occupied voxels must close after one dilation: the pitch follows the
        # gaps between neighbouring points (90th percentile), at least extent / 40.
        nn, _ = cKDTree(pts).query(pts, k=2)
        pitch = max(extent / 40.0, 1.2 * float(np.percentile(nn[:, 1], 90)), 0.0025)
    else:
        pitch = config.voxel_pitch_m
    origin = pts.min(0) - 2.5 * pitch  # the extreme points sit mid-voxel, not on a boundary
    idx = np.floor((pts - origin) / pitch).astype(int)
    shape = idx.max(0) + 4
    occ = np.zeros(shape, dtype=bool)
    occ[tuple(idx.T)] = True
    closed = ndimage.binary_dilation(occ, iterations=1)
    filled = ndimage.binary_fill_holes(closed)
    solid = ndimage.binary_erosion(filled, iterations=1) | occ
    timings["solid"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    k = min(config.normal_neighbours, len(pts) - 1)
    _, nbr = cKDTree(pts).query(pts, k=k + 1)
    nb = pts[nbr] - pts[nbr].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    if viewpoint is not None:
        view = (np.asarray(viewpoint, dtype=float) - centre) @ axes
        flip = np.einsum("ij,ij->i", normals, view - pts) < 0
    else:
        # Orientation asks which side of a point is the solid's, so it needs a solid whose inside
        # is filled. One dilation leaves the shell of a 2048-point random sample open where the
        # points leave holes wider than their neighbour distances (the fill then adds nothing:
        # spheres, boxes, cylinders keep a fifth of their volume), and the normals point in at
        # 20-45 % of their points; a shell closed by ``orientation_dilations`` = 2 orients them
        # (docs/objects.md). The planner's defaults were chosen with the solid's own (1).
        inner = solid
        if config.orientation_dilations > 1:
            k = config.orientation_dilations
            grid = np.pad(occ, k)
            closed_k = ndimage.binary_dilation(grid, iterations=k)
            inner = (ndimage.binary_erosion(ndimage.binary_fill_holes(closed_k), iterations=k) | grid)[k:-k, k:-k, k:-k]
        soft = ndimage.uniform_filter(inner.astype(float), size=3)
        step = 1.5 * pitch

        def occupancy(q):
            c = (q - origin) / pitch - 0.5
            return ndimage.map_coordinates(soft, c.T, order=1, mode="constant")

        out_plus, out_minus = occupancy(pts + step * normals), occupancy(pts - step * normals)
        undecided = np.abs(out_plus - out_minus) < 1e-3
        flip = np.where(undecided, np.einsum("ij,ij->i", normals, pts) < 0, out_plus > out_minus)
    normals[flip] *= -1
    timings["normals"] = time.perf_counter() - t0
    return world_pts, axes, centre, pts, pitch, origin, solid, normals, timings


def cloud_normals(points, viewpoint=None, config: CloudGeometryConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(points, outward unit normals) of a cloud, exactly as :meth:`ObjectGeometry.from_cloud`
    gives them as ``surface_points`` and ``surface_normals``, without building its convex pieces
    (the costlier half)."""
    world_pts, axes, _, _, _, _, _, normals, _ = _cloud_solid_and_normals(points, viewpoint, config or CloudGeometryConfig())
    return world_pts, normals @ axes.T
