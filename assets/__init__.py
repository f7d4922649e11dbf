"""Data that ships with optigrasp: hand metadata, object sets, datasets and checkpoints.

This package holds files only; ``path(*parts)`` locates one of them.
"""

from __future__ import annotations

import pathlib

__all__ = ["ROOT", "path"]

ROOT = pathlib.Path(__file__).resolve().parent


def path(*parts: str) -> pathlib.Path:
    """Path of a file shipped under assets/, e.g. ``path("hands", "allegro.json")``."""
    return ROOT.joinpath(*parts)
