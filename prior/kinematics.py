"""Batched, differentiable forward kinematics in torch, built from the :class:`KinematicTree`.

The same chain as the numpy and CasADi backends (see ``optigrasp.kinematics.tree``), for the
training losses of the learned prior. Works in float32 and float64; every input carries a batch
dimension B.
"""

from __future__ import annotations

import numpy as np
import torch

from optigrasp.kinematics.tree import KinematicTree
from optigrasp.rotations import quat_to_matrix

__all__ = ["TorchKinematics", "quat_to_matrix_torch"]


def quat_to_matrix_torch(q: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotation matrices of (B, 4) wxyz quaternions, normalized first."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


class TorchKinematics(torch.nn.Module):
    """Forward kinematics of one hand as a torch module (constants are buffers)."""

    def __init__(self, tree: KinematicTree):
        super().__init__()
        self.tree = tree
        self.register_buffer("body_rot", torch.tensor(quat_to_matrix(tree.body_quat)), persistent=False)
        self.register_buffer("body_pos", torch.tensor(tree.body_pos), persistent=False)
        axes = tree.joint_axis
        K = np.zeros((len(axes), 3, 3))
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
        K = K - K.transpose(0, 2, 1)
        self.register_buffer("axis_skew", torch.tensor(K), persistent=False)
        self.register_buffer("axis_skew2", torch.tensor(K @ K), persistent=False)
        self.register_buffer("anchor", torch.tensor(tree.joint_anchor), persistent=False)
        self.register_buffer("joint_ref", torch.tensor(tree.joint_ref), persistent=False)

    def forward(self, wrist_pos: torch.Tensor, wrist_quat: torch.Tensor, joints: torch.Tensor):
        """World rotations (B, nb, 3, 3) and positions (B, nb, 3) of every body."""
        return self.forward_rot(wrist_pos, quat_to_matrix_torch(wrist_quat), joints)

    def forward_rot(self, wrist_pos: torch.Tensor, R_w: torch.Tensor, joints: torch.Tensor):
        """As :meth:`forward`, with the wrist orientation as (B, 3, 3) rotation matrices."""
        dtype = wrist_pos.dtype
        angles = joints - self.joint_ref.to(dtype)
        s, c = torch.sin(angles)[..., None, None], torch.cos(angles)[..., None, None]
        eye = torch.eye(3, dtype=dtype, device=wrist_pos.device)
        R_joint = eye + s * self.axis_skew.to(dtype) + (1 - c) * self.axis_skew2.to(dtype)  # (B, n, 3, 3)
        body_rot, body_pos, anchor = self.body_rot.to(dtype), self.body_pos.to(dtype), self.anchor.to(dtype)
        rots, poss = [], []
        tree = self.tree
        for b in range(tree.n_bodies):
            p = tree.parent[b]
            R_par, p_par = (R_w, wrist_pos) if p < 0 else (rots[p], poss[p])
            R = R_par @ body_rot[b]
            pos = p_par + (R_par @ body_pos[b, :, None])[..., 0]
            j = tree.joint[b]
            if j >= 0:
                anchor_world = pos + (R @ anchor[j, :, None])[..., 0]
                R = R @ R_joint[:, j]
                pos = anchor_world - (R @ anchor[j, :, None])[..., 0]
            rots.append(R)
            poss.append(pos)
        return torch.stack(rots, dim=1), torch.stack(poss, dim=1)

    def points(self, wrist_pos, wrist_quat, joints, bodies: torch.Tensor, local_points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) world positions of points ``local_points`` (N, 3) fixed in ``bodies`` (N,)."""
        return self.points_rot(wrist_pos, quat_to_matrix_torch(wrist_quat), joints, bodies, local_points)

    def points_rot(self, wrist_pos, wrist_rot, joints, bodies: torch.Tensor, local_points: torch.Tensor) -> torch.Tensor:
        """As :meth:`points`, with the wrist orientation as (B, 3, 3) rotation matrices."""
        R, p = self.forward_rot(wrist_pos, wrist_rot, joints)
        local = local_points.to(wrist_pos.dtype)
        return p[:, bodies] + (R[:, bodies] @ local[..., None])[..., 0]
