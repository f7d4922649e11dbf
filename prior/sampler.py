"""``GraspPrior``: coarse grasps for a point cloud from a trained CVAE.

    prior = GraspPrior.load(hand="allegro")          # the shipped checkpoint
    grasps = prior.sample(cloud, 64, seed=0)         # GraspSet, in the cloud's frame

The cloud is validated (:class:`~optigrasp.cloud.PointCloud`), put in its canonical frame
(:func:`optigrasp.cloud.principal_frame`), reduced to the encoder's ``n_points`` by farthest point
sampling; latents are drawn from N(0, I) with the given seed and decoded in one batch; the
grasps are taken back to the cloud's frame, their joints clipped to the limits, and given the
hand's pregrasp and squeeze postures.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from optigrasp.cloud import PointCloud, principal_frame
from optigrasp.contacts import farthest_point_sampling
from optigrasp.checks import check_count
from optigrasp.errors import InvalidConfig
from optigrasp.grasps import GraspSet
from optigrasp.prior.checkpoint import load_checkpoint, shipped_checkpoint
from optigrasp.prior.cvae import CVAEConfig, GraspCodec, GraspCVAE, grasp_codec
from optigrasp.rotations import matrix_to_quat

__all__ = ["GraspPrior", "KIND", "shipped_prior"]

KIND = "cvae"


class GraspPrior:
    """A trained grasp CVAE for one hand."""

    def __init__(self, hand, model: GraspCVAE, sidecar: dict):
        self.hand = hand
        self.model = model.eval()
        self.codec = grasp_codec(hand, model.config.origin)
        self.sidecar = sidecar
        self.config = model.config

    @classmethod
    def load(cls, hand="allegro", path=None) -> "GraspPrior":
        """The prior of ``hand`` (a name or a HandModel) from ``path``, or the shipped checkpoint.

        Raises InvalidCheckpoint when there is none, or it was made for another hand or joint order.
        """
        from optigrasp.hands import load_hand

        hand = load_hand(hand) if isinstance(hand, str) else hand
        path = shipped_checkpoint(KIND, hand.name) if path is None else path
        state, sidecar = load_checkpoint(path, KIND, hand)
        model = GraspCVAE(CVAEConfig.from_dict(sidecar["config"]), GraspCodec(hand.joint_lower, hand.joint_upper).size)
        model.load_state_dict(state)
        return cls(hand, model, sidecar)

    def canonical_cloud(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the encoder's input points in the canonical frame, the canonical frame's 4×4 pose)."""
        T = principal_frame(points)
        local = (points - T[:3, 3]) @ T[:3, :3]
        return local[farthest_point_sampling(local, self.config.n_points)], T

    @torch.no_grad()
    def sample(self, cloud, num_grasps: int, seed: int = 0, meta: dict | None = None, temperature: float = 1.0) -> GraspSet:
        """``num_grasps`` grasps for ``cloud`` (N, 3) in its frame, from latents drawn with ``seed``
        from N(0, ``temperature``² I) (below 1: nearer the decoder's mean grasps, less spread)."""
        check_count("num_grasps", num_grasps)
        if not (isinstance(temperature, (int, float)) and 0 < temperature <= 10):
            raise InvalidConfig(f"temperature must be a number in (0, 10]; got {temperature!r}")
        points = PointCloud(cloud).points
        local, T = self.canonical_cloud(points)
        g = torch.Generator().manual_seed(int(seed))
        z = float(temperature) * torch.randn(int(num_grasps), self.config.latent, generator=g)
        x = torch.tensor(local, dtype=torch.float32)[None]
        features = self.model.object_encoder(x).expand(int(num_grasps), -1)
        t, R, _, joints = self.codec.decode(self.model.decode(features, z))
        R_c, c = T[:3, :3], T[:3, 3]
        wrist_pos = t.double().numpy() @ R_c.T + c
        wrist_rot = R_c @ R.double().numpy()
        joints = self.hand.clip_joints(joints.double().numpy())
        info = {"producer": "cvae", "seed": int(seed), "temperature": float(temperature), "checkpoint": {"commit": self.sidecar.get("provenance", {}).get("commit"),
                                                                       **{k: self.sidecar.get(k) for k in ("dataset_hash", "config")}}}
        return GraspSet.from_grasps(self.hand, wrist_pos, matrix_to_quat(wrist_rot), joints, meta={**info, **(meta or {})})


@functools.lru_cache(maxsize=4)
def _shipped(hand_name: str, xml_path: str) -> GraspPrior:
    from optigrasp.hands import load_hand

    return GraspPrior.load(load_hand(hand_name))


def shipped_prior(hand) -> GraspPrior:
    """The shipped prior of ``hand`` (a HandModel), loaded once per process."""
    return _shipped(hand.name, str(hand.xml_path))
