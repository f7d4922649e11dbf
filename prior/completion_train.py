"""Training of the completion network on synthetic depth views: resumable, logged, on a CPU.

``train_completion(out_dir, ...)`` writes into ``out_dir``:

- ``views/<object>.npz``: the object's views (made once per object, atomically; a killed run
  makes only the missing ones again);
- ``state.pt``: model, optimizer, scheduler and the epoch reached, after every epoch (atomic);
- ``log.jsonl``: one JSON line per epoch (training loss, validation Chamfer-L1 in mm, seconds);
- ``completion_views.pt`` and ``.json``: the final model and its sidecar.

Views: a camera at a random direction and distance looks at the object (``optigrasp.views``),
with Gaussian depth noise of a random standard deviation; each view keeps ``keep_points`` of its
points (random, seeded) in its cloud frame, and the transform that maps the object's surface
samples into that frame. 10 % of the objects (seeded) are held out for the validation Chamfer.
Every epoch's batches, subsets and augmentations derive from (seed, epoch), so an interrupted
run resumes to the same result.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import time

import numpy as np
import torch
from tqdm import tqdm

from optigrasp.checks import check_count
from optigrasp.errors import InvalidConfig
from optigrasp.grasps import atomic_write_npz
from optigrasp.prior.checkpoint import TrainingState, claim_run, save_checkpoint
from optigrasp.prior.completion import KIND, SCALE_M, SHIPPED_NAME, CompletionConfig, CompletionNet, chamfer, subset
from optigrasp.provenance import provenance

__all__ = ["ViewConfig", "CompletionTrainConfig", "make_views", "train_completion"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """How the training views are made.

    Attributes:
        views_per_object: views of each object.
        keep_points: points kept of each view (the network reads a random subset of them).
        surface_points: surface samples of each object (the targets).
        distance_m: range of the camera's distance to the object's centre, m.
        depth_noise_m: largest standard deviation of the depth noise, m (each view draws one in [0, this]).
        seed: seeds the cameras, noise and subsets.
    """

    views_per_object: int = 24
    keep_points: int = 1024
    surface_points: int = 4096
    distance_m: tuple[float, float] = (0.3, 0.8)
    depth_noise_m: float = 0.002
    seed: int = 0

    def __post_init__(self):
        for name in ("views_per_object", "keep_points", "surface_points"):
            check_count(name, getattr(self, name))
        object.__setattr__(self, "distance_m", tuple(float(x) for x in self.distance_m))
        if self.depth_noise_m < 0:
            raise InvalidConfig("depth_noise_m must be >= 0")


@dataclasses.dataclass(frozen=True)
class CompletionTrainConfig:
    """Optimisation settings.

    Attributes:
        epochs: passes over the training views.
        batch_size: views per step.
        lr: Adam learning rate (cosine decay to ``lr / 20``).
        target_points: surface points each loss compares with (a random subset per view and step).
        fine_weight: weight of the fine cloud's Chamfer beside the coarse one's.
        scale_range: each training view and its target scaled by a factor drawn in this range
            (objects of sizes the training set lacks).
        val_fraction: share of the objects held out for the validation Chamfer.
        seed: seeds the split, batches and augmentations.
        threads: torch threads.
    """

    epochs: int = 25
    batch_size: int = 32
    lr: float = 1e-3
    target_points: int = 1024
    fine_weight: float = 1.0
    scale_range: tuple[float, float] = (0.8, 1.25)
    val_fraction: float = 0.1
    seed: int = 0
    threads: int = 2

    def __post_init__(self):
        for name in ("epochs", "batch_size", "target_points", "threads"):
            check_count(name, getattr(self, name))
        object.__setattr__(self, "scale_range", tuple(float(x) for x in self.scale_range))
        if not self.lr > 0:
            raise InvalidConfig("lr must be > 0")
        if not 0 < self.val_fraction < 1:
            raise InvalidConfig("val_fraction must be in (0, 1)")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise InvalidConfig(f"scale_range must satisfy 0 < lo <= hi; got {self.scale_range}")


def make_views(name: str, index: int, config: ViewConfig) -> dict:
    """The views of object ``name`` (``index`` seeds them): arrays ``points`` (V, keep, 3) float32 in
    each view's cloud frame, ``surface`` (S, 3) float32 object-frame surface samples, and
    ``to_cloud`` (V, 4, 4) object frame → cloud frame."""
    import trimesh

    from optigrasp.geometry import load_mesh
    from optigrasp.objects import object_path
    from optigrasp.views import CameraConfig, partial_view

    mesh = load_mesh(object_path(name))
    rng = np.random.default_rng([config.seed, index])
    surface, _ = trimesh.sample.sample_surface(mesh, config.surface_points, seed=int(rng.integers(2**31)))
    points, to_cloud = [], []
    while len(points) < config.views_per_object:
        camera = CameraConfig(distance_m=config.distance_m, depth_noise_m=float(rng.uniform(0, config.depth_noise_m)))
        view = partial_view(mesh, seed=int(rng.integers(2**31)), config=camera)
        if len(view.points) < 64:  # a grazing view: too little to learn from
            continue
        points.append(subset(view.points, config.keep_points, rng))
        to_cloud.append(np.linalg.inv(view.cloud_to_object))
    return {"points": np.array(points, np.float32), "surface": np.asarray(surface, np.float32), "to_cloud": np.array(to_cloud)}


def _view_sets(out: pathlib.Path, names: list[str], config: ViewConfig, progress: bool) -> list[dict]:
    folder = out / "views"
    folder.mkdir(parents=True, exist_ok=True)
    sets = []
    for i, name in enumerate(tqdm(names, desc="views", disable=not progress)):
        path = folder / f"{name}.npz"
        if not path.is_file():
            atomic_write_npz(path, make_views(name, i, config))
        with np.load(path, allow_pickle=False) as d:
            sets.append({k: d[k] for k in ("points", "surface", "to_cloud")})
    return sets


def _targets(sets: list[dict], pairs: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(B, n, 3) surface samples of each (object, view) pair, in the view's cloud frame."""
    out = np.empty((len(pairs), n, 3))
    for b, (o, v) in enumerate(pairs):
        s = sets[o]["surface"][rng.choice(len(sets[o]["surface"]), n, replace=False)]
        T = sets[o]["to_cloud"][v]
        out[b] = s @ T[:3, :3].T + T[:3, 3]
    return out


