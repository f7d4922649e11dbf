"""Point completion: one depth view in, a complete cloud of the object out.

    from optigrasp.prior.completion import complete_cloud
    full = complete_cloud(view_points)      # (2048, 3), the view's frame

The input is a single view in its camera frame (OpenCV convention: x right, y down, z forward,
away from the camera), origin anywhere; :func:`optigrasp.views.partial_view` produces such views
(origin at the view's centroid, as DVGG prescribes). The output is in the same frame.

The network is PCN-style (Yuan et al., 2018), sized for a CPU: a two-stage PointNet encoder
(per-point MLP, max pool, the pooled feature concatenated back, a second MLP and max pool) gives a
global feature; an MLP decodes it to a coarse cloud of ``n_coarse`` points, and a folding MLP
turns each coarse point and a small 2-D grid into ``n_fine / n_coarse`` points around it. The
view is centred on its centroid and divided by a fixed 0.1 m (not by its own size: the metric
depth behind a view depends on the object's size, which the network should see).

Geometric baselines that need no network: :func:`extrude_view` (the visible surface swept
back along the viewing direction by the view's smaller lateral extent: a visual-hull fill behind
what is seen) and :func:`mirror_view` (reflection through the plane behind the view, normal to the
viewing direction). :func:`complete_view` runs any of ``COMPLETIONS`` by name, for the planner.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from optigrasp.checks import check_count
from optigrasp.errors import InvalidConfig, InvalidPointCloud
from optigrasp.planner import COMPLETIONS  # the names live where the planner, which needs no torch, reads them
from optigrasp.prior.cvae import _mlp

__all__ = [
    "KIND", "COMPLETIONS", "CompletionConfig", "CompletionNet", "CompletionModel", "chamfer", "complete_cloud", "complete_view",
    "extrude_view", "mirror_view", "shipped_completion", "load_completion", "check_view", "MIN_VIEW_POINTS", "SCALE_M",
]

KIND = "completion"
SCALE_M = 0.1  # clouds are divided by this before the network (a fixed metric scale)
MIN_VIEW_POINTS = 32  # fewer points than this do not describe a view
MAX_VIEW_EXTENT_M = 1.0  # the bundled objects are 3-30 cm; a larger view is in other units or a scene


@dataclasses.dataclass(frozen=True)
class CompletionConfig:
    """Sizes of the completion network.

    Attributes:
        n_input: points of the view the encoder reads (a seeded random subset; all if fewer,
            repeated to this count).
        n_coarse: points of the coarse output.
        n_fine: points of the output (a multiple of ``n_coarse``).
        feature: size of the global feature.
        fold_hidden: width of the folding MLP.
        grid_scale: half-width of the folding grid, in the network's units (0.1 m).
    """

    n_input: int = 256
    n_coarse: int = 256
    n_fine: int = 2048
    feature: int = 512
    fold_hidden: int = 64
    grid_scale: float = 0.05

    def __post_init__(self):
        for name in ("n_input", "n_coarse", "n_fine", "feature", "fold_hidden"):
            check_count(name, getattr(self, name))
        if self.n_fine % self.n_coarse:
            raise InvalidConfig(f"n_fine ({self.n_fine}) must be a multiple of n_coarse ({self.n_coarse})")
        if not self.grid_scale > 0:
            raise InvalidConfig("grid_scale must be > 0")

    @property
    def fold(self) -> int:
        return self.n_fine // self.n_coarse

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CompletionConfig":
        try:
            return cls(**d)
        except TypeError as e:
            raise InvalidConfig(f"completion config: {e}") from None


class CompletionNet(nn.Module):
    """PCN-style encoder, coarse decoder and folding refinement (module docstring)."""

    def __init__(self, config: CompletionConfig):
        super().__init__()
        self.config = config
        self.first = _mlp([3, 64, 128], last_activation=True)
        self.second = _mlp([256, 256, config.feature], last_activation=True)
        self.coarse = _mlp([config.feature, 512, 512, 3 * config.n_coarse])
        self.squeeze = _mlp([config.feature, config.fold_hidden], last_activation=True)
        self.folding = _mlp([config.fold_hidden + 2 + 3, config.fold_hidden, config.fold_hidden, 3])
        side = int(np.ceil(np.sqrt(config.fold)))
        u = np.linspace(-config.grid_scale, config.grid_scale, side)
        grid = np.stack(np.meshgrid(u, u), axis=-1).reshape(-1, 2)[: config.fold]
        self.register_buffer("grid", torch.as_tensor(grid, dtype=torch.float32), persistent=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n_input, 3) normalised views → (coarse (B, n_coarse, 3), fine (B, n_fine, 3))."""
        c = self.config
        f = self.first(x)
        g = f.max(dim=1, keepdim=True).values.expand(-1, x.shape[1], -1)
        feature = self.second(torch.cat([f, g], dim=-1)).max(dim=1).values
        coarse = self.coarse(feature).view(-1, c.n_coarse, 3)
        b = x.shape[0]
        centres = coarse.unsqueeze(2).expand(-1, -1, c.fold, -1)
        grid = self.grid.view(1, 1, c.fold, 2).expand(b, c.n_coarse, -1, -1)
        code = self.squeeze(feature).view(b, 1, 1, -1).expand(-1, c.n_coarse, c.fold, -1)
        fine = centres + self.folding(torch.cat([code, grid, centres], dim=-1))
        return coarse, fine.reshape(b, c.n_fine, 3)


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Chamfer-L1 per cloud: ½(mean nearest distance a→b + b→a), (B,) from (B, n, 3), (B, m, 3)."""
    # nearest neighbours found by k-d trees (scipy), distances of the matched pairs with autograd:
    # the same value and gradient as through cdist's min, 10x faster on a CPU (torch's argmin over
    # a (2048, 1024) distance matrix dominates a training step otherwise)
    an, bn = a.detach().numpy(), b.detach().numpy()
    ia = np.stack([cKDTree(y).query(x)[1] for x, y in zip(an, bn)])
    ib = np.stack([cKDTree(x).query(y)[1] for x, y in zip(an, bn)])
    ia, ib = torch.as_tensor(ia, dtype=torch.long), torch.as_tensor(ib, dtype=torch.long)
    near_b = torch.gather(b, 1, ia.unsqueeze(-1).expand(-1, -1, 3))
    near_a = torch.gather(a, 1, ib.unsqueeze(-1).expand(-1, -1, 3))
    da = torch.sqrt(((a - near_b) ** 2).sum(-1) + 1e-12)
    db = torch.sqrt(((b - near_a) ** 2).sum(-1) + 1e-12)
    return 0.5 * (da.mean(dim=1) + db.mean(dim=1))


def check_view(points) -> np.ndarray:
    """The view as a finite (N, 3) float array, or InvalidPointCloud saying what is wrong."""
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise InvalidPointCloud("a view must be an (N, 3) array of numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidPointCloud(f"a view must be an (N, 3) array; got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise InvalidPointCloud("the view holds NaN or infinite coordinates")
    if len(pts) < MIN_VIEW_POINTS:
        raise InvalidPointCloud(f"a view needs at least {MIN_VIEW_POINTS} points to be completed; got {len(pts)}")
    extent = float(np.ptp(pts, axis=0).max())
    if extent > MAX_VIEW_EXTENT_M:
        raise InvalidPointCloud(f"the view spans {extent:.3g} across; completion expects metres and an object under "
                                f"{MAX_VIEW_EXTENT_M:g} m (millimetres? divide by 1000)")
    return pts


def subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` of the points, a random subset without repetition when there are enough, else all of
    them and random repeats."""
    if len(points) >= n:
        return points[rng.choice(len(points), n, replace=False)]
    return points[np.concatenate([np.arange(len(points)), rng.choice(len(points), n - len(points))])]


