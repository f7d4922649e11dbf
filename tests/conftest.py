"""Shared fixtures. Randomness in tests comes only from seeded generators."""

from __future__ import annotations

import os

import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on machines without a display
# Convex pieces computed by tests go to a throwaway cache, not the user's.
os.environ["OPTIGRASP_CACHE_DIR"] = tempfile.mkdtemp(prefix="optigrasp-test-cache-")
# The suite builds refinement problems in many configurations, each of which RefineConfig's
# jit="auto" would compile (about 25 s): here they stay interpreted. Compiled and interpreted
# functions give bitwise the same iterates (tests/test_solvers.py compiles one to check).
os.environ.setdefault("OPTIGRASP_JIT", "0")

import numpy as np
import pytest

import optigrasp
from optigrasp.hands import known_hands


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(params=known_hands())
def hand(request):
    return optigrasp.load_hand(request.param)


@pytest.fixture
def allegro():
    return optigrasp.load_hand("allegro")


def random_grasps(hand, rng, k):
    """k random wrist poses (within 0.2 m) and joint vectors within limits."""
    from optigrasp.rotations import random_quat

    t = rng.uniform(-0.2, 0.2, size=(k, 3))
    q = random_quat(rng, k)
    th = rng.uniform(hand.joint_lower, hand.joint_upper, size=(k, hand.n_joints))
    return t, q, th
