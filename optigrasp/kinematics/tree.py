"""The kinematic tree of a hand, read from the compiled ``mujoco.MjModel``.

The compiled model is the single source of truth: body placements (``body_pos``, ``body_quat``
relative to the parent body), hinge joints (``jnt_pos`` anchor and ``jnt_axis`` in the body frame,
``qpos0`` reference). Every kinematics backend (Pinocchio, CasADi, torch) is built from this tree,
and MuJoCo's own ``mj_kinematics`` is its reference:

    T_b(q) = T_parent · [R(body_quat), body_pos] · Tr(a) · Rot(axis, q_j − q0_j) · Tr(−a)

for a body b with hinge joint j anchored at a (body frame); T_b = T_parent · [R, p] without one.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from optigrasp.errors import UnknownBody, UnsupportedHandModel

__all__ = ["KinematicTree", "is_below"]


@dataclasses.dataclass(frozen=True)
class KinematicTree:
    """Bodies of a hand below its root frame, in MuJoCo's order (parents before children).

    Attributes:
        body_names: (nb,) names of the hand's bodies (the free root body excluded).
        parent: (nb,) index of each body's parent in ``body_names``; -1 for the root frame.
        body_pos: (nb, 3) body position in its parent frame, m.
        body_quat: (nb, 4) body orientation in its parent frame, wxyz.
        joint: (nb,) index into the joint vector of the body's hinge, -1 if welded.
        joint_names: (n,) hinge names in MuJoCo's qpos order.
        joint_axis: (n, 3) unit hinge axis in its body frame.
        joint_anchor: (n, 3) hinge anchor in its body frame, m.
        joint_ref: (n,) MuJoCo's qpos0 of each hinge, rad (the angle of zero rotation).
    """

    body_names: tuple[str, ...]
    parent: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    joint: np.ndarray
    joint_names: tuple[str, ...]
    joint_axis: np.ndarray
    joint_anchor: np.ndarray
    joint_ref: np.ndarray

    def __post_init__(self):
        for name in ("parent", "body_pos", "body_quat", "joint", "joint_axis", "joint_anchor", "joint_ref"):
            getattr(self, name).setflags(write=False)

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    def body_index(self, name: str) -> int:
        try:
            return self.body_names.index(name)
        except ValueError:
            raise UnknownBody(f"no body {name!r}; bodies: {', '.join(self.body_names)}") from None

    @classmethod
    def from_mjmodel(cls, model: mujoco.MjModel, root_body: int) -> "KinematicTree":
        """Tree of the bodies below ``root_body`` (the free-floating hand root) of ``model``.

        Every body below the root must carry at most one joint, a hinge.
        """
        below = [b for b in range(model.nbody) if is_below(model, b, root_body)]
        index = {b: i for i, b in enumerate(below)}
        parent, joint = [], []
        joint_names, axes, anchors, refs = [], [], [], []
        for b in below:
            pid = int(model.body_parentid[b])
            parent.append(-1 if pid == root_body else index[pid])
            n_jnt = int(model.body_jntnum[b])
            if n_jnt == 0:
                joint.append(-1)
                continue
            j = int(model.body_jntadr[b])
            if n_jnt > 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise UnsupportedHandModel(
                    f"body {model.body(b).name!r} has {n_jnt} joint(s) of type "
                    f"{mujoco.mjtJoint(model.jnt_type[j]).name}; optigrasp supports one hinge per body"
                )
            joint.append(len(joint_names))
            joint_names.append(model.joint(j).name)
            axes.append(model.jnt_axis[j] / np.linalg.norm(model.jnt_axis[j]))
            anchors.append(model.jnt_pos[j].copy())
            refs.append(float(model.qpos0[model.jnt_qposadr[j]]))
        qpos_order = np.argsort([model.jnt_qposadr[model.joint(n).id] for n in joint_names])
        if not np.array_equal(qpos_order, np.arange(len(joint_names))):
            raise UnsupportedHandModel("hinge joints are not in body order in qpos")
        return cls(
            body_names=tuple(model.body(b).name for b in below),
            parent=np.array(parent, dtype=int),
            body_pos=np.array([model.body_pos[b] for b in below], dtype=float),
            body_quat=np.array([model.body_quat[b] for b in below], dtype=float),
            joint=np.array(joint, dtype=int),
            joint_names=tuple(joint_names),
            joint_axis=np.array(axes, dtype=float).reshape(-1, 3),
            joint_anchor=np.array(anchors, dtype=float).reshape(-1, 3),
            joint_ref=np.array(refs, dtype=float),
        )


def is_below(model: mujoco.MjModel, body: int, root: int) -> bool:
    """Whether ``body`` is a descendant of ``root`` in ``model``."""
    b = body
    while b != 0:
        b = int(model.body_parentid[b])
        if b == root:
            return True
    return False
