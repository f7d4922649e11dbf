"""DVGG's grasp CVAE: an object encoder, q(z | cloud, grasp) and p(grasp | z, cloud), and its losses.

Grasp vector (in the cloud's canonical frame, :func:`optigrasp.cloud.principal_frame`), of size 9 + n:
the translation of the hand's origin point / ``TRANSLATION_SCALE`` (``CVAEConfig.origin``: the
wrist itself, or the centre of the contact candidates at the open posture, a point fixed in the
wrist frame — on Shadow the wrist frame sits 36 cm from the fingers, and a rotation error then
moves the whole hand by its lever), the continuous 6-D rotation (the first two columns
of the wrist rotation matrix, Zhou et al. 2019), and the joints mapped to [−1, 1] by their
limits. Object encoders: ``pointnet`` (a shared per-point MLP and a max over points) or ``bps``
(a basis point set: the distance from each of a fixed set of points to the cloud, as GrabNet
does, then an MLP). Both are invariant to the order of the points.

Losses of the seed (each a mean over the batch; distances in metres):

- ``kl``: KL(q(z | ·) ‖ N(0, I)), summed over the latent dimensions;
- ``hand``: mean distance between the predicted and the true hand points (the contact
  candidates plus the key points of the collision geoms), through the torch kinematics;
- ``joint``: L1 of the normalized joints;
- ``contact_h2o``: distance to the cloud of the contact candidates that touch the object in the
  true grasp (within ``CONTACT_M``);
- ``contact_o2h``: for the cloud points near the true hand (within ``NEAR_M``), the error of
  their distance to the predicted hand;
- ``penetration``: depth of the predicted hand points inside the cloud, the inside judged by the
  normal of the nearest cloud point.

Beyond the seed, two terms on grasps decoded from the prior, z ~ N(0, I) — what sampling draws —
rather than from q(z | ·): the seed's terms see only reconstructions, which lie near the
(non-penetrating) data, while samples from the prior averaged over the latent's modes sit inside
the object (measured: docs/prior.md):

- ``sample_penetration``: depth of the sampled grasp's hand points inside the object;
- ``sample_contact``: distance to the surface of the sampled grasp's contact candidates within
  ``SAMPLE_CONTACT_M`` of it (DVGG's contact energy with its 2 cm threshold), so that the samples
  leave the object toward its surface, not away from it.

Both read a signed distance: in training, each object's grid (``optigrasp.prior.data.SDFGrids``,
inside by the cloud's convex pieces: the nearest normal misjudges points deep inside, where
the samples are); without one, the nearest cloud point's normal as for ``penetration``.

**A support plane as a condition** (``CVAEConfig.support``): the object stands on a table, and a
grasp that reaches below it is of no use. Encoder and decoder then also read ``SUPPORT_SIZE``
numbers — a flag (1: a plane is given), the plane's unit normal (toward the free side) and its
offset / ``TRANSLATION_SCALE``, in the canonical frame; all zeros: no plane. Training draws, for
each grasp, planes that touch its object from below and that its hand clears
(:func:`support_conditions`), so the decoder learns the grasps a table leaves; one more term on
prior samples decoded with the same plane:

- ``sample_support``: depth of the sampled grasp's deepest hand point below the plane (plus
  ``SUPPORT_CLEARANCE_M``), for samples given a plane (a mean over the hand's points would
  read a fingertip 3 cm deep as 0.5 mm).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from optigrasp.checks import check_count
from optigrasp.errors import InvalidConfig

__all__ = ["LossWeights", "CVAEConfig", "SUPPORT_SIZE", "support_conditions", "support_condition", "GraspCVAE", "HandPoints", "GraspCodec", "grasp_codec", "ORIGINS", "LOSS_NAMES", "cvae_losses", "rot6d_to_matrix", "grid_signed_distance"]

TRANSLATION_SCALE = 0.1  # m: wrist translations are of this order around the centroid
CONTACT_M = 0.005  # a contact candidate within this distance of the cloud touches the object
NEAR_M = 0.01  # cloud points within this distance of the true hand enter the object→hand loss
ORIGINS = ("wrist", "contacts")  # the point of the hand whose translation the grasp vector holds
SAMPLE_CONTACT_M = 0.02  # contact candidates of a sampled grasp within this distance are pulled onto the cloud
LOSS_NAMES = ("kl", "hand", "joint", "contact_h2o", "contact_o2h", "penetration", "sample_penetration", "sample_contact", "sample_support")
SUPPORT_SIZE = 5  # the condition: flag, unit normal (3), offset / TRANSLATION_SCALE
SUPPORT_CLEARANCE_M = 0.002  # a training grasp's hand clears its drawn plane by this much; sample_support asks it too


class LossWeights:
    """Named loss weights of a frozen dataclass config, held as ``((name, weight), ...)`` in the
    order of the class's ``loss_names`` however given (a sidecar's JSON sorts them), and written
    as a dict by :meth:`to_dict`."""

    loss_names: tuple = ()  # set by each config class (a plain class attribute, not a field)

    def _check_weights(self) -> None:
        given = dict(self.weights)
        unknown = sorted(set(given) - set(self.loss_names))
        if unknown:
            raise InvalidConfig(f"unknown loss weights {unknown}; losses: {', '.join(self.loss_names)}")
        object.__setattr__(self, "weights", tuple((k, float(given[k])) for k in self.loss_names if k in given))

    def weight(self, name: str) -> float:
        return dict(self.weights).get(name, 0.0)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["weights"] = dict(self.weights)
        return d

    @classmethod
    def from_dict(cls, d: dict):
        d = dict(d)
        if "weights" in d:
            d["weights"] = tuple(dict(d["weights"]).items())
        return cls(**d)


@dataclasses.dataclass(frozen=True)
class CVAEConfig(LossWeights):
    """Sizes and loss weights of the CVAE.

    Attributes:
        encoder: ``bps`` or ``pointnet``.
        latent: latent size (DVGG: 4).
        width: hidden width of the grasp encoder and decoder MLPs.
        object_features: size of the object feature.
        n_points: points of the cloud the object encoder sees (farthest point sampling).
        n_basis: basis points of the ``bps`` encoder, in a ball of ``basis_radius_m``.
        basis_radius_m: radius of that ball, m (objects are 5–20 cm across).
        origin: the point whose translation the grasp vector holds: ``wrist`` (the hand's MJCF
            frame; what checkpoints made before the option hold) or ``contacts`` (the centre
            of the contact candidates at the open posture, fixed in the wrist frame).
        support: whether encoder and decoder read a support plane (``SUPPORT_SIZE`` numbers; see
            the module docstring); checkpoints made before the option read none.
        weights: the loss weights, by name (DVGG: kl 0.1, hand 30, joint 0.5, contacts 30, penetration 1;
            the terms on prior samples are 0 unless given: a checkpoint made without them keeps its meaning).
    """

    encoder: str = "bps"
    latent: int = 4
    width: int = 256
    object_features: int = 256
    n_points: int = 512
    n_basis: int = 512
    basis_radius_m: float = 0.15
    origin: str = "wrist"
    support: bool = False
    weights: tuple[tuple[str, float], ...] = (
        ("kl", 0.1), ("hand", 30.0), ("joint", 0.5), ("contact_h2o", 30.0), ("contact_o2h", 30.0), ("penetration", 1.0),
    )
    loss_names = LOSS_NAMES

    def __post_init__(self):
        if self.encoder not in ("bps", "pointnet"):
            raise InvalidConfig(f"encoder must be 'bps' or 'pointnet', not {self.encoder!r}")
        if self.origin not in ORIGINS:
            raise InvalidConfig(f"origin must be one of {', '.join(ORIGINS)}, not {self.origin!r}")
        for name in ("latent", "width", "object_features", "n_points", "n_basis"):
            check_count(name, getattr(self, name))
        if not self.basis_radius_m > 0:
            raise InvalidConfig("basis_radius_m must be > 0")
        if not isinstance(self.support, bool):
            raise InvalidConfig(f"support must be True or False, not {self.support!r}")
        self._check_weights()
        if self.weight("sample_support") > 0 and not self.support:
            raise InvalidConfig("the sample_support term needs a model that reads a support plane (support=True)")


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations from (B, 6) continuous representations (two columns, Gram–Schmidt)."""
    a, b = x[..., :3], x[..., 3:]
    e1 = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b = b - (e1 * b).sum(-1, keepdim=True) * e1
    e2 = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    e3 = torch.cross(e1, e2, dim=-1)
    return torch.stack([e1, e2, e3], dim=-1)


