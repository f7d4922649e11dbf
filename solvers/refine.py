"""Refinement of coarse grasps by the explicit NLP (see ``optigrasp.solvers.problem``).

For each grasp: linearize at the current grasp, solve with IPOPT (warm-started from the previous
solve's multipliers, within a trust region), repeat until the step is below ``step_tolerance``
or ``max_outer`` linearizations (up to ``max_outer_recovery`` while the exact check finds the
hand in the object or in itself); then check the result with exact distances, not the linear
model, and compute a pregrasp that is itself free of the object (and of the support plane, when
the object has one) and the squeeze posture. A last
iterate that still penetrates (the object, or itself) is replaced by the latest earlier iterate
— or the prior grasp itself — that passes the exact check, if there is one: the refinement never
returns a penetrating grasp when it has seen a free one. A grasp that has seen none (a prior so
deep in the object that no trust-region path leads out) is solved once more from the prior
opened and backed off along −palm normal until free (``config.retreat_tries``).

Status of a refined grasp:
``ok`` — IPOPT converged (or reached its acceptable level) and the exact penetration is within
``epsilon_m`` (the self penetration within ``self_epsilon_m``); ``penetration`` — the exact
check found the hand deeper than ``epsilon_m`` in the object or than ``self_epsilon_m`` in
itself, or (when the object has a support plane, ``ObjectGeometry.with_support``) the grasp or
its squeeze deeper than ``epsilon_m`` below the plane;
``solver_failed`` — IPOPT's last solve failed (its return status is kept in ``ipopt_status``)
and the exact check did not pass; ``no_contact`` — solved and free, but no finger reaches the object
when the fingers close (the squeeze's contact search): the hand holds nothing, whatever its
palm touches. So ``ok`` means solved, within ``epsilon_m`` and in contact.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import multiprocessing
import signal
import threading
import time

import numpy as np

from optigrasp.checks import check_grasps, check_workers, work_chunks, worker_ignores_interrupt
from optigrasp.grasps import GraspSet
from optigrasp.provenance import provenance
from optigrasp.rotations import slerp

from optigrasp.solvers.config import RefineConfig
from optigrasp.solvers.linearize import GraspState, Linearizer, state_from_grasp
from optigrasp.solvers.problem import RefineProblem
from optigrasp.solvers.squeeze import balanced_squeeze

__all__ = ["RefineResult", "Refiner", "refine", "STATUSES", "IPOPT_OK"]

STATUSES = ("ok", "penetration", "solver_failed", "no_contact")
MIN_TOUCHING_FINGERS = 1  # with no finger reaching the object the hand holds nothing
IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Search_Direction_Becomes_Too_Small")
_SQUEEZE_ANGLE_TOL = 0.5e-3  # rad: the squeeze search stops on a bracket this narrow
# with a support plane: pregrasp candidates lifted off it by these heights after the unlifted
# ones, and the way checked at this many postures (the judge's 10 interpolation steps)
SUPPORT_LIFTS_M = (0.01, 0.02, 0.04)
SUPPORT_PATH_CHECKS = 9
_EFFORT = ("outer_iterations", "inner_iterations", "solver_seconds", "function_seconds")  # summed over a grasp's solves


def _balances_better(new: dict, old: dict) -> bool:
    """Whether solve ``new``'s grip leaves less residual than ``old``'s (any balanced grip beats none)."""
    return new["grip_residual"] < old["grip_residual"] or (np.isnan(old["grip_residual"]) and np.isfinite(new["grip_residual"]))


def _with_effort(kept: dict, first: dict, second: dict) -> dict:
    """``kept`` (one of two solves of a grasp) carrying the effort of both."""
    for key in _EFFORT:
        kept[key] = first[key] + second[key]
    return kept


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """Refined grasps and what the refinement did to each (arrays of length K).

    ``grasps`` is a GraspSet whose ``status`` is this result's ``status``; penetration values are
    exact (coal) depths in m; ``contact_energy`` in m; ``ipopt_status`` IPOPT's last
    ``return_status``; ``seconds`` the wall time per grasp; ``grip_residual`` the net wrench
    left by the balanced squeeze's forces over their total normal force (0: the grip balances;
    NaN where the squeeze is not balanced: ``squeeze="delta"`` or no finger touching);
    ``solver_seconds`` the part of ``seconds`` spent in IPOPT calls, of which
    ``function_seconds`` in evaluating the NLP's functions and derivatives (the rest of
    ``seconds``: linearization, exact checks, squeeze and pregrasp).
    """

    grasps: GraspSet
    status: np.ndarray
    penetration_before: np.ndarray
    penetration: np.ndarray
    pregrasp_penetration: np.ndarray
    self_penetration: np.ndarray
    contact_energy_before: np.ndarray
    contact_energy: np.ndarray
    outer_iterations: np.ndarray
    inner_iterations: np.ndarray
    ipopt_status: np.ndarray
    seconds: np.ndarray
    config: RefineConfig
    grip_residual: np.ndarray | None = None
    solver_seconds: np.ndarray | None = None
    function_seconds: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.status)

    def summary(self) -> dict:
        ok = self.status == "ok"
        return {
            "n_grasps": len(self),
            "ok_rate": float(ok.mean()) if len(self) else 0.0,
            "seconds_median": float(np.median(self.seconds)) if len(self) else 0.0,
            "seconds_p90": float(np.percentile(self.seconds, 90)) if len(self) else 0.0,
            "penetration_mm_max": 1e3 * float(self.penetration.max()) if len(self) else 0.0,
            "outer_iterations_mean": float(self.outer_iterations.mean()) if len(self) else 0.0,
            "inner_iterations_mean": float(self.inner_iterations.mean()) if len(self) else 0.0,
        }


class Refiner:
    """Refines grasps of one hand on one object; the problem is built once per hand (``config``
    None: the given problem's config, else the hand's defaults, ``RefineConfig.for_hand``)."""

    def __init__(self, hand, obj, config: RefineConfig | None = None, problem: RefineProblem | None = None):
        self.hand, self.obj = hand, obj
        self.config = config or (problem.config if problem is not None else RefineConfig.for_hand(hand))
        self.problem = problem if problem is not None else _problem(hand, self.config)
        self.linearizer = Linearizer(self.problem, obj, opposition=self.config.lambda_opposition)
        self._repair = None  # (problem, linearizer) of the repair solve
        if self.config.squeeze == "balanced" and self.config.repair_residual > 0:
            self._repair_problem()  # built now, so that no grasp's time includes it
        # per opposition weight of a retry (``config.retry_residual``): the main problem's
        # linearizer at that weight (the weight is a parameter of the problem)
        self._retry = {w: Linearizer(self.problem, obj, share=self.linearizer, opposition=w) for w in self._retry_weights()}

    def _x(self, state: GraspState, problem: RefineProblem | None = None) -> np.ndarray:
        pr = problem or self.problem
        x = np.zeros(pr.nx)
        x[0:3], x[3:6], x[6 : 6 + pr.n_joints] = state.dt, state.dw, state.theta
        return x

    def refine_one(self, wrist_pos, wrist_quat, joints) -> dict:
        """Refine one grasp; returns the refined grasp and the bookkeeping of the solve.

        With ``config.repair_residual`` > 0, a grasp whose balanced squeeze leaves a grip
        residual at or above it is solved once more from where it ended, with the wrench term
        on (``repair_lambda_wrench``, opposition off); the repaired grasp replaces it if it is
        fine by the exact check, leaves the hand no deeper in itself and its grip balances better.
        With ``config.retry_residual`` > 0, a grasp that does not end ``ok`` below it is refined
        again with each of ``retry_oppositions`` in turn (:meth:`_attempt` once more, from the
        grasp kept so far or from the prior, ``retry_start``), while the grasp kept still does not; a retry is kept if it ends ``ok`` and
        balances better (``RefineConfig``). A grasp whose pregrasp, or the way from it to the
        grasp, lies more than ``epsilon_m`` in the object or below the support plane is
        ``"penetration"`` (:meth:`pregrasp`).
        """
        t_start = time.perf_counter()
        hand, cfg, lin = self.hand, self.config, self.linearizer
        theta0 = hand.clip_joints(joints)
        prior = state_from_grasp(wrist_pos, wrist_quat, theta0)
        before = lin.exact_check(prior.wrist_pos, prior.wrist_quat, theta0)
        best = self._attempt(self.problem, lin, prior, before)
        for retry_lin in self._retry.values():  # the retry weights in turn
            if best["status"] == "ok" and best["grip_residual"] < cfg.retry_residual:
                break
            start = (best["state"], best["after"]) if cfg.retry_start == "kept" and best["status"] == "ok" else None
            again = self._attempt(self.problem, retry_lin, prior, before, start)
            better = again["status"] == "ok" and (best["status"] != "ok" or _balances_better(again, best))
            best = _with_effort(again if better else best, best, again)
        best = self._synchronize(best)
        best["pregrasp"], best["pregrasp_penetration"], way = self._pregrasp_search(best["wrist_pos"], best["wrist_quat"], best["joints"])
        if best["status"] == "ok" and not max(best["pregrasp_penetration"], way) <= cfg.epsilon_m:
            # the judge plays the approach: a grasp reached only through the object or the
            # support plane is not ok, however well it is held once there
            best["status"] = "penetration"
        best["seconds"] = time.perf_counter() - t_start
        return best

    def _retry_weights(self) -> tuple[float, ...]:
        """The opposition weights a grasp whose grip does not balance is refined again with
        (``retry_residual``, ``retry_oppositions``; the main weight skipped)."""
        cfg = self.config
        if cfg.squeeze != "balanced" or not cfg.retry_residual > 0:
            return ()
        return tuple(w for w in dict.fromkeys(cfg.retry_oppositions) if w != cfg.lambda_opposition)

    def _attempt(self, problem, lin, prior: GraspState, before, start=None) -> dict:
        """One refinement of ``prior`` on ``problem`` (from ``start``, a state and its exact
        check, else from the prior): the solve, the retreat when it ends in the object, the
        repair when its grip does not balance (synchronization and pregrasp follow for the
        attempt kept)."""
        cfg = self.config
        best = self._finish(self._solve(problem, lin, prior, *(start or (prior, before))), before)
        if best["status"] == "penetration" and cfg.retreat_tries:
            best = self._retreat(prior, before, best, problem, lin)
        if cfg.squeeze == "balanced" and cfg.repair_residual > 0 and best["status"] == "ok" and not best["grip_residual"] < cfg.repair_residual:
            problem, lin2 = self._repair_problem()
            rep = self._finish(self._solve(problem, lin2, prior, best["state"], best["after"], cfg.repair_max_outer, cfg.repair_max_outer_recovery), before)
            # the wrench term can buy balance with fingers pushed into one another: a repair
            # must not leave the hand deeper in itself than it was
            deeper = rep["after"].self_penetration > max(cfg.self_epsilon_m, best["after"].self_penetration)
            better = rep["status"] == "ok" and not deeper and _balances_better(rep, best)
            best = _with_effort(rep if better else best, best, rep)
        return best

    def _retreat(self, prior: GraspState, before, best: dict, problem, lin) -> dict:
        """``best`` (left in the object) solved once more from the first of
        ``config.retreat_tries`` that is free of the object:
        its closing joints opened toward the open posture and its wrist backed off along −palm
        normal. The new solve replaces ``best`` if it ends free; both solves' effort counts."""
        hand, cfg = self.hand, self.config
        t, q, th = prior.wrist_pos, prior.wrist_quat, prior.theta
        n = hand.palm_normal_world(t, q, th)
        for opening, backoff in cfg.retreat_tries:
            joints = hand.pregrasp_joints(th, opening)
            # fingers opened into one another are fine: the solve's self constraints part them
            if lin.min_distance(t - backoff * n, q, joints, cutoff=0.0) >= 0:
                break
        else:
            return best
        start = GraspState(prior.t0, prior.R0, -backoff * n, np.zeros(3), joints)
        start_check = lin.exact_check(start.wrist_pos, start.wrist_quat, start.theta)
        out = self._finish(self._solve(problem, lin, prior, start, start_check), before)
        return _with_effort(out if self._free(out["after"]) else best, best, out)

    def _repair_problem(self):
        if self._repair is None:
            problem = _problem(self.hand, dataclasses.replace(self.config, lambda_wrench=self.config.repair_lambda_wrench))
            self._repair = (problem, Linearizer(problem, self.obj, share=self.linearizer, opposition=0.0))
        return self._repair

    def _solve(self, pr, lin, prior: GraspState, start: GraspState, start_check, max_outer: int | None = None,
               max_recovery: int | None = None) -> dict:
        """The outer loop from ``start`` (proximity to ``prior``); returns the chosen iterate."""
        hand, cfg = self.hand, self.config
        max_outer = cfg.max_outer if max_outer is None else max_outer
        max_recovery = max(max_outer, cfg.max_outer_recovery if max_recovery is None else max_recovery)
        state = start
        x = self._x(state, pr)
        lam_x = lam_g = None
        outer = inner = 0
        solver_seconds = function_seconds = 0.0
        ipopt_status = "not_run"
        solved_ok = False
        iterates = [[start, start_check]]  # every iterate with its exact check (None: not computed)
        for outer in range(1, max_recovery + 1):
            p = lin.parameters(state, prior)
            lbx, ubx = pr.x_bounds(x)
            x_start = pr.feasible_slacks(np.clip(x, lbx, ubx), p)
            # the first of several linearizations may stop early (config.ipopt_first_max_iter)
            sol = pr.solve(x_start, p, lbx, ubx, *((lam_x, lam_g) if cfg.ipopt_warm_start else ()), first=outer == 1 and max_outer > 1)
            inner += sol["iterations"]
            solver_seconds += sol["seconds"]
            function_seconds += sol["function_seconds"]
            ipopt_status = sol["return_status"]
            solved_ok = ipopt_status in IPOPT_OK
            x_new = sol["x"]
            step = np.max(np.abs(x_new[: 6 + pr.n_joints] - x[: 6 + pr.n_joints]))
            x, lam_x, lam_g = x_new, sol["lam_x"], sol["lam_g"]
            u = pr.unpack_x(x)
            state = GraspState(prior.t0, prior.R0, u["dt"], u["dw"], hand.clip_joints(u["theta"]))
            after = None
            if outer >= max_outer or (step < cfg.step_tolerance and not sol["capped"]):
                # done, unless the exact check still finds the hand in the object or in itself
                # and recovery is allowed (a solve stopped early is no sign of convergence)
                after = lin.exact_check(state.wrist_pos, state.wrist_quat, state.theta)
            iterates.append([state, after])
            if after is not None and (outer >= max_recovery or self._free(after)):
                break
        # the last iterate, unless it penetrates: then the latest one (or the start) free of the
        # object and of itself, else the latest one free of the object (checks computed lazily)
        def check(item):
            if item[1] is None:
                item[1] = lin.exact_check(item[0].wrist_pos, item[0].wrist_quat, item[0].theta)
            return item[1]

        state, after = (next((it for it in reversed(iterates) if self._free(check(it))), None)
                        or next((it for it in reversed(iterates) if check(it).penetration <= cfg.epsilon_m), iterates[-1]))
        return {"state": state, "after": after, "outer_iterations": outer, "inner_iterations": inner,
                "solver_seconds": solver_seconds, "function_seconds": function_seconds,
                "ipopt_status": ipopt_status, "solved_ok": solved_ok}

    def _free(self, check) -> bool:
        """Whether an exact check finds the hand out of the object and out of itself."""
        return check.penetration <= self.config.epsilon_m and check.self_penetration <= self.config.self_epsilon_m

    def _finish(self, solved: dict, before) -> dict:
        """Status and squeeze of a solved grasp (its synchronized posture and pregrasp are computed
        once, for the grasp kept: see :meth:`_synchronize`)."""
        state, after = solved["state"], solved["after"]
        t, q, th = state.wrist_pos, state.wrist_quat, state.theta
        if not self._free(after):
            status = "penetration"
        elif solved["solved_ok"] or after.contact_energy <= before.contact_energy:
            status = "ok"
        else:
            status = "solver_failed"
        squeeze, forces, contact, touching = self._squeeze(t, q, th)
        if status == "ok" and touching < MIN_TOUCHING_FINGERS:
            status = "no_contact"
        if status == "ok" and self._below_support(t, q, th, squeeze):
            status = "penetration"
        return {
            **solved, "wrist_pos": t, "wrist_quat": q, "joints": th,
            "squeeze_joints": squeeze, "contact_joints": contact, "balanced": forces is not None,
            "grip_residual": forces.relative_residual if forces is not None else np.nan,
            "status": status, "before": before, "after": after,
        }

    def _below_support(self, t, q, joints, squeeze) -> bool:
        """Whether the fingers closing from ``joints`` to ``squeeze`` (the joint targets
        interpolated as the judge plays them) reach more than ``epsilon_m`` below the support
        plane; False without one."""
        lin = self.linearizer
        if lin.support is None:
            return False
        return min(lin._support_min(self.hand.geom_poses(t, q, (1 - a) * joints + a * squeeze), 0.0)
                   for a in np.linspace(0.0, 1.0, SUPPORT_PATH_CHECKS + 2)[1:]) < -self.config.epsilon_m

    def _synchronize(self, best: dict) -> dict:
        """``best`` with its joints stopped short of contact (``config.squeeze_sync_ratio``), when
        its squeeze is balanced and that posture is free of the object and of itself (and its way
        to the squeeze of the support plane, when there is one).

        Every touching finger stops short of contact by a fixed share of its squeeze offset:
        along the judge's linear ramp all fingers then meet the object at the same moment and
        their forces grow in proportion, balanced throughout (a finger arriving first spins a
        light free object before the others hold it). Applied once, to the grasp kept (a repair
        compares and starts from the solved posture)."""
        cfg = self.config
        if cfg.squeeze_sync_ratio > 0 and best["balanced"]:
            contact = best["contact_joints"]
            synced = self.hand.clip_joints(contact - cfg.squeeze_sync_ratio * (best["squeeze_joints"] - contact))
            check = self.linearizer.exact_check(best["wrist_pos"], best["wrist_quat"], synced)
            if (check.penetration == 0.0 and check.self_penetration <= cfg.self_epsilon_m
                    and not self._below_support(best["wrist_pos"], best["wrist_quat"], synced, best["squeeze_joints"])):
                best["joints"], best["after"] = synced, check
        return best

    def squeeze(self, t, q, th) -> np.ndarray:
        """Squeeze joint targets (``config.squeeze``); see :meth:`squeeze_with_forces`."""
        return self.squeeze_with_forces(t, q, th)[0]

    def squeeze_with_forces(self, t, q, th):
        """(squeeze joints, GraspForces or None) of the grasp (``config.squeeze``); see :meth:`_squeeze`."""
        return self._squeeze(t, q, th)[:2]

    def _squeeze(self, t, q, th):
        """(squeeze joints, GraspForces or None, contact joints, how many fingers touch) of the
        grasp (``config.squeeze``).

        Every finger first closes until it touches (searched up to ``squeeze_search_rad``).
        ``"balanced"``: then the joints are offset by τ / k_p, τ the torques of grip forces that
        balance on the object (``optigrasp.solvers.squeeze``); a finger that touches nothing
        stays as it is. ``"delta"`` (and ``"balanced"`` when no finger touches): each finger
        closes by the hand's squeeze delta beyond contact; one that does not touch within the
        search range gets the range plus the delta.
        """
        hand, cfg = self.hand, self.config
        closing = hand.closing
        contact = np.array(th, dtype=float)
        delta = np.array(th, dtype=float)
        touching = 0
        for idx, a, touches in self.closures_to_contact(t, q, th):
            touching += bool(touches)
            delta[idx] = np.asarray(th)[idx] + (a + hand.squeeze_delta) * closing[idx]
            if touches:
                contact[idx] = np.asarray(th)[idx] + a * closing[idx]
        if cfg.squeeze == "balanced":
            out, forces = balanced_squeeze(hand, self.obj, t, q, hand.clip_joints(contact), self.linearizer.reach, cfg, self.linearizer.center)
            if out is not None:
                return out, forces, hand.clip_joints(contact), touching
        return hand.clip_joints(delta), None, hand.clip_joints(contact), touching

    def closures_to_contact(self, t, q, th) -> list[tuple[list[int], float, bool]]:
        """Per finger with closing joints: (those joints, the closing angle at which the finger
        comes within ``squeeze_touch_m`` of the object, whether it does within the search range).

        A finger that touches at the grasp gets 0; one that does not touch at
        ``squeeze_search_rad`` gets that angle and False. Between them the angle is bracketed
        (the finger farther than ``squeeze_touch_m`` at one end, within it at the other) and
        found by regula falsi (Illinois) on the finger's signed distance to the object, with a
        bisection after every step that did not halve the bracket, so that it shrinks at least
        as fast as by ``squeeze_search_steps`` bisections in twice as many steps. It stops at the
        first angle where the finger is within ``squeeze_touch_m`` but no closer than half of it,
        or when the bracket is narrower than 0.5 mrad (0.05 mm at a fingertip); the angle
        returned always touches. All fingers are searched at once (a finger's geoms move with
        its own joints only, so one forward kinematics serves every finger's trial). scipy's
        bracketing root finders solve one scalar function at a time and do not return their
        bracket, hence this search.
        """
        hand, lin, cfg = self.hand, self.linearizer, self.config
        closing = hand.closing
        fingers = self._closing_fingers
        finger_geoms = [geoms for geoms, _ in fingers]
        touch = cfg.squeeze_touch_m
        K = len(fingers)

        def distances(angles, which):
            # per finger in ``which``: the signed distance of its nearest geom to the object
            trial = np.array(th, dtype=float)
            for (_, idx), a in zip(fingers, angles):
                trial[idx] += a * closing[idx]
            poses = hand.geom_poses(t, q, hand.clip_joints(trial))
            out = np.full(K, np.inf)
            which = sorted(which)
            out[which] = lin._min_distances(poses, np.inf, [finger_geoms[k] for k in which])
            return out

        everyone = range(K)
        at_zero = distances(np.zeros(K), everyone)
        at_end = distances(np.full(K, cfg.squeeze_search_rad), everyone)
        # brackets: the finger is farther than ``touch`` at lo and within it at hi
        lo, hi = np.zeros(K), np.full(K, cfg.squeeze_search_rad)
        g_lo, g_hi = at_zero - touch, at_end - touch  # the values regula falsi uses (Illinois: halved)
        d_hi = at_end.copy()  # the finger's distance at hi
        searching = {k for k in everyone if g_lo[k] > 0 and g_hi[k] <= 0}
        side = np.zeros(K)  # the bracket end kept last time (−1 lo, +1 hi): Illinois halves its value when kept twice
        bisect = np.zeros(K, dtype=bool)  # the last step did not halve the bracket: bisect next
        for _ in range(2 * cfg.squeeze_search_steps):
            searching = {k for k in searching if not (d_hi[k] >= 0.5 * touch or hi[k] - lo[k] < _SQUEEZE_ANGLE_TOL)}
            if not searching:
                break
            trial, width = np.zeros(K), hi - lo
            for k in searching:
                a = hi[k] - g_hi[k] * width[k] / (g_hi[k] - g_lo[k])
                # a step that lands on (or next to) an end of the bracket bisects instead
                inside = lo[k] + 0.01 * width[k] < a < hi[k] - 0.01 * width[k]
                trial[k] = a if inside and not bisect[k] else lo[k] + 0.5 * width[k]
            d = distances(trial, searching)
            for k in searching:
                g = d[k] - touch
                if g <= 0:  # touches: the new hi
                    hi[k], g_hi[k], d_hi[k] = trial[k], g, d[k]
                    if side[k] == 1:
                        g_lo[k] *= 0.5
                    side[k] = 1
                else:
                    lo[k], g_lo[k] = trial[k], g
                    if side[k] == -1:
                        g_hi[k] *= 0.5
                    side[k] = -1
                bisect[k] = hi[k] - lo[k] > 0.5 * width[k]
        out = []
        for k, (_, idx) in enumerate(fingers):
            if at_zero[k] <= touch:
                out.append((idx, 0.0, True))
            elif at_end[k] <= touch:
                out.append((idx, float(hi[k]), True))
            else:
                out.append((idx, cfg.squeeze_search_rad, False))
        return out

    @functools.cached_property
    def _closing_fingers(self) -> list[tuple[np.ndarray, list[int]]]:
        """Per finger with closing joints: (its geoms' indices, its closing joints' indices)."""
        closing = self.hand.closing
        fingers = [(f, [j for j in f.joints if closing[j] != 0]) for f in self.hand.fingers]
        return [(np.array(f.geoms, dtype=int), idx) for f, idx in fingers if idx]

    @functools.cached_property
    def _fixed_geoms(self) -> np.ndarray:
        """Indices of the geoms no closing joint moves (palm, wrist, fingers without closing joints)."""
        moved = {int(g) for geoms, _ in self._closing_fingers for g in geoms}
        return np.array([i for i in range(len(self.hand.geoms)) if i not in moved], dtype=int)

    def open_to_clearance(self, t, q, th, min_clearance: float, target: float, max_angle: float, step: float = 0.01):
        """The grasp's joints with each finger that comes within ``target`` (at least
        ``min_clearance``) of the object opened (its closing joints, by multiples of ``step`` up to
        ``max_angle`` rad) until it clears that; None when a finger cannot, when the rest of the
        hand (palm, wrist, fingers without closing joints) is closer than ``min_clearance``, or
        when the opened fingers overlap one another. The squeeze still closes each finger to
        contact from there."""
        hand, lin = self.hand, self.linearizer
        target = max(target, min_clearance)
        closing = hand.closing
        fingers = self._closing_fingers
        d = lin._min_distances(hand.geom_poses(t, q, th), target, [g for g, _ in fingers] + [self._fixed_geoms])
        if d[-1] < min_clearance:
            return None
        out = np.array(th, dtype=float)
        for k, (geoms, idx) in enumerate(fingers):
            angle = 0.0
            while d[k] < target:
                angle += step
                if angle > max_angle + 1e-12:
                    return None
                trial = out.copy()
                trial[idx] = np.asarray(th)[idx] - angle * closing[idx]
                trial = hand.clip_joints(trial)
                d[k] = lin._min_distances(hand.geom_poses(t, q, trial), target, [geoms])[0]
                if d[k] >= target:
                    out = trial
        if lin.self_penetration(t, q, out) > self.config.self_epsilon_m:
            return None
        return out

    def pregrasp(self, t, q, th):
        """The pregrasp and its penetration (m, ≥ 0): the first candidate from which the way to
        the grasp is free of the object and whose fingers are no deeper in one another than the
        grasp's (or ``self_epsilon_m``); else the best by (penetration, the way's penetration,
        self penetration beyond the grasp's), compared in that order.

        Candidates (``config.pregrasp_tries``) open the closing joints toward the open posture
        and back the wrist off along −palm normal, by increasing amounts (with a support plane,
        then the same lifted off it by each of :data:`SUPPORT_LIFTS_M`). The way is checked at
        ``config.pregrasp_path_checks`` configurations evenly between the candidate and the
        grasp, interpolated as the judge moves the hand (wrist linearly and by slerp, joints
        linearly). Depths count the support plane as the object.
        """
        return self._pregrasp_search(t, q, th)[:2]

    def _pregrasp_search(self, t, q, th):
        """(pregrasp, its penetration, the deepest penetration on its way to the grasp) of
        :meth:`pregrasp`; the way is searched only from a candidate at most ``epsilon_m`` deep
        (inf otherwise)."""
        hand, lin, cfg = self.hand, self.linearizer, self.config
        n = hand.palm_normal_world(t, q, th)
        checks = cfg.pregrasp_path_checks
        tries = [(opening, backoff, 0.0) for opening, backoff in cfg.pregrasp_tries]
        if lin.support is not None:
            # beside a table, fingers opened near it sweep below it: the same tries lifted off
            # it follow, and the way is checked at every one of the judge's interpolation steps
            tries += [(opening, backoff, lift) for lift in SUPPORT_LIFTS_M for opening, backoff in cfg.pregrasp_tries]
            checks = max(checks, SUPPORT_PATH_CHECKS)
        alphas = np.linspace(0.0, 1.0, checks + 2)[1:-1]  # the candidate and the grasp left out
        # opening a finger that sits at the self-collision limit can take it past: a candidate is
        # held to the grasp's own self penetration, not to zero
        allowed = max(cfg.self_epsilon_m, lin.self_penetration(t, q, th))
        best, best_key = None, None
        for opening, backoff, lift in tries:
            cand = (t - backoff * n + (lift * lin.support.normal if lift else 0.0), q.copy(), hand.pregrasp_joints(th, opening))
            # penetration depths only: distances beyond 0 need not be searched (cutoff 0)
            pen = max(0.0, -lin.min_distance(*cand, cutoff=0.0))
            way = np.inf if pen > cfg.epsilon_m else 0.0  # the way's penetration, from a candidate (nearly) free
            if pen <= cfg.epsilon_m:
                for a in alphas:
                    way = max(way, -lin.min_distance((1 - a) * cand[0] + a * t, slerp(cand[1], q, a), (1 - a) * cand[2] + a * th, cutoff=0.0))
            key = (pen, way, max(0.0, lin.self_penetration(*cand) - allowed))
            if best_key is None or key < best_key:
                best, best_key = (cand, pen, way), key
            if key == (0.0, 0.0, 0.0):
                break
        return best

    def __call__(self, grasps: GraspSet, progress: bool = False) -> RefineResult:
        rows = []
        it = range(len(grasps))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="refining", unit="grasp")
        with deferred_interrupt() as check:
            for i in it:
                rows.append(self.refine_one(grasps.wrist_pos[i], grasps.wrist_quat[i], grasps.joints[i]))
                check()
        return _result(self.hand, rows, self.config, grasps.meta)


