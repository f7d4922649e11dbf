"""What produced a result: package versions, git commit, machine. Recorded with every benchmark,
ablation table and grasp file so that numbers can be traced and compared."""

from __future__ import annotations

import functools
import importlib.metadata
import os
import pathlib
import platform
import subprocess

__all__ = ["provenance"]

_PACKAGES = ("optigrasp", "numpy", "scipy", "casadi", "pin", "coal", "mujoco", "torch", "trimesh", "coacd")


@functools.lru_cache(maxsize=None)  # read once per process: 4 ms each, and every result records them
def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def _commit() -> str | None:
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


@functools.lru_cache(maxsize=1)
def _cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows. Worth recording:
    numerical libraries choose their kernels by CPU at run time, and their rounding differs."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(config: dict | None = None) -> dict:
    """A JSON-serializable record: versions, commit, machine, and ``config`` if given."""
    record = {
        "versions": {p: _version(p) for p in _PACKAGES},
        "commit": _commit(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu": _cpu_model(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
        },
    }
    if config is not None:
        record["config"] = config
    return record
