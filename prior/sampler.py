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
from optigrasp.errors import InvalidCheckpoint, InvalidConfig
from optigrasp.grasps import GraspSet
from optigrasp.prior.checkpoint import load_checkpoint, shipped_checkpoint
from optigrasp.prior.cvae import CVAEConfig, GraspCodec, GraspCVAE, grasp_codec, support_condition
from optigrasp.rotations import matrix_to_quat

__all__ = ["GraspPrior", "KIND", "SUPPORT_VARIANT", "shipped_prior", "shipped_support_prior"]

KIND = "cvae"
SUPPORT_VARIANT = "support"  # the shipped prior that reads a support plane: cvae_<hand>_support.pt


class GraspPrior:
    """A trained grasp CVAE for one hand."""

    def __init__(self, hand, model: GraspCVAE, sidecar: dict):
        self.hand = hand
        self.model = model.eval()
        self.codec = grasp_codec(hand, model.config.origin)
        self.sidecar = sidecar
        self.config = model.config

    @classmethod
    def load(cls, hand="allegro", path=None, support: bool = False) -> "GraspPrior":
        """The prior of ``hand`` (a name or a HandModel) from ``path``, or the shipped checkpoint
        (``support``: the shipped one that reads a support plane).

        Raises InvalidCheckpoint when there is none, or it was made for another hand or joint order.
        """
        from optigrasp.hands import load_hand

        hand = load_hand(hand) if isinstance(hand, str) else hand
        path = shipped_checkpoint(KIND, hand.name, SUPPORT_VARIANT if support else None) if path is None else path
        state, sidecar = load_checkpoint(path, KIND, hand)
        model = GraspCVAE(CVAEConfig.from_dict(sidecar["config"]), GraspCodec(hand.joint_lower, hand.joint_upper).size)
        model.load_state_dict(state)
        return cls(hand, model, sidecar)

    def canonical_cloud(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the encoder's input points in the canonical frame, the canonical frame's 4×4 pose)."""
        T = principal_frame(points)
        local = (points - T[:3, 3]) @ T[:3, :3]
        return local[farthest_point_sampling(local, self.config.n_points)], T

    @property
    def reads_support(self) -> bool:
        """Whether the model was trained with a support plane as a condition (``sample(support_plane=)``)."""
        return bool(self.config.support)

    @torch.no_grad()
    def sample(self, cloud, num_grasps: int, seed: int = 0, meta: dict | None = None, temperature: float = 1.0,
               support_plane=None) -> GraspSet:
        """``num_grasps`` grasps for ``cloud`` (N, 3) in its frame, from latents drawn with ``seed``
        from N(0, ``temperature``² I) (below 1: nearer the decoder's mean grasps, less spread).

        ``support_plane``: the table the object stands on (a :class:`~optigrasp.support.SupportPlane`
        or its (a, b, c, d), in the cloud's frame), for a model that reads one (``reads_support``;
        another raises InvalidConfig): the grasps are drawn among those it leaves.
        """
        check_count("num_grasps", num_grasps)
        if not (isinstance(temperature, (int, float)) and 0 < temperature <= 10):
            raise InvalidConfig(f"temperature must be a number in (0, 10]; got {temperature!r}")
        points = PointCloud(cloud).points
        local, T = self.canonical_cloud(points)
        condition = None
        if support_plane is not None:
            from optigrasp.support import support_plane_of

            if not self.reads_support:
                raise InvalidConfig("this prior was trained without a support plane; load one trained with `--support`")
            plane = support_plane_of(support_plane)
            # the plane n·x = d in the canonical frame x = R_c x' + c: (R_cᵀ n)·x' = d − n·c
            condition = support_condition(T[:3, :3].T @ plane.normal, plane.offset - plane.normal @ T[:3, 3])
        g = torch.Generator().manual_seed(int(seed))
        z = float(temperature) * torch.randn(int(num_grasps), self.config.latent, generator=g)
        x = torch.tensor(local, dtype=torch.float32)[None]
        features = self.model.object_encoder(x).expand(int(num_grasps), -1)
        t, R, _, joints = self.codec.decode(self.model.decode(features, z, condition))
        R_c, c = T[:3, :3], T[:3, 3]
        wrist_pos = t.double().numpy() @ R_c.T + c
        wrist_rot = R_c @ R.double().numpy()
        joints = self.hand.clip_joints(joints.double().numpy())
        info = {"producer": "cvae", "seed": int(seed), "temperature": float(temperature),
                **({"support_plane": [float(v) for v in plane.coefficients]} if support_plane is not None else {}), "checkpoint": {"commit": self.sidecar.get("provenance", {}).get("commit"),
                                                                       **{k: self.sidecar.get(k) for k in ("dataset_hash", "config")}}}
        return GraspSet.from_grasps(self.hand, wrist_pos, matrix_to_quat(wrist_rot), joints, meta={**info, **(meta or {})})


@functools.lru_cache(maxsize=8)
def _shipped(hand_name: str, xml_path: str, support: bool = False) -> GraspPrior:
    from optigrasp.hands import load_hand

    return GraspPrior.load(load_hand(hand_name), support=support)


def shipped_prior(hand) -> GraspPrior:
    """The shipped prior of ``hand`` (a HandModel), loaded once per process."""
    return _shipped(hand.name, str(hand.xml_path))


def shipped_support_prior(hand) -> GraspPrior | None:
    """The shipped prior of ``hand`` that reads a support plane, loaded once per process; None
    when the hand ships none."""
    try:
        shipped_checkpoint(KIND, hand.name, SUPPORT_VARIANT)
    except InvalidCheckpoint:
        return None
    return _shipped(hand.name, str(hand.xml_path), True)
