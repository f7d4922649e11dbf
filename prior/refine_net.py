"""DVGG's learned refinement: a network that maps a grasp and its contact candidates' distances to a correction.

    refiner = LearnedRefiner.load(hand="allegro")          # the shipped checkpoint
    grasps = refiner.refine(geometry, coarse, steps=2)     # GraspSet, in the geometry's frame

One step reads, in the canonical frame of the object's surface samples
(:func:`optigrasp.cloud.principal_frame`): the grasp vector (``optigrasp.prior.cvae.GraspCodec``)
and, for each of the hand's contact candidates, its distance to the nearest cloud point signed by
that point's normal, the normal, and the offset to that point (both scaled by ``FEATURE_SCALE_M``).
An MLP outputs a residual Δg added to the grasp vector (its last layer starts at zero: an untrained
step returns its input). The step is applied 1, 2 or 3 times, each time with the features of the
grasp it has reached.

Losses (each a mean over the batch; distances in metres), self-supervised, no target grasps:

- ``contact`` (the seed's L_CE): the distance to the cloud of the contact candidates that lie
  within ``contact_threshold_m`` (T = 2 cm) of it at the step's input — the candidates near the
  object are pulled onto it, the far ones left alone. (The NLP counts the distance *above* T as its
  contact energy and pulls the touching candidates to the surface with its touch term; the seed's
  network had only this loss to make contact, so it follows the seed.)
- ``penetration`` (L_P): depth of the hand points (contact candidates and collision-geom key
  points, each with its geom's radius) inside the cloud, the inside judged by the nearest cloud
  point's normal, as the CVAE's penetration loss;
- ``distance`` (L_D): the mean displacement of the hand points from the step's input grasp.

Training (``optigrasp.prior.refine_train``) feeds it the CVAE's samples on the training objects.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import torch
from torch import nn

from optigrasp.checks import check_count
from optigrasp.cloud import principal_frame
from optigrasp.contacts import farthest_point_sampling
from optigrasp.errors import InvalidConfig
from optigrasp.grasps import GraspSet
from optigrasp.prior.checkpoint import load_checkpoint, shipped_checkpoint
from optigrasp.prior.cvae import GraspCodec, HandPoints, LossWeights, _mlp, grasp_codec
from optigrasp.rotations import matrix_to_quat, quat_to_matrix

__all__ = ["RefineNetConfig", "RefineNet", "LearnedRefiner", "refine_losses", "candidate_features", "LOSS_NAMES", "KIND", "MAX_STEPS", "shipped_refiner"]

KIND = "refine"
LOSS_NAMES = ("contact", "penetration", "distance")
FEATURE_SCALE_M = 0.02  # distances and offsets enter the network divided by this, clipped to ±5
MAX_STEPS = 3


@dataclasses.dataclass(frozen=True)
class RefineNetConfig(LossWeights):
    """Sizes and loss weights of the refinement network.

    Attributes:
        width: hidden width of the MLP (two hidden layers).
        n_points: cloud points the features and losses see (farthest point sampling).
        contact_threshold_m: T of the contact loss.
        weights: loss weights by name (``contact``, ``penetration``, ``distance``).
    """

    width: int = 256
    n_points: int = 1024
    contact_threshold_m: float = 0.02
    weights: tuple[tuple[str, float], ...] = (("contact", 1.0), ("penetration", 10.0), ("distance", 0.3))
    loss_names = LOSS_NAMES

    def __post_init__(self):
        for name in ("width", "n_points"):
            check_count(name, getattr(self, name))
        if not self.contact_threshold_m > 0:
            raise InvalidConfig("contact_threshold_m must be > 0")
        self._check_weights()


def _nearest(points: torch.Tensor, cloud: torch.Tensor, normals: torch.Tensor):
    """(distance to the nearest cloud point, that point, its normal) for (B, P, 3) points."""
    D = torch.cdist(points, cloud)
    d, idx = D.min(dim=2)
    near = torch.gather(cloud, 1, idx[..., None].expand(-1, -1, 3))
    n = torch.gather(normals, 1, idx[..., None].expand(-1, -1, 3))
    return d, near, n


def candidate_features(hand_points: HandPoints, codec: GraspCodec, g: torch.Tensor, cloud: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """(B, 7 · n_candidates) features of grasp vectors ``g``: signed distance, normal, offset per candidate."""
    t, R, _, joints = codec.decode(g)
    P = hand_points(t, R, joints)[:, : hand_points.n_contact]
    _, near, n = _nearest(P, cloud, normals)
    offset = near - P
    signed = -(offset * n).sum(-1, keepdim=True)
    f = torch.cat([signed / FEATURE_SCALE_M, n, offset / FEATURE_SCALE_M], dim=-1).clamp(-5.0, 5.0)
    return f.flatten(1)


class RefineNet(nn.Module):
    """One refinement step: grasp vector and candidate features → the corrected grasp vector."""

    def __init__(self, config: RefineNetConfig, grasp_size: int, n_candidates: int):
        super().__init__()
        self.config = config
        self.mlp = _mlp([grasp_size + 7 * n_candidates, config.width, config.width, grasp_size])
        last = self.mlp[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)

    def forward(self, g: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        out = g + self.mlp(torch.cat([g, features], dim=-1))
        return torch.cat([out[..., :9], out[..., 9:].clamp(-1.0, 1.0)], dim=-1)  # joints stay within limits


def refine_losses(hand_points: HandPoints, codec: GraspCodec, g_in: torch.Tensor, g_out: torch.Tensor,
                  cloud: torch.Tensor, normals: torch.Tensor, config: RefineNetConfig) -> dict:
    """The named losses (module docstring) of one step from ``g_in`` to ``g_out``."""
    t, R, _, joints = codec.decode(g_out)
    H = hand_points(t, R, joints)
    with torch.no_grad():
        t0, R0, _, j0 = codec.decode(g_in)
        H0 = hand_points(t0, R0, j0)
        d0 = torch.cdist(H0[:, : hand_points.n_contact], cloud).min(dim=2).values
        near_mask = (d0 < config.contact_threshold_m).float()
    d, near, n = _nearest(H, cloud, normals)
    nc = hand_points.n_contact
    out = {"contact": ((d[:, :nc] * near_mask).sum(1) / near_mask.sum(1).clamp_min(1.0)).mean()}
    signed = ((H - near) * n).sum(-1) - hand_points.radius
    out["penetration"] = torch.relu(-signed).mean()
    out["distance"] = (H - H0).norm(dim=-1).mean()
    return out


def total_loss(losses: dict, config: RefineNetConfig) -> torch.Tensor:
    return sum(config.weight(n) * losses[n] for n in LOSS_NAMES)


class LearnedRefiner:
    """A trained refinement network for one hand."""

    def __init__(self, hand, model: RefineNet, sidecar: dict):
        self.hand = hand
        self.model = model.eval()
        self.codec = grasp_codec(hand, sidecar.get("cvae_origin", "wrist"))  # the vectors of the CVAE it was trained on
        self.hand_points = HandPoints(hand)
        self.sidecar = sidecar
        self.config = model.config
        self._cloud = (None, None)  # (geometry, its tensors): a planner refines chunk after chunk on one geometry

    @classmethod
    def load(cls, hand="allegro", path=None) -> "LearnedRefiner":
        """The refinement network of ``hand`` from ``path``, or the shipped checkpoint.

        Raises InvalidCheckpoint when there is none, it is of another kind, or made for another
        hand or joint order.
        """
        from optigrasp.hands import load_hand

        hand = load_hand(hand) if isinstance(hand, str) else hand
        path = shipped_checkpoint(KIND, hand.name) if path is None else path
        state, sidecar = load_checkpoint(path, KIND, hand)
        model = RefineNet(RefineNetConfig.from_dict(sidecar["config"]), GraspCodec(hand.joint_lower, hand.joint_upper).size,
                          len(hand.contact_candidates))
        try:
            model.load_state_dict(state)
        except RuntimeError as e:
            from optigrasp.errors import InvalidCheckpoint

            raise InvalidCheckpoint(f"{path}: tensors do not fit the network its sidecar describes ({e})") from None
        return cls(hand, model, sidecar)

    def cloud_tensors(self, obj) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """(points, normals) of ``obj``'s surface samples in their canonical frame, (1, n, 3) each, and that frame's pose."""
        if self._cloud[0] is obj:
            return self._cloud[1]
        pts, nrm = obj.surface_points, obj.surface_normals
        keep = farthest_point_sampling(pts, min(self.config.n_points, len(pts)))
        pts, nrm = pts[keep], nrm[keep]
        T = principal_frame(pts)
        R, c = T[:3, :3], T[:3, 3]
        f = lambda a: torch.tensor(np.ascontiguousarray(a), dtype=torch.float32)[None]  # noqa: E731
        tensors = (f((pts - c) @ R), f(nrm @ R), T)
        self._cloud = (obj, tensors)
        return tensors

    @torch.no_grad()
    def refine(self, obj, grasps: GraspSet, steps: int = 1) -> GraspSet:
        """``grasps`` after ``steps`` (1–3) learned steps on ``obj`` (an ObjectGeometry), in its frame.

        The result has the hand's pregrasp and squeeze postures, status ``learned``, and
        ``meta["seconds"]`` the wall time of the whole batch.
        """
        if not (isinstance(steps, int) and 1 <= steps <= MAX_STEPS):
            raise InvalidConfig(f"steps must be 1, 2 or 3; got {steps!r}")
        t_start = time.perf_counter()
        if len(grasps) == 0:
            return grasps
        cloud, normals, T = self.cloud_tensors(obj)
        R_c, c = T[:3, :3], T[:3, 3]
        f = lambda a: torch.tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
        k = len(grasps)
        t = f((grasps.wrist_pos - c) @ R_c)
        R = f(R_c.T @ quat_to_matrix(grasps.wrist_quat))
        g = self.codec.encode(t, R, f(self.hand.clip_joints(grasps.joints)))
        cloud_b, normals_b = cloud.expand(k, -1, -1), normals.expand(k, -1, -1)
        for _ in range(steps):
            g = self.model(g, candidate_features(self.hand_points, self.codec, g, cloud_b, normals_b))
        t, R, _, joints = self.codec.decode(g)
        wrist_pos = t.double().numpy() @ R_c.T + c
        wrist_rot = R_c @ R.double().numpy()
        joints = self.hand.clip_joints(joints.double().numpy())
        meta = {**grasps.meta, "refine": f"learned x{steps}", "seconds": time.perf_counter() - t_start,
                "checkpoint": {"commit": self.sidecar.get("provenance", {}).get("commit"),
                               **{k_: self.sidecar.get(k_) for k_ in ("config", "prior_checkpoint")}}}
        return GraspSet.from_grasps(self.hand, wrist_pos, matrix_to_quat(wrist_rot), joints,
                                    status=np.full(k, "learned"), meta=meta)


@functools.lru_cache(maxsize=4)
def _shipped(hand_name: str, xml_path: str) -> LearnedRefiner:
    from optigrasp.hands import load_hand

    return LearnedRefiner.load(load_hand(hand_name))


def shipped_refiner(hand) -> LearnedRefiner:
    """The shipped refinement network of ``hand`` (a HandModel), loaded once per process."""
    return _shipped(hand.name, str(hand.xml_path))
