"""Linearization of the refinement problem at the current grasp, from exact geometry.

At the current wrist pose and joints:

- every contact candidate gets its nearest object surface point and outward normal
  (``ObjectGeometry.query``), so dᵢ(x) = nᵢᵀ(pᵢ(x) − sᵢ) is exact at the point and first-order
  accurate nearby;
- every collision geom gets the separating planes of its nearest object pieces (coal signed
  distance, witness point and normal): the plane through the piece's witness point with the
  normal pointing from the piece to the geom, which all of the geom must stay above;
- with a support plane (``ObjectGeometry.support``, the table under the object) every geom near
  it gets that plane too, with its witness point and key points;
- the closest pairs of non-adjacent links get their witness points, fixed in each link;
- per finger, the pad point (a contact candidate on the fingertip link or its parent) nearest
  the object gets the touch weight.

``exact_check`` recomputes penetration (into the object or below the support plane), self
penetration and contact energy with exact distances, independently of the linear model.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from optigrasp.collision import IDENTITY, coal_transform, signed_distance, signed_distance_value
from optigrasp.errors import InvalidConfig
from optigrasp.rotations import matrix_to_quat, quat_to_matrix, rotvec_to_matrix
from optigrasp.solvers.squeeze import tangents

__all__ = ["GraspState", "Linearizer", "ExactCheck"]


@dataclasses.dataclass(frozen=True)
class GraspState:
    """A grasp as the solver sees it: the prior (t0, R0) and the offsets and joints of x."""

    t0: np.ndarray
    R0: np.ndarray
    dt: np.ndarray
    dw: np.ndarray
    theta: np.ndarray

    # computed once per state (the outer loop reads them many times), read-only
    @functools.cached_property
    def wrist_pos(self) -> np.ndarray:
        return _frozen(self.t0 + self.dt)

    @functools.cached_property
    def wrist_rot(self) -> np.ndarray:
        return _frozen(self.R0 @ rotvec_to_matrix(self.dw))

    @functools.cached_property
    def wrist_quat(self) -> np.ndarray:
        return _frozen(matrix_to_quat(self.wrist_rot))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclasses.dataclass(frozen=True)
class ExactCheck:
    """Exact distances at a grasp: penetration and self penetration depth (m, ≥ 0), contact
    energy (Σ max(0, dᵢ − T), m), distances of the contact candidates (N,) and per-finger pad
    distances."""

    penetration: float
    self_penetration: float
    contact_energy: float
    contact_distance: np.ndarray
    pad_distance: np.ndarray


def self_collision_pairs(hand) -> list[tuple[int, int]]:
    """Pairs of hand geoms (indices into hand.geoms) that MuJoCo would collide and that can meet.

    Of MuJoCo's colliding pairs (different, non-parent-child bodies, not excluded, compatible
    contype/conaffinity), two kinds are left out: pairs on the same finger (joint limits keep a
    finger from folding into itself) and pairs that already overlap with the hand open — they
    overlap by design (Allegro's medial boxes and fingertip capsules by 3 mm) and no motion
    separates them.
    """
    m = hand.mjmodel
    finger_of = {}
    for f, finger in enumerate(hand.fingers):
        for b in finger.bodies:
            finger_of[b] = f
    open_poses = hand.geom_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.clip_joints(hand.open_posture))
    excluded = set(int(s) for s in m.exclude_signature)
    body_id = {i: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name) for i, name in enumerate(hand.body_names)}
    pairs = []
    for a in range(len(hand.geoms)):
        for b in range(a + 1, len(hand.geoms)):
            ga, gb = hand.geoms[a], hand.geoms[b]
            ba, bb = body_id[ga.body], body_id[gb.body]
            if ba == bb or m.body_parentid[ba] == bb or m.body_parentid[bb] == ba:
                continue
            if ((min(ba, bb) << 16) + max(ba, bb)) in excluded or ((ba << 16) + bb) in excluded or ((bb << 16) + ba) in excluded:
                continue
            ca, cb = m.geom_contype[ga.geom_id], m.geom_conaffinity[ga.geom_id]
            da, db = m.geom_contype[gb.geom_id], m.geom_conaffinity[gb.geom_id]
            if not ((ca & db) or (da & cb)):
                continue
            if ga.body in finger_of and finger_of.get(ga.body) == finger_of.get(gb.body):
                continue
            if signed_distance(ga.shape, open_poses[a], gb.shape, open_poses[b])[0] < 0:
                continue
            pairs.append((a, b))
    return pairs


class Linearizer:
    """Computes the parameter vector of a RefineProblem at a grasp, for one object."""

    def __init__(self, problem, obj, share: "Linearizer | None" = None, opposition: float | None = None):
        """``share``: a linearizer of the same hand on the same object (of this problem or
        another), whose geometry memo (kinematics and surface queries, see :meth:`_at`) this one
        shares: a repair or a retry starts where the main solve's exact check left its grasp.
        ``opposition``: the weight of the problem's opposition term (a parameter of the problem;
        None: ``problem.config.lambda_opposition``)."""
        # the same hand model, loaded once or twice (the refiner's cached problems load their own)
        same_hand = share is not None and (share.hand is problem.hand or (share.hand.name, str(share.hand.xml_path)) == (problem.hand.name, str(problem.hand.xml_path)))
        if share is not None and (not same_hand or share.obj is not obj):
            raise InvalidConfig("a linearizer shares its geometry only with one of the same hand and object")
        self.problem, self.obj = problem, obj
        hand = problem.hand
        self.hand = hand
        self.config = problem.config
        self.opposition = float(problem.config.lambda_opposition if opposition is None else opposition)
        self.reach = np.array([float(np.max(np.linalg.norm(g.key_points, axis=1)) + g.radius) for g in hand.geoms])
        # the hand's colliding pairs, as the shared linearizer found them (the same hand model)
        self.pairs = share.pairs if share is not None else self_collision_pairs(hand)
        self._pair_index = np.array(self.pairs, dtype=int).reshape(-1, 2).T
        # per finger with contact candidates: the indices of those that may be its touch point
        self.pad_points = [idx for idx in problem.finger_points if len(idx)]
        self.center = obj.mass_properties().center_of_mass if obj.mesh is not None else obj.surface_points.mean(0)
        self.support = getattr(obj, "support", None)  # a SupportPlane the hand stays above, or None
        # every geom's bounding box in its own frame (key points grown by the radius: the
        # shape lies within), as centre and half extents
        lo = np.array([g.key_points.min(axis=0) - g.radius for g in hand.geoms]).reshape(-1, 3)
        hi = np.array([g.key_points.max(axis=0) + g.radius for g in hand.geoms]).reshape(-1, 3)
        self._box_centre, self._box_half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        self._memo: dict = share._memo if share is not None else {}  # the last grasps' kinematics and surface query (see _at)
        self._slots: dict = {}  # body -> its penetration slot indices
        for c, b in enumerate(problem.pen_slot_body):
            self._slots.setdefault(int(b), []).append(c)

    # ------------------------------------------------------------------ geometry at a grasp

    _MEMO_SIZE = 8

    def _at(self, wrist_pos, wrist_quat, joints, query: bool = True):
        """(body poses, geom poses, contact candidate points, their surface query or None) at a
        grasp.

        The outer loop asks for the same grasp more than once (its exact check, then its
        linearization): the last few are kept, keyed by the exact bytes of the grasp; the surface
        query is made when first asked for.
        """
        t, q, th = (np.asarray(v, dtype=float) for v in (wrist_pos, wrist_quat, joints))
        key = (t.tobytes(), q.tobytes(), th.tobytes())
        hit = self._memo.get(key)
        if hit is None:
            hand = self.hand
            body_T = hand.body_poses(t, q, th)
            c = hand.contact_candidates
            points = np.einsum("nij,nj->ni", body_T[c.body, :3, :3], c.pos) + body_T[c.body, :3, 3]
            hit = [body_T, hand.geom_poses_of(body_T), points, None]
            if len(self._memo) >= self._MEMO_SIZE:
                self._memo.pop(next(iter(self._memo)))  # the oldest
            self._memo[key] = hit
        if query and hit[3] is None:
            hit[3] = self.obj.query(hit[2])
        return tuple(hit)

    def geom_boxes(self, poses, geoms=None) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), (G, 3) each: axis-aligned boxes that contain the geoms at ``poses`` (grown
        by 1 nm against rounding); ``geoms``: the indices of the geoms ``poses`` are of (all)."""
        c, h = (self._box_centre, self._box_half) if geoms is None else (self._box_centre[geoms], self._box_half[geoms])
        R = poses[:, :3, :3]
        centre = np.einsum("gij,gj->gi", R, c) + poses[:, :3, 3]
        half = np.einsum("gij,gj->gi", np.abs(R), h) + 1e-9
        return centre - half, centre + half

    def piece_bounds(self, poses, geoms=None) -> np.ndarray:
        """(G, P) lower bounds of the signed distance of each geom at ``poses`` to each object
        piece: the bounding sphere's, or, where the geom's bounding box is apart from the piece's
        (the distance is positive), the larger of it and the boxes' distance (overlapping boxes
        bound no penetration depth)."""
        reach = self.reach if geoms is None else self.reach[geoms]
        bound = self.obj.piece_box_distances(poses[:, :3, 3]) - reach[:, None]
        apart = self.obj.box_box_distances(*self.geom_boxes(poses, geoms))
        bound = np.where(apart > 0, np.maximum(bound, apart), bound)
        return np.maximum(bound, self.obj.piece_face_bounds(poses[:, :3, 3]) - reach[:, None])

    def _geom_piece_distances(self, poses, cutoff):
        """For every geom: sorted list of (d, witness on geom, witness on piece, normal geom→piece)."""
        out = []
        within = self.piece_bounds(poses) <= cutoff  # (G, P): the pairs that may be closer than the cutoff
        for gi, (geom, T) in enumerate(zip(self.hand.geoms, poses)):
            near = np.flatnonzero(within[gi])
            rows = []
            Tc = coal_transform(T) if len(near) else None
            for k in near:
                d, p1, p2, n = signed_distance(geom.shape, Tc, self.obj.pieces[k].shape, IDENTITY)
                if d < cutoff:
                    rows.append((d, p1, p2, n))
            rows.sort(key=lambda r: r[0])
            out.append(rows)
        return out

    def _support_distances(self, poses, cutoff):
        """(geom index, signed distance, witness on the geom, witness on the plane) of the geoms
        at ``poses`` closer than ``cutoff`` to the support plane; empty without one. A geom whose
        centre stands higher than its reach is not asked."""
        sup = self.support
        if sup is None:
            return []
        height = poses[:, :3, 3] @ sup.normal - sup.offset - self.reach
        rows = []
        for gi in np.flatnonzero(height <= cutoff).tolist():
            d, p1, p2 = sup.geom_distance(self.hand.geoms[gi], poses[gi])
            if d < cutoff:
                rows.append((gi, d, p1, p2))
        return rows

    def _support_min(self, poses, cutoff) -> float:
        """Smallest signed distance of the geoms to the support plane, or inf beyond ``cutoff``."""
        return min((r[1] for r in self._support_distances(poses, cutoff)), default=np.inf)

    def _self_distances(self, poses, cutoff, witness: bool = True, keep: int | None = None):
        """Pairs of ``self.pairs`` closer than ``cutoff``: sorted (d, geom a, geom b, witness on a,
        witness on b, normal a→b); ``witness=False``: the distances only (the rest None);
        ``keep``: the closest ``keep`` pairs only (their witnesses computed for them alone)."""
        rows = []
        if not len(self.pairs):
            return rows
        a_idx, b_idx = self._pair_index
        gap = np.linalg.norm(poses[a_idx, :3, 3] - poses[b_idx, :3, 3], axis=1) - self.reach[a_idx] - self.reach[b_idx]
        lo, hi = self.geom_boxes(poses)  # and the distance of their bounding boxes, a lower bound too
        box_gap = np.maximum(0.0, np.maximum(lo[b_idx] - hi[a_idx], lo[a_idx] - hi[b_idx]))
        near = np.flatnonzero((gap <= cutoff) & (np.sqrt(np.einsum("ki,ki->k", box_gap, box_gap)) <= cutoff))
        coal_poses = {}
        geoms = self.hand.geoms
        for k in near:
            a, b = int(a_idx[k]), int(b_idx[k])
            for g in (a, b):
                if g not in coal_poses:
                    coal_poses[g] = coal_transform(poses[g])
            d = signed_distance_value(geoms[a].shape, coal_poses[a], geoms[b].shape, coal_poses[b])
            if d < cutoff:
                rows.append((d, a, b, None, None, None))
        rows.sort(key=lambda r: r[0])
        if keep is not None:
            rows = rows[:keep]
        if witness:  # the same distance with its witness points (signed_distance_value's contract)
            rows = [(d, a, b, *signed_distance(geoms[a].shape, coal_poses[a], geoms[b].shape, coal_poses[b])[1:]) for d, a, b, *_ in rows]
        return rows

    def parameters(self, state: GraspState, prior: GraspState) -> np.ndarray:
        """The parameter vector of the problem linearized at ``state`` (prior: the initial grasp)."""
        hand, cfg, pr = self.hand, self.config, self.problem
        body_T, poses, points, query = self._at(state.wrist_pos, state.wrist_quat, state.theta)
        dist = query.distance
        touch = np.zeros(len(points))
        for idx in self.pad_points:
            touch[idx[np.argmin(dist[idx])]] = 1.0

        C, nb = pr.n_pen, hand.tree.n_bodies
        # rows (value, body, point in body frame, normal, offset): per (geom, piece) pair the
        # separating plane of the piece (coal witness point and normal; the piece lies behind
        # it) with the geom's witness point — its row is exact to first order — and the geom's
        # key points (box corners, capsule ends), which guard against rotations; ranked by value
        value, body, point, normal, offset = [], [], [], [], []
        for gi, pairs in enumerate(self._geom_piece_distances(poses, cfg.activation_m)):
            if not pairs:
                continue
            geom = hand.geoms[gi]
            Tb = body_T[geom.body]
            R, o = Tb[:3, :3], Tb[:3, 3]
            keys = pr.key_points[gi]
            keys_world = keys @ R.T + o
            # per pair one block of rows: its witness point, then the geom's key points
            d = np.array([r[0] for r in pairs])
            p1, p2 = np.array([r[1] for r in pairs]), np.array([r[2] for r in pairs])
            nrm = -np.array([r[3] for r in pairs])  # from the piece to the geom
            # the products written out, and one matrix-vector product per pair below: the same
            # floating-point operations as per pair (BLAS sums in another order, which reorders
            # rows of equal value and so which planes enter the NLP)
            base = nrm[:, 0] * p2[:, 0] + nrm[:, 1] * p2[:, 1] + nrm[:, 2] * p2[:, 2]
            off = base + float(pr.key_radius[gi])
            P, K = len(pairs), len(keys)
            v, pt = np.empty((P, K + 1)), np.empty((P, K + 1, 3))
            v[:, 0] = d
            for j in range(P):
                v[j, 1:] = keys_world @ nrm[j] - off[j]
            rel = p1 - o  # the witness points in the link's frame, Rᵀ (p − o)
            pt[:, 0], pt[:, 1:] = rel[:, 0:1] * R[0] + rel[:, 1:2] * R[1] + rel[:, 2:3] * R[2], keys
            of = np.empty((P, K + 1))
            of[:, 0], of[:, 1:] = base, off[:, None]
            value.append(v.ravel())
            point.append(pt.reshape(-1, 3))
            normal.append(np.repeat(nrm, K + 1, axis=0))
            offset.append(of.ravel())
            body.append(np.full(v.size, geom.body))
        # the support plane's rows, as a piece's: the geom's witness point and its key points
        # above the plane (its normal and offset are fixed, exact at any pose)
        for gi, d, p1, _ in self._support_distances(poses, cfg.activation_m):
            geom = hand.geoms[gi]
            Tb = body_T[geom.body]
            R, o = Tb[:3, :3], Tb[:3, 3]
            keys = pr.key_points[gi]
            nrm = self.support.normal
            v = np.concatenate([[d], (keys @ R.T + o) @ nrm - self.support.offset - float(pr.key_radius[gi])])
            value.append(v)
            point.append(np.concatenate([(R.T @ (p1 - o))[None], keys]))
            normal.append(np.tile(nrm, (len(v), 1)))
            offset.append(np.concatenate([[self.support.offset], np.full(len(keys), self.support.offset + float(pr.key_radius[gi]))]))
            body.append(np.full(len(v), geom.body))
        pen_point = np.zeros((C, 3))
        pen_normal, pen_offset = np.zeros((C, 3)), np.full(C, -1.0)  # an unused slot: 0 ≥ −1 always holds
        if value:
            value, body, point = np.concatenate(value), np.concatenate(body), np.concatenate(point)
            normal, offset = np.concatenate(normal), np.concatenate(offset)
            order = np.argsort(value, kind="stable")  # most critical rows first
            body_order, cos = body[order], cfg.plane_dedup_cos
            for b, slots in self._slots.items():  # each link fills its own slots, in that order
                slots = list(slots)
                chosen = []  # (point, normal) in the link's slots
                for r in order[body_order == b].tolist():  # the link's rows, most critical first
                    if not slots:
                        break
                    # a link touching many small pieces gets nearly parallel planes for the same
                    # point (within 0.1 mm): the first, the strictest here, stands for them all;
                    # the test reads Python floats (numpy's per-call cost would dominate)
                    pt_r, nm_r = point[r].tolist(), normal[r].tolist()
                    if any(nm_r[0] * n2[0] + nm_r[1] * n2[1] + nm_r[2] * n2[2] > cos
                           and (pt_r[0] - p2[0]) ** 2 + (pt_r[1] - p2[1]) ** 2 + (pt_r[2] - p2[2]) ** 2 < 1e-8 for p2, n2 in chosen):
                        continue
                    c = slots.pop(0)
                    pen_point[c], pen_normal[c], pen_offset[c] = point[r], normal[r], offset[r]
                    chosen.append((pt_r, nm_r))

        # wrench term: per finger its touch point (the candidate nearest the surface), that
        # point's surface normal and tangents; active when within ``wrench_active_m``
        F = pr.n_fingers
        sel, fnorm = np.zeros((F, len(hand.contact_candidates))), np.tile([0.0, 0.0, 1.0], (F, 1))
        t1, t2, active = np.tile([1.0, 0.0, 0.0], (F, 1)), np.tile([0.0, 1.0, 0.0], (F, 1)), np.zeros(F)
        for k, idx in enumerate(pr.finger_points):
            if not len(idx):
                continue
            i = idx[np.argmin(dist[idx])]
            sel[k, i] = 1.0
            fnorm[k] = query.normal[i]
            t1[k], t2[k] = tangents(query.normal[i])
            active[k] = float(dist[i] < cfg.wrench_active_m)
        on = active > 0
        radius = float(np.mean(np.linalg.norm(points[np.argmax(sel[on], axis=1)] - self.center, axis=1))) if on.any() else 0.05
        S = pr.n_self
        values = {
            "finger_select": sel, "finger_normal": fnorm, "finger_t1": t1, "finger_t2": t2, "finger_active": active,
            "torque_radius": max(radius, 0.01), "opposition_weight": self.opposition,
            "t0": prior.t0, "R0": prior.R0, "theta0": prior.theta,
            "surface_point": query.nearest, "surface_normal": query.normal, "touch_weight": touch,
            "object_center": self.center,
            "pen_point": pen_point, "pen_normal": pen_normal, "pen_offset": pen_offset,
            "self_body_a": np.zeros((S, nb)), "self_point_a": np.zeros((S, 3)),
            "self_body_b": np.zeros((S, nb)), "self_point_b": np.zeros((S, 3)),
            "self_normal": np.zeros((S, 3)), "self_active": np.zeros(S),
        }
        if S:
            for j, (d, a, b, p1, p2, n) in enumerate(self._self_distances(poses, cfg.activation_m, keep=S)):
                ba, bb = hand.geoms[a].body, hand.geoms[b].body
                values["self_body_a"][j, ba] = 1.0
                values["self_body_b"][j, bb] = 1.0
                values["self_point_a"][j] = body_T[ba, :3, :3].T @ (p1 - body_T[ba, :3, 3])
                values["self_point_b"][j] = body_T[bb, :3, :3].T @ (p2 - body_T[bb, :3, 3])
                values["self_normal"][j] = n
                values["self_active"][j] = 1.0
        return pr.layout.pack(values)

    def exact_check(self, wrist_pos, wrist_quat, joints) -> ExactCheck:
        """Exact penetration, self penetration and contact energy at a grasp."""
        cfg = self.config
        _, poses, _, query = self._at(wrist_pos, wrist_quat, joints)
        # below the support plane counts as in the object
        pen = max(0.0, -self._min_distance(poses, cutoff=0.0), -self._support_min(poses, cutoff=0.0))
        selfp = self._self_penetration(poses)
        d = query.distance
        pads = np.array([d[idx].min() for idx in self.pad_points])
        return ExactCheck(
            penetration=pen,
            self_penetration=selfp,
            contact_energy=float(np.sum(np.maximum(0.0, d - cfg.contact_threshold_m))),
            contact_distance=d,
            pad_distance=pads,
        )

    def self_penetration(self, wrist_pos, wrist_quat, joints) -> float:
        """Deepest overlap (m, ≥ 0) of two links of ``self.pairs`` (different fingers, or a finger
        and the palm) at a grasp."""
        return self._self_penetration(self._at(wrist_pos, wrist_quat, joints, query=False)[1])

    def _self_penetration(self, poses) -> float:
        rows = self._self_distances(poses, cutoff=0.0, witness=False)  # sorted: the first is the deepest
        return max(0.0, -rows[0][0]) if rows else 0.0

    def min_distance(self, wrist_pos, wrist_quat, joints, cutoff: float = 0.05, support: bool = True) -> float:
        """Smallest signed distance of any hand geom to the object (m; negative: penetration),
        or inf when every geom is farther than ``cutoff``; with ``support`` (and a support plane)
        to the plane as well."""
        poses = self._at(wrist_pos, wrist_quat, joints, query=False)[1]
        d = self._min_distance(poses, cutoff)
        return min(d, self._support_min(poses, cutoff)) if support else d

    def _min_distance(self, poses, cutoff: float, geoms=None) -> float:
        """:meth:`min_distance` of the geoms at ``poses`` (all of them), or of the geoms indexed
        by ``geoms`` only (``poses`` still of every geom)."""
        return float(self._min_distances(poses, cutoff, [np.arange(len(poses)) if geoms is None else geoms])[0])

    def _min_distances(self, poses, cutoff: float, groups) -> np.ndarray:
        """Per group of geom indices (``poses`` of every geom): the smallest signed distance of
        its geoms to the object, or inf when all are farther than ``cutoff``. The lower bounds
        of all groups are computed at once."""
        groups = [np.asarray(g, dtype=int) for g in groups]
        idx = np.concatenate(groups) if groups else np.zeros(0, dtype=int)
        piece_bound = self.piece_bounds(poses[idx], idx)
        out = np.full(len(groups), np.inf)
        start = 0
        for k, g in enumerate(groups):
            bounds = piece_bound[start : start + len(g)]  # the group's rows
            start += len(g)
            bound = bounds.min(axis=1, initial=np.inf)  # lower bounds of the geoms' distances
            best = np.inf
            for i in np.argsort(bound):  # nearest geoms first
                if bound[i] > min(cutoff, best):  # neither this geom nor any after it can count
                    break
                gi = int(g[i])
                # pieces that cannot beat the best distance so far are skipped (nearest first)
                d = self.obj.shape_distance(self.hand.geoms[gi].shape, poses[gi], self.reach[gi], min(cutoff, best), witness=False,
                                            bounds=bounds[i])[0]
                best = min(best, d)
            out[k] = best
        return out


def state_from_grasp(wrist_pos, wrist_quat, joints) -> GraspState:
    return GraspState(t0=np.asarray(wrist_pos, float), R0=quat_to_matrix(np.asarray(wrist_quat, float)),
                      dt=np.zeros(3), dw=np.zeros(3), theta=np.asarray(joints, float))