class GraspCodec:
    """Grasp (wrist position, wrist rotation matrix, joints) ↔ the network's grasp vector."""

    def __init__(self, joint_lower: np.ndarray, joint_upper: np.ndarray, origin=(0.0, 0.0, 0.0)):
        self.lower = torch.tensor(np.asarray(joint_lower), dtype=torch.float32)
        self.upper = torch.tensor(np.asarray(joint_upper), dtype=torch.float32)
        self.origin = torch.tensor(np.asarray(origin, dtype=float), dtype=torch.float32)  # in the wrist frame
        self.size = 9 + len(joint_lower)

    def encode(self, t: torch.Tensor, R: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        th = 2 * (joints - self.lower) / (self.upper - self.lower) - 1
        point = t + R @ self.origin
        return torch.cat([point / TRANSLATION_SCALE, R[..., :, 0], R[..., :, 1], th], dim=-1)

    def decode(self, g: torch.Tensor):
        """(t, R, normalized joints, joints) of grasp vectors (B, 9 + n); t: the wrist's position."""
        R = rot6d_to_matrix(g[..., 3:9])
        t = g[..., :3] * TRANSLATION_SCALE - R @ self.origin
        th_n = g[..., 9:]
        joints = self.lower + (th_n + 1) / 2 * (self.upper - self.lower)
        return t, R, th_n, joints


def grasp_codec(hand, origin: str = "wrist") -> GraspCodec:
    """The codec of ``hand``'s grasp vectors with the translation of ``origin`` (``ORIGINS``)."""
    if origin not in ORIGINS:
        raise InvalidConfig(f"origin must be one of {', '.join(ORIGINS)}, not {origin!r}")
    point = np.zeros(3)
    if origin == "contacts":
        cc = hand.contact_candidates
        poses = hand.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.open_posture)
        point = (np.einsum("kij,kj->ki", poses[cc.body, :3, :3], cc.pos) + poses[cc.body, :3, 3]).mean(0)
    return GraspCodec(hand.joint_lower, hand.joint_upper, point)


