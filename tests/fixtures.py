"""Paths of the fixtures shipped with the test suite (tests/data)."""

import pathlib

DATA = pathlib.Path(__file__).resolve().parent / "data"
JUDGE_CASES = DATA / "judge-cases"


def loss_before_and_after_a_step(loss, optimizer) -> tuple[float, float]:
    """``loss()`` (a scalar tensor function of the optimizer's parameters) before and after one step on it."""
    before = loss()
    optimizer.zero_grad()
    before.backward()
    optimizer.step()
    return before.item(), loss().item()


def far_from(points, distance_m, rng, n=20):
    """``n`` points of ``points``' box grown by 3 cm, each at least ``distance_m`` from every point."""
    import numpy as np
    from scipy.spatial import cKDTree

    candidates = rng.uniform(points.min(0) - 0.03, points.max(0) + 0.03, (50 * n, 3))
    far = candidates[cKDTree(points).query(candidates)[0] >= distance_m]
    assert len(far) >= n
    return far[:n]
