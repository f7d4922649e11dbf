"""Argument checks shared by the judge, the refinement and the planner (one place, in the core)."""

from __future__ import annotations

import numpy as np

from optigrasp.errors import InvalidConfig, InvalidGrasp

__all__ = ["check_count", "check_workers", "check_grasps", "worker_ignores_interrupt", "work_chunks", "JOINT_LIMIT_TOLERANCE_RAD"]

JOINT_LIMIT_TOLERANCE_RAD = 1e-4  # rounding slack: a file written in float32 may sit just past a limit


def check_count(name: str, value, of: str = "") -> None:
    """That ``value`` is a whole number (not a bool), at least 1 (InvalidConfig naming ``name`` if not)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidConfig(f"{name} must be a whole number{of}, at least 1; got {value!r}")


def check_workers(workers) -> None:
    """That ``workers`` is a process count: a whole number, at least 1 (InvalidConfig if not)."""
    check_count("workers", workers, " of processes")


def check_grasps(hand, grasps) -> None:
    """That ``grasps`` (a GraspSet) are of ``hand`` (name and joint order) and their joints —
    grasp, pregrasp and squeeze — lie within the hand's limits (InvalidGrasp if not)."""
    if grasps.hand != hand.name or tuple(grasps.joint_names) != tuple(hand.joint_names):
        raise InvalidGrasp(f"grasps are for hand {grasps.hand!r} with joints {list(grasps.joint_names)[:3]}...; "
                           f"the hand given is {hand.name!r} with joints {list(hand.joint_names)[:3]}...")
    lo = hand.joint_lower - JOINT_LIMIT_TOLERANCE_RAD
    hi = hand.joint_upper + JOINT_LIMIT_TOLERANCE_RAD
    for field in ("joints", "pregrasp_joints", "squeeze_joints"):
        th = getattr(grasps, field)
        bad = (th < lo) | (th > hi)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise InvalidGrasp(
                f"{field} of grasp {i} puts joint {hand.joint_names[j]!r} at {th[i, j]:.4g} rad, outside its limits "
                f"[{hand.joint_lower[j]:.4g}, {hand.joint_upper[j]:.4g}] ({int(bad.any(axis=1).sum())} grasps out of range); "
                "clip them with hand.clip_joints"
            )


def worker_ignores_interrupt() -> None:
    """Pool initializer: a worker process ignores Ctrl-C; the parent gets it, stops the pool
    (terminating the workers) and reports one line, instead of every worker printing a traceback."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def work_chunks(k: int, workers: int, largest: int = 4) -> list[list[int]]:
    """Indices 0..k-1 in consecutive chunks for a pool of ``workers``: at most ``largest`` each,
    and small enough that every worker gets one (4 grasps on 2 workers: 2 and 2, not 4 and 0)."""
    size = max(1, min(largest, -(-k // max(1, workers))))
    return [list(range(a, min(a + size, k))) for a in range(0, k, size)]