def _mlp(sizes: list[int], last_activation: bool = False) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """Shared per-point MLP (3 → 64 → 128 → F) and a max over the points."""

    def __init__(self, features: int):
        super().__init__()
        self.point_mlp = _mlp([3, 64, 128, features], last_activation=False)

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        return self.point_mlp(cloud).max(dim=1).values


class BPSEncoder(nn.Module):
    """Basis point set: distance from each fixed basis point to the cloud, then an MLP."""

    def __init__(self, features: int, n_basis: int, radius: float):
        super().__init__()
        g = np.random.default_rng(0)  # the basis is part of the model, fixed for every checkpoint
        u = g.normal(size=(n_basis, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        basis = u * radius * g.uniform(size=(n_basis, 1)) ** (1 / 3)
        self.register_buffer("basis", torch.tensor(basis, dtype=torch.float32))
        self.mlp = _mlp([n_basis, 512, features], last_activation=False)
        self.scale = 1.0 / radius

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        d = torch.cdist(self.basis.expand(cloud.shape[0], -1, -1), cloud).min(dim=2).values
        return self.mlp(d * self.scale)


class GraspCVAE(nn.Module):
    """q(z | cloud, grasp) and p(grasp | z, cloud) of DVGG, with a shared object encoder."""

    def __init__(self, config: CVAEConfig, grasp_size: int):
        super().__init__()
        self.config = config
        c = config
        if c.encoder == "bps":
            self.object_encoder = BPSEncoder(c.object_features, c.n_basis, c.basis_radius_m)
        else:
            self.object_encoder = PointNetEncoder(c.object_features)
        self.n_condition = SUPPORT_SIZE if c.support else 0
        # the condition comes last in each input, so a model without it widens by zero columns
        self.encoder = _mlp([c.object_features + grasp_size + self.n_condition, c.width, c.width, 2 * c.latent])
        self.decoder = _mlp([c.object_features + c.latent + self.n_condition, c.width, c.width, grasp_size])

    def _with_condition(self, parts: list, condition: torch.Tensor | None) -> torch.Tensor:
        if self.n_condition:
            if condition is None:  # no plane
                condition = parts[0].new_zeros(parts[0].shape[0], self.n_condition)
            parts = [*parts, condition.expand(parts[0].shape[0], -1)]
        elif condition is not None:
            raise InvalidConfig("this CVAE reads no support plane (trained without one)")
        return torch.cat(parts, dim=-1)

    def encode(self, features: torch.Tensor, grasp: torch.Tensor, condition: torch.Tensor | None = None):
        mu, logvar = self.encoder(self._with_condition([features, grasp], condition)).chunk(2, dim=-1)
        return mu, logvar.clamp(-10, 10)

    def decode(self, features: torch.Tensor, z: torch.Tensor, condition: torch.Tensor | None = None) -> torch.Tensor:
        return self.decoder(self._with_condition([features, z], condition))

    def forward(self, cloud: torch.Tensor, grasp: torch.Tensor, noise: torch.Tensor, prior_noise: torch.Tensor | None = None,
                condition: torch.Tensor | None = None):
        """Reconstructed grasp vectors, mu, logvar (training: z = mu + σ · noise), and the grasps
        decoded from ``prior_noise`` (z drawn from the prior; None when not given); ``condition``:
        (B, SUPPORT_SIZE) support planes (a model with ``support``; None: no plane)."""
        f = self.object_encoder(cloud)
        mu, logvar = self.encode(f, grasp, condition)
        z = mu + torch.exp(0.5 * logvar) * noise
        sampled = None if prior_noise is None else self.decode(f, prior_noise, condition)
        return self.decode(f, z, condition), mu, logvar, sampled


def support_condition(normal: np.ndarray, offset: float) -> torch.Tensor:
    """The (1, SUPPORT_SIZE) condition of the plane normal·x = offset (canonical frame, unit normal)."""
    n = np.asarray(normal, dtype=float)
    return torch.tensor([[1.0, *n, float(offset) / TRANSLATION_SCALE]], dtype=torch.float32)


def support_conditions(cloud: torch.Tensor, hand_pts: torch.Tensor, radius: torch.Tensor, generator: torch.Generator,
                       tries: int = 16, none_share: float = 0.2, axis_share: float = 0.5, tilt_rad: float = 0.2,
                       gap_m: float = 0.003) -> torch.Tensor:
    """(B, SUPPORT_SIZE) training conditions: for each grasp, a plane under its object that its
    hand clears.

    Each of ``tries`` candidate normals is drawn uniformly on the sphere or (``axis_share``) along
    a principal axis of the object, either sign, tilted by up to ``tilt_rad`` (objects rest on
    their faces); the plane touches the cloud's lowest point along it, lowered by up to ``gap_m``
    (a fitted table and a sampled surface do not meet exactly). The first plane that the hand
    points (B, Nh, 3; ``radius`` (Nh,) of each) clear by ``SUPPORT_CLEARANCE_M`` is the grasp's;
    a grasp that clears none, and ``none_share`` of the others, gets no plane (zeros).
    ``cloud``: (B, N, 3) in the frame of the hand points, centred on the object.
    """
    B = cloud.shape[0]
    g = generator
    u = torch.randn(B, tries, 3, generator=g)
    # principal axes of each cloud (the batch is rotated by its augmentation, so not the coordinate axes)
    cov = torch.einsum("bni,bnj->bij", cloud, cloud) / cloud.shape[1]
    axes = torch.linalg.eigh(cov).eigenvectors  # (B, 3, 3), columns
    pick = torch.randint(0, 3, (B, tries), generator=g)
    sign = torch.randint(0, 2, (B, tries, 1), generator=g).float() * 2 - 1
    along = torch.gather(axes.transpose(1, 2), 1, pick[..., None].expand(-1, -1, 3)) * sign
    along = along + torch.tan(torch.rand(B, tries, 1, generator=g) * tilt_rad) * _unit(torch.randn(B, tries, 3, generator=g))
    use_axis = (torch.rand(B, tries, 1, generator=g) < axis_share).float()
    n = _unit(use_axis * along + (1 - use_axis) * u)
    offset = torch.einsum("bki,bni->bkn", n, cloud).min(dim=2).values - torch.rand(B, tries, generator=g) * gap_m
    clear = (torch.einsum("bki,bhi->bkh", n, hand_pts) - radius).min(dim=2).values - offset  # (B, tries)
    ok = clear >= SUPPORT_CLEARANCE_M
    first = torch.argmax(ok.float(), dim=1)
    has = ok.any(dim=1) & (torch.rand(B, generator=g) >= none_share)
    n_sel = n[torch.arange(B), first]
    d_sel = offset[torch.arange(B), first]
    cond = torch.cat([torch.ones(B, 1), n_sel, d_sel[:, None] / TRANSLATION_SCALE], dim=1)
    return cond * has[:, None].float()


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)


MAX_KEY_POINTS = 160  # collision-geom key points kept for the losses (Allegro has 144, LEAP 744)


class HandPoints(nn.Module):
    """Points fixed on the hand for the losses: contact candidates, then collision-geom key points.

    A hand with more than ``MAX_KEY_POINTS`` key points (mesh hulls) keeps that many, chosen by
    farthest point sampling at the open posture: the losses cost in proportion to the points.
    """

    def __init__(self, hand):
        super().__init__()
        cc = hand.contact_candidates
        kb, kl, kr = [], [], []
        for g in hand.geoms:
            kb.append(np.full(len(g.key_points), g.body))
            kl.append(g.key_points @ g.rot.T + g.pos)
            kr.append(np.full(len(g.key_points), g.radius))
        kb, kl, kr = np.concatenate(kb), np.concatenate(kl), np.concatenate(kr)
        if len(kb) > MAX_KEY_POINTS:
            from optigrasp.contacts import farthest_point_sampling

            poses = hand.body_poses(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.open_posture)
            world = np.einsum("kij,kj->ki", poses[kb, :3, :3], kl) + poses[kb, :3, 3]
            keep = np.sort(farthest_point_sampling(world, MAX_KEY_POINTS))
            kb, kl, kr = kb[keep], kl[keep], kr[keep]
        bodies, local, radius = [cc.body, kb], [cc.pos, kl], [np.zeros(len(cc)), kr]
        self.n_contact = len(cc)
        self.kin = hand.torch_kinematics()
        self.register_buffer("bodies", torch.tensor(np.concatenate(bodies), dtype=torch.long), persistent=False)
        self.register_buffer("local", torch.tensor(np.concatenate(local), dtype=torch.float32), persistent=False)
        self.register_buffer("radius", torch.tensor(np.concatenate(radius), dtype=torch.float32), persistent=False)

    def forward(self, t: torch.Tensor, R: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        return self.kin.points_rot(t, R, joints, self.bodies, self.local)


def _inside_depth(hand_points: HandPoints, H: torch.Tensor, nearest: torch.Tensor, cloud: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """Depth of each hand point (B, Nh) inside the cloud, by the normal of its nearest cloud point."""
    p_near = torch.gather(cloud, 1, nearest[..., None].expand(-1, -1, 3))
    n_near = torch.gather(normals, 1, nearest[..., None].expand(-1, -1, 3))
    return torch.relu(hand_points.radius - ((H - p_near) * n_near).sum(-1))


def grid_signed_distance(values: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Trilinear signed distance (B, N) of ``points`` (B, N, 3) in grids ``values`` (B, R, R, R)
    spanning ``lo``..``hi`` (B, 3); points beyond a grid read its border (outside the object)."""
    u = 2.0 * (points - lo[:, None]) / (hi - lo)[:, None] - 1.0  # [-1, 1] across each grid
    grid = u.flip(-1)[:, :, None, None, :]  # grid_sample's last coordinate indexes the first axis
    out = torch.nn.functional.grid_sample(values[:, None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, 0, :, 0, 0]


def cvae_losses(hand_points: HandPoints, codec: GraspCodec, pred: torch.Tensor, target: torch.Tensor,
                mu: torch.Tensor, logvar: torch.Tensor, cloud: torch.Tensor, normals: torch.Tensor,
                sampled: torch.Tensor | None = None, signed_distance=None, condition: torch.Tensor | None = None,
                true_points: torch.Tensor | None = None) -> dict:
    """The named losses (see the module docstring) of predicted grasp vectors against the true ones.

    ``cloud``, ``normals``: (B, N, 3) the object's points and outward normals, canonical frame.
    ``sampled``: (B, size) grasps decoded from the prior for the same clouds; without them the
    ``sample_*`` terms are absent. ``signed_distance``: a function of hand points (B, Nh, 3)
    giving their signed distance to each object (B, Nh), for those terms. ``condition``: the
    (B, SUPPORT_SIZE) support planes the grasps were decoded with (``sample_support``).
    ``true_points``: the true grasps' hand points (B, Nh, 3), when already computed.
    """
    t_p, R_p, thn_p, th_p = codec.decode(pred)
    t_g, R_g, thn_g, th_g = codec.decode(target)
    H_p = hand_points(t_p, R_p, th_p)
    if true_points is None:
        with torch.no_grad():
            true_points = hand_points(t_g, R_g, th_g)
    H_g = true_points
    out = {"kl": (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean()}
    out["hand"] = (H_p - H_g).norm(dim=-1).mean()
    out["joint"] = (thn_p - thn_g).abs().mean()
    nc = hand_points.n_contact
    D_p = torch.cdist(H_p, cloud)  # (B, Nh, N)
    with torch.no_grad():
        D_g = torch.cdist(H_g, cloud)
        touching = (D_g[:, :nc].min(dim=2).values < CONTACT_M).float()
        d_o2h_g, _ = D_g.min(dim=1)  # (B, N)
        near = (d_o2h_g < NEAR_M).float()
    d_h2o_p, nearest = D_p.min(dim=2)  # (B, Nh)
    out["contact_h2o"] = (d_h2o_p[:, :nc] * touching).sum() / touching.sum().clamp_min(1.0)
    d_o2h_p = D_p.min(dim=1).values
    out["contact_o2h"] = ((d_o2h_p - d_o2h_g).abs() * near).sum() / near.sum().clamp_min(1.0)
    out["penetration"] = _inside_depth(hand_points, H_p, nearest, cloud, normals).mean()
    if sampled is not None:
        t_s, R_s, _, th_s = codec.decode(sampled)
        H_s = hand_points(t_s, R_s, th_s)
        if signed_distance is None:
            d_s, nearest_s = torch.cdist(H_s, cloud).min(dim=2)
            out["sample_penetration"] = _inside_depth(hand_points, H_s, nearest_s, cloud, normals).mean()
        else:
            sd = signed_distance(H_s)
            out["sample_penetration"] = torch.relu(hand_points.radius - sd).mean()
            d_s = sd.abs()
        d_c = d_s[:, :nc]
        near_s = (d_c < SAMPLE_CONTACT_M).float()
        out["sample_contact"] = (d_c * near_s).sum() / near_s.sum().clamp_min(1.0)
        if condition is not None:
            flag, normal, offset = condition[:, 0], condition[:, 1:4], condition[:, 4] * TRANSLATION_SCALE
            height = torch.einsum("bi,bhi->bh", normal, H_s) - hand_points.radius - offset[:, None]
            below = torch.relu(SUPPORT_CLEARANCE_M - height).max(dim=1).values  # the deepest point, as a clearance reads it
            out["sample_support"] = (below * flag).sum() / flag.sum().clamp_min(1.0)
    return out