class CompletionModel:
    """A trained completion network with its sidecar, ready to complete views."""

    def __init__(self, net: CompletionNet, sidecar: dict):
        self.net = net.eval()
        self.sidecar = sidecar
        self.config = net.config

    @classmethod
    def load(cls, path) -> "CompletionModel":
        """From a checkpoint (``.pt`` and its ``.json``); InvalidCheckpoint if it is not a completion one
        or its tensors do not fit its config."""
        from optigrasp.prior.checkpoint import load_checkpoint

        from optigrasp.errors import InvalidCheckpoint

        state, side = load_checkpoint(path, KIND)
        try:
            config = CompletionConfig.from_dict(side["config"])
        except (KeyError, InvalidConfig) as e:
            raise InvalidCheckpoint(f"{path}: sidecar has no valid completion config ({e})") from None
        net = CompletionNet(config)
        try:
            net.load_state_dict(state)
        except RuntimeError as e:
            raise InvalidCheckpoint(f"{path}: tensors do not fit the sidecar's config ({str(e).splitlines()[0]})") from None
        return cls(net, side)

    def complete(self, points, seed: int = 0) -> np.ndarray:
        """(n_fine, 3) complete cloud of the object seen in ``points`` (one view, camera frame), same frame."""
        pts = check_view(points)
        centre = pts.mean(axis=0)
        x = subset((pts - centre) / SCALE_M, self.config.n_input, np.random.default_rng(seed))
        with torch.inference_mode():
            _, fine = self.net(torch.as_tensor(x[None], dtype=torch.float32))
        return fine[0].double().numpy() * SCALE_M + centre