def _batch(sets, pairs, net_config: CompletionConfig, train: CompletionTrainConfig, rng, augment: bool):
    views = np.stack([subset(sets[o]["points"][v].astype(float), net_config.n_input, rng) for o, v in pairs])
    targets = _targets(sets, pairs, train.target_points, rng)
    centre = views.mean(axis=1, keepdims=True)
    views, targets = views - centre, targets - centre
    if augment:
        # a roll about the viewing axis keeps the view a view; so does a change of size
        roll = rng.uniform(-np.pi, np.pi, len(pairs))
        c, s = np.cos(roll), np.sin(roll)
        R = np.zeros((len(pairs), 3, 3))
        R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
        k = rng.uniform(*train.scale_range, size=(len(pairs), 1, 1))
        views, targets = k * views @ R.transpose(0, 2, 1), k * targets @ R.transpose(0, 2, 1)
    return (torch.as_tensor(views / SCALE_M, dtype=torch.float32), torch.as_tensor(targets / SCALE_M, dtype=torch.float32))


def _pairs(indices: np.ndarray, sets: list[dict]) -> np.ndarray:
    return np.array([(o, v) for o in indices for v in range(len(sets[o]["points"]))], dtype=int)


def evaluate(net: CompletionNet, sets, pairs: np.ndarray, net_config, train: CompletionTrainConfig, seed: int, batch: int = 64) -> dict:
    """Mean Chamfer-L1 (mm) of the coarse and fine outputs on ``pairs``, with fixed subsets."""
    rng = np.random.default_rng([seed, 7])
    sums = {"coarse_mm": 0.0, "fine_mm": 0.0}
    net.eval()
    with torch.inference_mode():
        for s in range(0, len(pairs), batch):
            x, y = _batch(sets, pairs[s:s + batch], net_config, train, rng, augment=False)
            coarse, fine = net(x)
            sums["coarse_mm"] += float(chamfer(coarse, y).sum()) * SCALE_M * 1000
            sums["fine_mm"] += float(chamfer(fine, y).sum()) * SCALE_M * 1000
    net.train()
    return {k: v / len(pairs) for k, v in sums.items()}


