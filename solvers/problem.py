"""The refinement NLP of one hand, built once as a parametric CasADi problem.

Decision variables ``x = [δt (3), δω (3), θ (n), s (N), σ (C), σ_self (S), φ (2F)]``: wrist
translation offset, wrist rotation offset (R = R₀·exp(δω), a rotation vector, smooth at zero),
joints, one contact-energy slack per contact candidate, one elastic slack per penetration
and per self-collision slot, and per finger the two tangential components of its contact
force (the wrench term, when ``lambda_wrench`` > 0; bounded by the friction pyramid).

Parameters ``p`` (re-set at every outer iteration, see :mod:`optigrasp.solvers.linearize`):
the prior grasp (t₀, R₀, θ₀); per contact candidate i its nearest surface point sᵢ and outward
normal nᵢ and a touch weight wᵢ; per penetration slot c a key point k_c of a collision geom,
fixed in its link (selected by one-hot body weights), and the separating plane (n_c, b_c) of a
nearby object piece, offset by the geom's radius (each slot belongs to one link); per
self-collision slot a pair of witness
points fixed in two links with their normal and an activity flag. Slots are filled with the
most critical rows at every linearization (the problem has a fixed size; unused slots are
trivially satisfied), which keeps IPOPT's KKT system small.

    minimise   λ_CE Σᵢ sᵢ + λ_touch Σ_f (Σ_{i∈f} wᵢ (dᵢ − gap)/σ_d)² + λ_D (‖δt‖²/σ_t² + ‖δω‖²/σ_ω² + ‖θ−θ₀‖²/σ_θ²) + λ_σ (Σ σ + Σ σ_self)
               + λ_opp ‖Σᵢ wᵢ uᵢ‖² + λ_W (‖Σ_f F_f‖² + ‖Σ_f (p_f − c) × F_f‖²/r²)/f₀²
    subject to sᵢ ≥ dᵢ(x) − T,  sᵢ ≥ 0                           (contact energy, exact slack form)
               n_cᵀ k_c(x) − b_c + σ_c ≥ max(−ε + margin, clearance) (penetration slots)
               a_j (n_jᵀ(p_bj(x) − p_aj(x)) + ε_self − margin) + (1 − a_j) + σ_self,j ≥ 0   (self collision)
               θ_f − ratio θ_l = 0                                (coupled joints)
               θ within limits, σ ≥ 0, and a trust region on (δt, δω, θ)

with dᵢ(x) = nᵢᵀ(pᵢ(x) − sᵢ) the linearized distance of contact candidate i to the surface,
uᵢ the unit direction from the object's centre c to pᵢ(x), and per active finger f its touch
point p_f(x) with force F_f = −f₀ n_f + φ_f,1 t_f,1 + φ_f,2 t_f,2 (n_f, t_f fixed at the
linearization, |φ| ≤ μ f₀/√2), r the mean contact radius.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import casadi as ca
import numpy as np
from tqdm import tqdm

from optigrasp.contacts import farthest_point_sampling
from optigrasp.convex import user_cache_dir
from optigrasp.errors import CompilerUnavailable, InvalidConfig
from optigrasp.kinematics.casadi_fk import body_transforms, rotvec_matrix

from optigrasp.solvers.config import RefineConfig

__all__ = ["RefineProblem", "ParameterLayout"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ParameterLayout:
    """Where each parameter block lives in the flat parameter vector (slices and shapes)."""

    blocks: dict

    def pack(self, values: dict) -> np.ndarray:
        p = np.zeros(self.size)
        for name, (sl, shape) in self.blocks.items():
            p[sl] = np.asarray(values[name], dtype=float).reshape(-1)
        return p

    def unpack(self, p: np.ndarray) -> dict:
        return {name: np.asarray(p[sl]).reshape(shape) for name, (sl, shape) in self.blocks.items()}

    @property
    def size(self) -> int:
        return max(sl.stop for sl, _ in self.blocks.values())


def _layout(spec: list[tuple[str, tuple[int, ...]]]) -> ParameterLayout:
    blocks, start = {}, 0
    for name, shape in spec:
        size = int(np.prod(shape))
        blocks[name] = (slice(start, start + size), shape)
        start += size
    return ParameterLayout(blocks)


class RefineProblem:
    """The symbolic problem and its IPOPT solver for one hand (independent of the object)."""

    def __init__(self, hand, config: RefineConfig | None = None):
        self.hand = hand
        self.config = cfg = config or RefineConfig.for_hand(hand)
        tree = hand.tree
        n, nb = hand.n_joints, tree.n_bodies
        cand = hand.contact_candidates
        # penetration slots belong to bodies: ``penetration_slots_per_body`` for every body with
        # collision geoms, so each row depends on one kinematic chain (sparse derivatives)
        geom_bodies = sorted({g.body for g in hand.geoms})
        self.pen_slot_body = np.repeat(geom_bodies, cfg.penetration_slots_per_body)
        N, G, C, S = len(cand), len(hand.geoms), len(self.pen_slot_body), cfg.self_slots
        if N == 0:
            raise InvalidConfig(f"hand {hand.name!r} has no contact candidate points")
        F = len(hand.fingers)
        # per finger: its contact candidates that may be its touch point (on any of its links,
        # or on its fingertip and distal links only with touch_links="pad")
        self.finger_points = []
        for fg in hand.fingers:
            tips = [b for b in hand.fingertips if b in fg.bodies]
            links = fg.bodies if cfg.touch_links == "finger" else list(set(tips) | {int(tree.parent[b]) for b in tips})
            self.finger_points.append(np.flatnonzero(np.isin(cand.body, list(links))))
        self.n_joints, self.n_contacts, self.n_geoms, self.n_pen, self.n_self, self.n_fingers = n, N, G, C, S, F
        # the tangential force variables exist only when the wrench term is on
        W = 2 * F if cfg.lambda_wrench > 0 else 0
        self.n_friction = W

        # key points of every geom, in its body frame (a subsample of the hull for mesh geoms)
        self.key_points, self.key_radius = [], np.array([g.radius for g in hand.geoms])
        for g in hand.geoms:
            keys = g.key_points
            if len(keys) > cfg.max_key_points:
                keys = keys[farthest_point_sampling(keys, cfg.max_key_points)]
            self.key_points.append(keys @ g.rot.T + g.pos)

        self.layout = _layout(
            [
                ("t0", (3,)), ("R0", (3, 3)), ("theta0", (n,)),
                ("surface_point", (N, 3)), ("surface_normal", (N, 3)), ("touch_weight", (N,)), ("object_center", (3,)),
                ("pen_point", (C, 3)), ("pen_normal", (C, 3)), ("pen_offset", (C,)),
                ("self_body_a", (S, nb)), ("self_point_a", (S, 3)), ("self_body_b", (S, nb)), ("self_point_b", (S, 3)),
                ("self_normal", (S, 3)), ("self_active", (S,)),
                ("finger_select", (F, N)), ("finger_normal", (F, 3)), ("finger_t1", (F, 3)), ("finger_t2", (F, 3)),
                ("finger_active", (F,)), ("torque_radius", (1,)), ("opposition_weight", (1,)),
            ]
        )
        self.nx = 6 + n + N + C + S + W
        x = ca.SX.sym("x", self.nx)
        p = ca.SX.sym("p", self.layout.size)
        P = {name: p[sl] for name, (sl, _) in self.layout.blocks.items()}
        dt, dw, th = x[0:3], x[3:6], x[6 : 6 + n]
        s_ce, sig = x[6 + n : 6 + n + N], x[6 + n + N : 6 + n + N + C]
        sig_self = x[6 + n + N + C : 6 + n + N + C + S]
        friction = x[6 + n + N + C + S :]  # per finger: tangential force components (α, β)
        R0 = ca.reshape(P["R0"], 3, 3).T  # the layout stores R0 row-major
        R = R0 @ rotvec_matrix(dw)
        t = P["t0"] + dt
        bodies = body_transforms(tree, R, t, th)

        def world(b, local):
            Rb, tb = bodies[b]
            return tb + Rb @ local

        # contact candidates and their linearized distances
        sp = ca.reshape(P["surface_point"], 3, N).T
        sn = ca.reshape(P["surface_normal"], 3, N).T
        pts = [world(int(cand.body[i]), ca.DM(cand.pos[i])) for i in range(N)]
        d = ca.vertcat(*[ca.dot(sn[i, :].T, pts[i] - sp[i, :].T) for i in range(N)])
        self._d = d

        # objective terms
        theta0 = P["theta0"]
        energy = ca.sum1(s_ce)
        # the touch weights select one candidate per finger (0 or 1, see the linearizer): the
        # term squares each finger's weighted gap, which for such weights is Σᵢ wᵢ ((dᵢ − gap)/σ)²,
        # with F outer products in its Hessian instead of N
        touch = sum(((sum(P["touch_weight"][int(i)] * (d[int(i)] - cfg.touch_gap_m) for i in idx) / cfg.touch_scale_m) ** 2
                    for idx in self.finger_points if len(idx)), ca.SX(0))
        proximity = (
            ca.sumsqr(dt) / cfg.proximity_scale_m**2
            + ca.sumsqr(dw) / cfg.proximity_scale_rad**2
            + ca.sumsqr(th - theta0) / cfg.proximity_scale_rad**2
        )
        slack = ca.sum1(sig) + ca.sum1(sig_self)
        # opposition: the directions from the object's centre to the touching contacts balance
        # (the force balance of unit normal forces with normals approximated radially); the
        # touch weights select one point per finger, so the sum runs over each finger's own
        # candidates (one normalization per finger keeps the Hessian small)
        oc = P["object_center"]
        tw = P["touch_weight"]

        def weighted_point(weights, idx):
            # Σᵢ wᵢ pᵢ(x) over candidates idx, summed per link first (Σ wᵢ t_b + R_b Σ wᵢ cᵢ):
            # the same sum, with a link's kinematics entering once rather than once per point
            out = ca.SX.zeros(3, 1)
            for b in np.unique(cand.body[idx]):
                on_b = [int(i) for i in idx if cand.body[i] == b]
                Rb, tb = bodies[int(b)]
                out += sum(weights[i] for i in on_b) * tb + Rb @ sum(weights[i] * ca.DM(cand.pos[i]) for i in on_b)
            return out

        balance = ca.SX.zeros(3, 1)
        for idx in self.finger_points:
            if len(idx):
                wk = sum(tw[int(i)] for i in idx)
                rk = weighted_point(tw, idx) - wk * oc
                balance += wk * rk / ca.sqrt(ca.sumsqr(rk) + 1e-6)
        # its weight is a parameter (the linearizer's ``opposition``), not RefineConfig.lambda_opposition:
        # the refinement's retries at other weights solve the same compiled problem
        opposition = ca.sumsqr(balance)
        # wrench: each active finger pushes at its touch point with f_min along the inward
        # normal plus a tangential force in its friction cone (bounds on α, β); the net force
        # and torque (about the object's centre, divided by the contact radius) should vanish
        sel = ca.reshape(P["finger_select"], N, F).T
        fn = ca.reshape(P["finger_normal"], 3, F).T
        ft1 = ca.reshape(P["finger_t1"], 3, F).T
        ft2 = ca.reshape(P["finger_t2"], 3, F).T
        net_f, net_tau = ca.SX.zeros(3, 1), ca.SX.zeros(3, 1)
        for k in range(F):
            pk = weighted_point(sel[k, :], self.finger_points[k]) if len(self.finger_points[k]) else ca.SX.zeros(3, 1)
            fk = -cfg.wrench_force_n * fn[k, :].T
            if W:
                fk += friction[2 * k] * ft1[k, :].T + friction[2 * k + 1] * ft2[k, :].T
            fk = P["finger_active"][k] * fk
            net_f += fk
            net_tau += ca.cross(pk - oc, fk)
        wrench = (ca.sumsqr(net_f) + ca.sumsqr(net_tau) / P["torque_radius"] ** 2) / cfg.wrench_force_n**2
        f = (cfg.lambda_ce * energy + cfg.lambda_touch * touch + cfg.lambda_d * proximity + cfg.lambda_slack * slack
             + P["opposition_weight"][0] * opposition + cfg.lambda_wrench * wrench)

        # constraints: contact-energy slacks, penetration planes, self collision, couplings
        g_ce = s_ce - d  # >= -T
        # penetration slots: a key point fixed in the slot's link, above a plane
        lpen = ca.reshape(P["pen_point"], 3, C).T
        npen = ca.reshape(P["pen_normal"], 3, C).T
        g_pen = []
        for c in range(C):
            v = world(int(self.pen_slot_body[c]), lpen[c, :].T)
            g_pen.append(ca.dot(npen[c, :].T, v) - P["pen_offset"][c] + sig[c])
        g_self = []
        wa = ca.reshape(P["self_body_a"], nb, S).T
        wb = ca.reshape(P["self_body_b"], nb, S).T
        la = ca.reshape(P["self_point_a"], 3, S).T
        lb = ca.reshape(P["self_point_b"], 3, S).T
        nrm = ca.reshape(P["self_normal"], 3, S).T
        for j in range(S):
            # p_b − p_a of the two witness points (one-hot body weights) as one sum over the
            # links rather than two: a third fewer instructions in the constraint Jacobian
            rel = sum((wb[j, b] - wa[j, b]) * bodies[b][1] + bodies[b][0] @ (wb[j, b] * lb[j, :].T - wa[j, b] * la[j, :].T) for b in range(nb))
            # an inactive slot reads 1 ≥ 0: a constant row exactly at its bound stalls IPOPT
            act = P["self_active"][j]
            g_self.append(act * (ca.dot(nrm[j, :].T, rel) + cfg.self_epsilon_m - cfg.solver_margin_m) + (1 - act) + sig_self[j])
        g_couple = [th[c.follower] - c.ratio * th[c.leader] for c in hand.couplings]

        self.rows = {}
        parts, lbg, ubg = [], [], []
        for name, rows, lo, hi in (
            ("contact_energy", [g_ce], -cfg.contact_threshold_m, np.inf),
            ("penetration", g_pen, max(-cfg.epsilon_m + cfg.solver_margin_m, cfg.grasp_clearance_m), np.inf),
            ("self_collision", g_self, 0.0, np.inf),
            ("coupling", g_couple, 0.0, 0.0),
        ):
            expr = ca.vertcat(*rows) if rows else ca.SX(0, 1)
            start = sum(int(e.numel()) for e in parts)
            self.rows[name] = slice(start, start + int(expr.numel()))
            parts.append(expr)
            lbg.append(np.full(int(expr.numel()), lo))
            ubg.append(np.full(int(expr.numel()), hi))
        g = ca.vertcat(*parts)
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self._lbg_dm, self._ubg_dm = ca.DM(self.lbg.tolist()), ca.DM(self.ubg.tolist())  # passed to every solve
        self.ng = int(g.numel())

        # term functions, for inspection and derivative tests
        self.x_sym, self.p_sym = x, p
        self.terms = {
            "contact_energy": ca.Function("contact_energy", [x, p], [energy]),
            "contact_distance": ca.Function("contact_distance", [x, p], [d]),
            "touch": ca.Function("touch", [x, p], [touch]),
            "proximity": ca.Function("proximity", [x, p], [proximity]),
            "slack": ca.Function("slack", [x, p], [slack]),
            "opposition": ca.Function("opposition", [x, p], [opposition]),
            "wrench": ca.Function("wrench", [x, p], [wrench]),
            "objective": ca.Function("objective", [x, p], [f]),
            "constraints": ca.Function("constraints", [x, p], [g]),
        }
        self.jacobians = {
            name: ca.Function(f"{name}_jacobian", [x, p], [ca.jacobian(fn(x, p), x)]) for name, fn in self.terms.items()
        }
        # IPOPT works on scaled variables of magnitude ~1: δt in cm, δω in 0.1 rad, θ in rad,
        # contact slacks in cm, elastic slacks in mm (unscaled, its bound push alone would put
        # 1e-2 m into every elastic slack and dominate the objective)
        self.x_scale = np.concatenate([np.full(3, 0.01), np.full(3, 0.1), np.ones(n), np.full(N, 0.01), np.full(C + S, 0.001), np.full(W, cfg.wrench_force_n)])
        xs = ca.SX.sym("xs", self.nx)
        x_phys = ca.DM(self.x_scale) * xs
        f_s = self.terms["objective"](x_phys, p)
        g_s = self.terms["constraints"](x_phys, p)
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": cfg.ipopt_tol,
            "ipopt.constr_viol_tol": cfg.ipopt_constr_viol_tol,
            "ipopt.max_iter": cfg.ipopt_max_iter,
            # MUMPS on a KKT system of a few hundred rows: no scaling, no permutation for a
            # zero-free diagonal, AMD ordering and no iterative refinement unless needed: the
            # median time per grasp 0.145 → 0.130 s, judged success within noise
            # (benchmarks/bench_refine.py); ``ipopt_extra`` overrides them
            "ipopt.mumps_scaling": 0,
            "ipopt.mumps_permuting_scaling": 0,
            "ipopt.mumps_pivot_order": 0,
            "ipopt.min_refinement_steps": 0,
            "ipopt.mu_init": cfg.ipopt_mu_init,
            "ipopt.mu_strategy": cfg.ipopt_mu_strategy,
            "ipopt.acceptable_tol": cfg.ipopt_acceptable_tol,
            "ipopt.acceptable_iter": int(cfg.ipopt_acceptable_iter),
            "ipopt.acceptable_constr_viol_tol": cfg.ipopt_constr_viol_tol,
            "ipopt.obj_scaling_factor": cfg.ipopt_obj_scaling,
        }
        opts.update({f"ipopt.{k}": v for k, v in cfg.ipopt_extra})
        # two solvers of the same NLP: a solve given multipliers starts from them (IPOPT's
        # warm_start_init_point, with RefineConfig.ipopt_warm_start); one without them, e.g. the
        # first of a grasp, from IPOPT's own initial point (bound push, least-squares
        # multipliers), which takes 14.6 instead of 18.8 iterations on average (60 seeds)
        cold = {**opts, "ipopt.warm_start_init_point": "no"}
        warm = {**opts, "ipopt.warm_start_init_point": "yes"}
        nlp = {"x": xs, "p": p, "f": f_s, "g": g_s}
        self.cold_solver = ca.nlpsol("refine", "ipopt", nlp, cold)
        library = None
        if cfg.jit is True:
            library = _compiled(self.cold_solver, f"{hand.name} {'repair' if cfg.lambda_wrench > 0 else 'main'}")
        elif cfg.jit == "auto" and os.environ.get("OPTIGRASP_JIT", "1") != "0":
            try:
                library = _compiled(self.cold_solver, f"{hand.name} {'repair' if cfg.lambda_wrench > 0 else 'main'}")
            except (CompilerUnavailable, OSError) as e:  # no compiler, or no writable cache
                log.warning("refinement functions stay interpreted (about 15 %% slower per grasp): %s", e)
        self.compiled = library is not None  # whether the functions run as machine code
        if library is not None:
            self.cold_solver = ca.nlpsol("refine", "ipopt", library, cold)
        # with ipopt_warm_start off no multipliers are handed on: one solver serves every solve
        self.solver = ca.nlpsol("refine", "ipopt", library if library is not None else nlp, warm) if cfg.ipopt_warm_start else self.cold_solver
        # the first solve of an outer loop with more linearizations to come, stopped early
        # (RefineConfig.ipopt_first_max_iter; None: it runs as any cold solve)
        self.first_solver = (ca.nlpsol("refine", "ipopt", library if library is not None else nlp, {**cold, "ipopt.max_iter": int(cfg.ipopt_first_max_iter)})
                             if cfg.ipopt_first_max_iter > 0 else None)

    # ------------------------------------------------------------------ helpers

    def unpack_x(self, x: np.ndarray) -> dict:
        n, N = self.n_joints, self.n_contacts
        x = np.asarray(x, dtype=float).reshape(-1)
        return {
            "dt": x[0:3], "dw": x[3:6], "theta": x[6 : 6 + n],
            "contact_slack": x[6 + n : 6 + n + N], "penetration_slack": x[6 + n + N : 6 + n + N + self.n_pen],
            "self_slack": x[6 + n + N + self.n_pen : 6 + n + N + self.n_pen + self.n_self],
            "friction": x[6 + n + N + self.n_pen + self.n_self :],
        }

    def feasible_slacks(self, x: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``x`` with every slack set just large enough for its rows to hold (a feasible start)."""
        n, N, C = self.n_joints, self.n_contacts, self.n_pen
        x = np.array(x, dtype=float)
        x[6 + n :] = 0.0
        g = _array(self.terms["constraints"](x.tolist(), _floats(p)))
        short = np.maximum(0.0, self.lbg - g)
        ce, pen, slf = self.rows["contact_energy"], self.rows["penetration"], self.rows["self_collision"]
        x[6 + n : 6 + n + N] = short[ce] + 1e-4
        x[6 + n + N : 6 + n + N + C] = short[pen] + 1e-5
        x[6 + n + N + C : 6 + n + N + C + self.n_self] = short[slf] + 1e-5
        return x

    def x_bounds(self, x_center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Box bounds: joint limits, slacks ≥ 0, and the trust region around ``x_center``."""
        cfg, hand = self.config, self.hand
        n = self.n_joints
        c = self.unpack_x(x_center)
        lo = np.full(self.nx, 0.0)
        hi = np.full(self.nx, np.inf)
        lo[0:3], hi[0:3] = c["dt"] - cfg.trust_translation_m, c["dt"] + cfg.trust_translation_m
        lo[3:6], hi[3:6] = c["dw"] - cfg.trust_rotation_rad, c["dw"] + cfg.trust_rotation_rad
        lo[6 : 6 + n] = np.maximum(hand.joint_lower, c["theta"] - cfg.trust_joint_rad)
        hi[6 : 6 + n] = np.minimum(hand.joint_upper, c["theta"] + cfg.trust_joint_rad)
        # friction pyramid inscribed in the cone of μ
        fmax = cfg.wrench_friction * cfg.wrench_force_n / np.sqrt(2.0)
        if self.n_friction:
            lo[self.nx - self.n_friction :], hi[self.nx - self.n_friction :] = -fmax, fmax
        return lo, hi

    def solve(self, x0, p, lbx, ubx, lam_x0=None, lam_g0=None, first: bool = False) -> dict:
        """One IPOPT solve (x, bounds and multipliers in physical units); returns x, multipliers,
        objective, constraint values, IPOPT's stats and the wall time of the call (``seconds``;
        of which ``function_seconds`` in the NLP's function evaluations).

        ``first``: a first solve (no multipliers) whose result only sets the next linearization
        point: with ``config.ipopt_first_max_iter`` set, IPOPT stops after that many iterations
        (``capped`` in the result: it did, with ``Maximum_Iterations_Exceeded``)."""
        sc = self.x_scale
        # arguments as lists of floats: CasADi reads a numpy array element by element through
        # numpy scalars, about twice as slow (0.2 ms per solve, most of it the parameter vector)
        args = dict(x0=(np.asarray(x0) / sc).tolist(), p=_floats(p), lbx=(np.asarray(lbx) / sc).tolist(),
                    ubx=(np.asarray(ubx) / sc).tolist(), lbg=self._lbg_dm, ubg=self._ubg_dm)
        solver = self.first_solver if first and self.first_solver is not None else self.cold_solver
        if lam_x0 is not None:
            args["lam_x0"], args["lam_g0"] = (np.asarray(lam_x0) * sc).tolist(), _floats(lam_g0)
            solver = self.solver
        t_start = time.perf_counter()
        out = solver(**args)
        seconds = time.perf_counter() - t_start
        stats = solver.stats()
        return {
            "x": _array(out["x"]) * sc,
            "lam_x": _array(out["lam_x"]) / sc,
            "lam_g": _array(out["lam_g"]),
            "f": float(out["f"]),
            "g": _array(out["g"]),
            "return_status": stats.get("return_status", "unknown"),
            "success": bool(stats.get("success", False)),
            "iterations": int(stats.get("iter_count", 0)),
            "capped": solver is self.first_solver and stats.get("return_status") == "Maximum_Iterations_Exceeded",
            "seconds": seconds,  # the whole IPOPT call, its function evaluations included
            "function_seconds": float(sum(v for k, v in stats.items() if k.startswith("t_wall_nlp_"))),
        }

    def save_instance(self, path, x0, p, lbx, ubx) -> None:
        """Save one solve's inputs (npz, no pickle) so that a failing solve can be reproduced."""
        from optigrasp.grasps import atomic_write_npz

        atomic_write_npz(path, {"x0": np.asarray(x0), "p": np.asarray(p), "lbx": np.asarray(lbx), "ubx": np.asarray(ubx),
                                "hand": np.array(self.hand.name), "config": np.array(json.dumps(self.config.to_dict()))})

    @staticmethod
    def load_instance(path) -> dict:
        """The inputs saved by :meth:`save_instance` (hand name, config, x0, p, bounds)."""
        with np.load(path, allow_pickle=False) as data:
            out = {k: data[k] for k in data.files}
        out["hand"] = str(out["hand"])
        out["config"] = RefineConfig.from_dict(json.loads(str(out["config"])))
        return out


def _floats(v) -> list[float]:
    """A vector as a list of floats (what CasADi converts fastest)."""
    return np.asarray(v, dtype=float).ravel().tolist()


def _array(dm) -> np.ndarray:
    """A CasADi DM vector as a flat numpy array (through its elements: faster than np.array)."""
    return np.array(dm.elements(), dtype=float)


# -O1: about 25 s to build the Allegro problem here; no contraction into fused multiply-adds, so
# that the compiled functions round exactly as the interpreted ones on every machine
JIT_FLAGS = ("-O1", "-ffp-contract=off", "-fPIC", "-shared")


def compiled_problem_dir() -> pathlib.Path:
    """Where compiled problems are kept (``$OPTIGRASP_CACHE_DIR/refine``, default
    ``~/.cache/optigrasp/refine``), one shared library per generated source."""
    return user_cache_dir("refine")


def _compiled(solver, label: str = "") -> str:
    """The path of a shared library of ``solver``'s NLP functions (objective, constraints, their
    derivatives and the Lagrangian Hessian) compiled to machine code, for ``ca.nlpsol``: CasADi
    generates the C source, the system compiler (``$CC``, else ``cc``) builds it once, and the
    library is kept under :func:`compiled_problem_dir` by the SHA-256 of the source, so later
    processes load it in milliseconds. The iterates are those of the interpreted functions."""
    with tempfile.TemporaryDirectory(prefix="optigrasp-refine-") as tmp:
        # the source ``solver.generate_dependencies`` writes (into the working directory), here
        # written into ``tmp``: the NLP and the derivative functions IPOPT calls
        generator = ca.CodeGenerator("refine_nlp.c")
        generator.add(solver.oracle())
        for name in solver.get_function():
            generator.add(solver.get_function(name))
        generator.generate(tmp + os.sep)
        source = pathlib.Path(tmp) / "refine_nlp.c"
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:24]
        target = compiled_problem_dir() / f"refine_{digest}.so"
        if not target.is_file():
            compiler = os.environ.get("CC", "cc")
            if shutil.which(compiler) is None:
                raise CompilerUnavailable(f"compiling the refinement problem needs a C compiler; {compiler!r} is not on PATH "
                                          "(set CC, or use RefineConfig(jit=False) / `--set jit=false`)")
            target.parent.mkdir(parents=True, exist_ok=True)  # where it will be kept, before the work
            # a warning, so that the first use does not sit silent for half a minute
            log.warning("compiling the %s refinement problem (once per hand and configuration, about 25 s; "
                        "RefineConfig(jit=False), `optigrasp refine --set jit=false` or OPTIGRASP_JIT=0 skip it)", label)
            built = pathlib.Path(tmp) / "refine_nlp.so"
            t0 = time.perf_counter()
            proc = subprocess.Popen([compiler, *JIT_FLAGS, str(source), "-o", str(built), "-lm"], stdout=subprocess.DEVNULL,
                                    stderr=subprocess.PIPE, text=True)
            with tqdm(desc=f"compiling {label}", unit="s", bar_format="{desc}: {elapsed}", disable=not sys.stderr.isatty(), leave=False) as bar:
                while proc.poll() is None:
                    try:
                        proc.wait(timeout=1.0)
                    except subprocess.TimeoutExpired:
                        bar.update(1)
            stderr = proc.stderr.read()
            if proc.returncode != 0:
                raise CompilerUnavailable(f"{compiler} could not build the refinement problem: {stderr.strip()[-500:]}")
            log.warning("compiled the %s refinement problem in %.0f s (kept in %s)", label, time.perf_counter() - t0, target.parent)
            partial = target.with_suffix(f".{os.getpid()}.part")
            shutil.copyfile(built, partial)
            os.replace(partial, target)  # atomic: a concurrent process sees the whole library or none
    return str(target)
