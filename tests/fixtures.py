"""Paths of the fixtures shipped with the test suite (tests/data)."""

import pathlib

DATA = pathlib.Path(__file__).resolve().parent / "data"
JUDGE_CASES = DATA / "judge-cases"