def train_completion(out_dir, objects: list[str], config: CompletionConfig | None = None, views: ViewConfig | None = None,
                     train: CompletionTrainConfig | None = None, progress: bool = True, command: str | None = None,
                     init=None) -> pathlib.Path:
    """Make the views of ``objects`` and train (or resume training) the completion network on them;
    returns the checkpoint path.

    ``init``: a completion checkpoint of the same sizes whose weights the run starts from
    (fine-tuning, e.g. on more views with a lower ``lr``); a resumed run continues from its own
    state instead."""
    config = config or CompletionConfig()
    views = views or ViewConfig()
    train = train or CompletionTrainConfig()
    if len(objects) < 2:
        raise InvalidConfig("completion training needs at least two objects (one is held out for validation)")
    torch.set_num_threads(train.threads)
    settings = {"completion": config.to_dict(), "views": dataclasses.asdict(views), "train": dataclasses.asdict(train),
                "objects": list(objects), "init": str(init) if init else None}
    out = claim_run(out_dir, settings)
    started = provenance()
    sets = _view_sets(out, list(objects), views, progress)
    order = np.random.default_rng(train.seed).permutation(len(objects))
    n_val = max(1, int(round(train.val_fraction * len(objects))))
    val_pairs, train_pairs = _pairs(np.sort(order[:n_val]), sets), _pairs(np.sort(order[n_val:]), sets)
    torch.manual_seed(train.seed)
    net = CompletionNet(config)
    if init is not None:
        from optigrasp.prior.checkpoint import load_init

        load_init(net, init, KIND, config.to_dict())
    opt = torch.optim.Adam(net.parameters(), lr=train.lr)
    steps = int(np.ceil(len(train_pairs) / train.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs * steps, eta_min=train.lr / 20)
    state = TrainingState(out, net, opt, sched)
    start = state.resume()
    val = None
    for epoch in range(start, train.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng([train.seed, epoch])
        perm = train_pairs[rng.permutation(len(train_pairs))]
        total = 0.0
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{train.epochs}", disable=not progress, leave=False)
        for s in bar:
            pairs = perm[s * train.batch_size:(s + 1) * train.batch_size]
            x, y = _batch(sets, pairs, config, train, rng, augment=True)
            coarse, fine = net(x)
            loss = (chamfer(coarse, y) + train.fine_weight * chamfer(fine, y)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(pairs)
            bar.set_postfix(loss=f"{loss.item() * SCALE_M * 1000:.2f} mm")
        val = evaluate(net, sets, val_pairs, config, train, train.seed)
        seconds = time.perf_counter() - t0
        state.save(epoch + 1)
        line = {"epoch": epoch + 1, "seconds": round(seconds, 2), "train_loss_mm": total / len(train_pairs) * SCALE_M * 1000, "val": val}
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(line) + "\n")
        msg = f"epoch {epoch + 1}/{train.epochs}: train {line['train_loss_mm']:.2f} mm, val Chamfer-L1 {val['fine_mm']:.2f} mm ({seconds:.0f} s)"
        log.info(msg)
        if progress:
            tqdm.write(msg)
    if val is None:
        val = evaluate(net, sets, val_pairs, config, train, train.seed)
    sidecar = {
        "kind": KIND, "hand": None, "config": config.to_dict(), "views": dataclasses.asdict(views), "train": dataclasses.asdict(train),
        "frame": "camera frame (x right, y down, z away from the camera), centred on the view's centroid, divided by 0.1 m",
        "train_objects": int(len(objects) - n_val), "val_objects": int(n_val), "train_views": int(len(train_pairs)), "init": settings["init"],
        "final_val_chamfer_l1_mm": val, "command": command, "provenance": started,
    }
    return save_checkpoint(out / f"{KIND}_{SHIPPED_NAME}.pt", net.state_dict(), sidecar)
