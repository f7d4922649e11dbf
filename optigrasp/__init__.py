"""optigrasp: dexterous grasp planning for multi-finger robot hands.

Public names are re-exported here and imported on first use, so that ``import optigrasp`` stays
light (no MuJoCo, torch or CasADi until they are needed).
"""

from __future__ import annotations

import importlib

from optigrasp.errors import *  # noqa: F403  (the error hierarchy is tiny and always needed)
from optigrasp.errors import __all__ as _errors

__version__ = "0.1.0"

_LAZY = {
    "load_hand": "optigrasp.hands",
    "known_hands": "optigrasp.hands",
    "HandModel": "optigrasp.hands",
    "DEFAULT_HAND": "optigrasp.hands",
    "GraspSet": "optigrasp.grasps",
    "plan_grasp": "optigrasp.planner",
    "PlanConfig": "optigrasp.planner",
    "load_object": "optigrasp.objects",
    "ObjectGeometry": "optigrasp.geometry",
    "PointCloud": "optigrasp.cloud",
    "refine": "optigrasp.solvers.refine",
    "judge": "optigrasp.evaluation.judge",
}

__all__ = sorted([*_errors, *_LAZY, "__version__"])


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'optigrasp' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
