"""Forward kinematics in numpy through Pinocchio, built from the :class:`KinematicTree`.

Pinocchio's MJCF parser misplaces these hands (it drops the root body's pose and ignores
couplings), so the Pinocchio model is assembled here from the compiled MuJoCo model instead:
a free-flyer root for the wrist, one ``JointModelRevoluteUnaligned`` per hinge placed at its
anchor, and one BODY frame per MuJoCo body.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from optigrasp.kinematics.tree import KinematicTree
from optigrasp.rotations import quat_to_matrix, wxyz_to_xyzw

__all__ = ["PinocchioKinematics"]


class PinocchioKinematics:
    """Pinocchio model of a hand whose free-flyer is the hand's root (MJCF world) frame."""

    def __init__(self, tree: KinematicTree):
        self.tree = tree
        model = pin.Model()
        model.name = "hand"
        root_joint = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "wrist")
        # For every body: the Pinocchio joint it moves with and its placement in that joint frame.
        body_joint = np.zeros(tree.n_bodies, dtype=int)
        body_in_joint = []
        self.frame_ids = np.zeros(tree.n_bodies, dtype=int)
        for b in range(tree.n_bodies):
            p = tree.parent[b]
            parent_joint = root_joint if p < 0 else body_joint[p]
            parent_in_joint = pin.SE3.Identity() if p < 0 else body_in_joint[p]
            local = pin.SE3(quat_to_matrix(tree.body_quat[b]), tree.body_pos[b])
            j = tree.joint[b]
            if j < 0:
                body_joint[b] = parent_joint
                body_in_joint.append(parent_in_joint * local)
            else:
                anchor = pin.SE3(np.eye(3), tree.joint_anchor[j])
                body_joint[b] = model.addJoint(
                    int(parent_joint),
                    pin.JointModelRevoluteUnaligned(tree.joint_axis[j]),
                    parent_in_joint * local * anchor,
                    tree.joint_names[j],
                )
                body_in_joint.append(anchor.inverse())
            self.frame_ids[b] = model.addFrame(
                pin.Frame(tree.body_names[b], int(body_joint[b]), body_in_joint[b], pin.FrameType.BODY)
            )
        self.model = model
        self.data = model.createData()
        self._frames = [int(f) for f in self.frame_ids]

    def configuration(self, wrist_pos: np.ndarray, wrist_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """Pinocchio configuration vector [t, quat xyzw, joints − ref] of one grasp."""
        q = np.empty(self.model.nq)
        q[:3] = wrist_pos
        q[3:7] = wxyz_to_xyzw(np.asarray(wrist_quat, dtype=float) / np.linalg.norm(wrist_quat))
        q[7:] = np.asarray(joints, dtype=float) - self.tree.joint_ref
        return q

    def body_poses(self, wrist_pos: np.ndarray, wrist_quat: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """World (object-frame) 4×4 poses (nb, 4, 4) of every body of the tree."""
        pin.framesForwardKinematics(self.model, self.data, self.configuration(wrist_pos, wrist_quat, joints))
        # read into one preallocated array (the forward kinematics takes ~1 µs, reading the
        # placements out of Pinocchio most of the call: this way a third less than np.stack)
        out = np.empty((len(self._frames), 4, 4))
        oMf = self.data.oMf
        for i, f in enumerate(self._frames):
            out[i] = oMf[f].homogeneous
        return out