@contextlib.contextmanager
def deferred_interrupt():
    """Ctrl-C (SIGINT) held back until the caller's ``check()``, then raised as KeyboardInterrupt.

    CasADi checks for interrupts inside IPOPT's iterations and, when Python's handler raises
    there, swallows the KeyboardInterrupt with a warning and goes on. Here the handler only
    records the signal; ``check()`` between grasps (and leaving the block) raises it, so a run
    stops within one grasp's refinement. Outside the main thread signals cannot be handled and
    nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))

    def check():
        if caught:
            raise KeyboardInterrupt

    try:
        yield check
    finally:
        signal.signal(signal.SIGINT, previous)
    check()


@functools.lru_cache(maxsize=8)
def _cached_problem(hand_name: str, xml_path: str, config: RefineConfig) -> RefineProblem:
    from optigrasp.hands import load_hand

    return RefineProblem(load_hand(hand_name), config)


# RefineConfig fields that neither the problem (its functions, bounds and IPOPT options) nor its
# linearization read: the outer loop's limits, the repair's trigger and limits, the pregrasp's
# and the squeeze's settings, all read from the Refiner's own config. Configurations that differ
# only in these share one problem (tests/test_solvers.py checks the list against the sources):
# building one takes about a second even when its compiled functions are on disk.
RUNTIME_FIELDS = ("max_outer", "max_outer_recovery", "pregrasp_path_checks", "pregrasp_tries", "repair_lambda_wrench", "repair_max_outer",
                  "repair_max_outer_recovery", "repair_residual", "retreat_tries", "retry_oppositions", "retry_residual", "retry_start", "squeeze", "squeeze_cone_edges", "squeeze_contact_gap_m",
                  "squeeze_force_n", "squeeze_friction", "squeeze_kp", "squeeze_regularization", "squeeze_search_rad", "squeeze_search_steps",
                  "squeeze_sync_ratio", "squeeze_touch_m", "step_tolerance")


# RefineConfig fields that are parameters of the problem, set by each linearizer (Linearizer's
# ``opposition``): the retries' opposition weights solve the main problem, compiled once.
PARAMETER_FIELDS = ("lambda_opposition",)


def _problem(hand, config: RefineConfig) -> RefineProblem:
    """The cached problem of ``hand`` for ``config`` (its config: ``config`` with the
    :data:`RUNTIME_FIELDS` and :data:`PARAMETER_FIELDS` at their defaults; a linearizer of it
    is given the parameter fields' values)."""
    default = RefineConfig()
    shared = dataclasses.replace(config, **{name: getattr(default, name) for name in RUNTIME_FIELDS + PARAMETER_FIELDS})
    return _cached_problem(hand.name, str(hand.xml_path), shared)


def _result(hand, rows: list[dict], config: RefineConfig, meta: dict | None = None) -> RefineResult:
    k = len(rows)
    status = np.array([r["status"] for r in rows], dtype=str) if k else np.zeros(0, dtype=str)
    grasps = GraspSet(
        hand=hand.name,
        joint_names=hand.joint_names,
        wrist_pos=np.array([r["wrist_pos"] for r in rows]).reshape(k, 3),
        wrist_quat=np.array([r["wrist_quat"] for r in rows]).reshape(k, 4),
        joints=np.array([r["joints"] for r in rows]).reshape(k, hand.n_joints),
        pregrasp_wrist_pos=np.array([r["pregrasp"][0] for r in rows]).reshape(k, 3),
        pregrasp_wrist_quat=np.array([r["pregrasp"][1] for r in rows]).reshape(k, 4),
        pregrasp_joints=np.array([r["pregrasp"][2] for r in rows]).reshape(k, hand.n_joints),
        squeeze_joints=np.array([r["squeeze_joints"] for r in rows]).reshape(k, hand.n_joints),
        # ranking: the better the grip balances the higher (−residual); unbalanced squeezes by contact energy
        score=np.array([-r["grip_residual"] if np.isfinite(r["grip_residual"]) else -10.0 - r["after"].contact_energy for r in rows]),
        status=status,
        meta={**dict(meta or {}), "refinement": {"config": config.to_dict(), "provenance": provenance()}},
    )

    def arr(fn, dtype=float):
        return np.array([fn(r) for r in rows], dtype=dtype)

    return RefineResult(
        grasps=grasps,
        status=status,
        penetration_before=arr(lambda r: r["before"].penetration),
        penetration=arr(lambda r: r["after"].penetration),
        pregrasp_penetration=arr(lambda r: r["pregrasp_penetration"]),
        self_penetration=arr(lambda r: r["after"].self_penetration),
        contact_energy_before=arr(lambda r: r["before"].contact_energy),
        contact_energy=arr(lambda r: r["after"].contact_energy),
        outer_iterations=arr(lambda r: r["outer_iterations"], int),
        inner_iterations=arr(lambda r: r["inner_iterations"], int),
        ipopt_status=arr(lambda r: r["ipopt_status"], str) if k else np.zeros(0, dtype=str),
        seconds=arr(lambda r: r["seconds"]),
        config=config,
        grip_residual=arr(lambda r: r["grip_residual"]),
        solver_seconds=arr(lambda r: r["solver_seconds"]),
        function_seconds=arr(lambda r: r["function_seconds"]),
    )


_WORKER: dict = {}


def _worker_run(indices):
    st = _WORKER
    g = st["grasps"]
    return [st["refiner"].refine_one(g.wrist_pos[i], g.wrist_quat[i], g.joints[i]) for i in indices]


def refine(hand, obj, grasps: GraspSet, config: RefineConfig | None = None, workers: int = 1, progress: bool = False) -> RefineResult:
    """Refine ``grasps`` of ``hand`` on ``obj`` (an ObjectGeometry; grasps in its frame);
    ``config`` None: the hand's defaults (``RefineConfig.for_hand``).

    With ``workers`` > 1 the grasps are spread over processes (fork); each grasp's refinement
    depends only on that grasp, so the result does not depend on the number of workers.
    """
    config = config or RefineConfig.for_hand(hand)
    check_grasps(hand, grasps)
    check_workers(workers)
    if workers <= 1 or len(grasps) <= 1:
        return Refiner(hand, obj, config)(grasps, progress=progress)
    k = len(grasps)
    chunks = work_chunks(k, workers)
    _WORKER.clear()
    # built (and compiled, with jit) once here; the forked workers inherit it
    _WORKER.update(refiner=Refiner(hand, obj, config), grasps=grasps)
    rows: list = [None] * k
    try:
        with multiprocessing.get_context("fork").Pool(workers, initializer=worker_ignores_interrupt) as pool:
            for chunk, out in zip(chunks, pool.imap(_worker_run, chunks)):
                for i, row in zip(chunk, out):
                    rows[i] = row
    finally:
        _WORKER.clear()
    return _result(hand, rows, config, grasps.meta)
