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