SHIPPED_NAME = "views"  # assets/checkpoints/completion_views.pt: one network for every hand


@functools.lru_cache(maxsize=8)
def load_completion(path=None) -> CompletionModel:
    """The completion network at ``path``, or (None) the one shipped in assets/checkpoints; each
    loaded once per process."""
    from optigrasp import assets
    from optigrasp.errors import InvalidCheckpoint

    if path is None:
        path = assets.path("checkpoints", f"{KIND}_{SHIPPED_NAME}.pt")
        if not path.is_file():
            raise InvalidCheckpoint(f"no shipped completion checkpoint ({path.name}); train one with `optigrasp train completion`")
    return CompletionModel.load(path)


def shipped_completion() -> CompletionModel:
    """The completion network shipped in assets/checkpoints."""
    return load_completion(None)


def complete_cloud(points, seed: int = 0, model: CompletionModel | None = None) -> np.ndarray:
    """Complete one depth view (camera frame, metres) with the shipped network (or ``model``):
    (2048, 3) points of the whole object, in the input's frame. Deterministic for a seed (it picks
    the subset of the view the network reads)."""
    return (model or shipped_completion()).complete(points, seed=seed)


def _width(pts: np.ndarray) -> float:
    """The view's smaller lateral extent (across the viewing direction z): ±2σ of its points along
    the second principal direction of their (x, y)."""
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    return 4.0 * float(np.linalg.svd(xy, compute_uv=False)[1]) / np.sqrt(len(pts))


def extrude_view(points, layers: int = 4) -> np.ndarray:
    """Geometric completion: the view swept back along the viewing direction (+z of the camera
    frame) by its smaller lateral extent (``layers`` copies), joined to the view. The depth of an
    object behind its visible surface is guessed from its width (a cylinder seen from the side:
    its diameter)."""
    pts = check_view(points)
    steps = np.linspace(0.0, _width(pts), layers + 1)[1:]
    return np.concatenate([pts, *(pts + [0.0, 0.0, s] for s in steps)])


def mirror_view(points) -> np.ndarray:
    """Geometric completion: the view reflected through the plane z = const (normal to the viewing
    direction) a quarter of its smaller lateral extent behind its centroid (a sphere's centre), joined
    to the view."""
    pts = check_view(points)
    plane = pts[:, 2].mean() + 0.25 * _width(pts)
    mirrored = pts * [1.0, 1.0, -1.0] + [0.0, 0.0, 2.0 * plane]
    return np.concatenate([pts, mirrored])


def complete_view(points, method: str, seed: int = 0, model: CompletionModel | None = None) -> np.ndarray:
    """The view's points and those ``method`` (one of ``COMPLETIONS``) adds behind them: the cloud
    the planner builds a completed view's geometry from (``none``: the view alone)."""
    if method == "learned":
        pts = check_view(points)
        return np.concatenate([pts, (model or shipped_completion()).complete(pts, seed=seed)])
    if method == "extrude":
        return extrude_view(points)
    if method == "mirror":
        return mirror_view(points)
    if method == "none":
        return check_view(points)
    raise InvalidConfig(f"completion must be one of {', '.join(repr(c) for c in COMPLETIONS)}; got {method!r}")
