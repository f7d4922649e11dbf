"""The one error hierarchy of optigrasp.

Every error the library raises on bad input derives from :class:`OptigraspError`, so a caller
can catch them all with one ``except`` clause. Messages name the valid choices where there are
any. "No grasp found" is not an error: it is a result with a status and a reason.
"""

from __future__ import annotations

__all__ = [
    "OptigraspError",
    "UnknownHand",
    "HandModelUnavailable",
    "UnsupportedHandModel",
    "InvalidHandMetadata",
    "InvalidGraspFile",
    "InvalidGrasp",
    "InvalidPointCloud",
    "InvalidMesh",
    "UnknownObject",
    "InvalidConfig",
    "InvalidDataset",
    "RenderUnavailable",
    "CompilerUnavailable",
    "InvalidCheckpoint",
    "UnknownBody",
]


class OptigraspError(Exception):
    """Root of every error raised by optigrasp on bad input or an unusable environment."""


class UnknownHand(OptigraspError, LookupError):
    """A hand name that optigrasp does not know; the message lists the known ones."""

    def __init__(self, name: str, known: list[str]):
        self.name = name
        self.known = list(known)
        super().__init__(f"unknown hand {name!r}; known hands: {', '.join(self.known)}")


class HandModelUnavailable(OptigraspError):
    """The MJCF of a hand cannot be resolved (no download, no local MENAGERIE_ROOT)."""


class UnsupportedHandModel(OptigraspError):
    """A hand MJCF uses a feature optigrasp's kinematics does not handle (e.g. ball joints)."""


class InvalidHandMetadata(OptigraspError):
    """A hand metadata file under assets/hands is missing a field or disagrees with its MJCF."""


class InvalidGraspFile(OptigraspError):
    """A grasp file with missing keys, wrong shapes or a pickle inside."""


class InvalidGrasp(OptigraspError, ValueError):
    """Grasp arrays of the wrong shape, non-finite values or non-unit quaternions."""


class InvalidPointCloud(OptigraspError, ValueError):
    """A point cloud that cannot be planned on; the message says what is wrong with it."""


class InvalidMesh(OptigraspError, ValueError):
    """A mesh that cannot serve as an object (empty, degenerate, not repairable)."""


class UnknownObject(OptigraspError, LookupError):
    """An object name not in optigrasp's object sets."""


class InvalidConfig(OptigraspError, ValueError):
    """A configuration field out of its valid range."""


class InvalidDataset(OptigraspError):
    """A grasp dataset directory whose index or shards are missing or inconsistent."""


class RenderUnavailable(OptigraspError):
    """No OpenGL context could be created for offscreen rendering."""


class CompilerUnavailable(OptigraspError):
    """A compiled refinement problem (``RefineConfig(jit=True)``) was asked for, but no C
    compiler could build it; the message names the compiler tried and its output."""


class InvalidCheckpoint(OptigraspError):
    """A model checkpoint that is missing, unreadable, or made for another hand or joint order."""


class UnknownBody(OptigraspError, KeyError):
    """A body name that the hand's kinematic tree does not have; the message lists the bodies."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""
