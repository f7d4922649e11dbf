"""Training of the grasp CVAE: resumable, logged, on a CPU.

``train_cvae(hand, dataset_dir, out_dir, ...)`` writes into ``out_dir``:

- ``trainset.npz``: the grasps and clouds in canonical frames (built once, read back on resume);
- ``state.pt``: model, optimizer and the epoch reached, after every epoch (atomic; resume point);
- ``log.jsonl``: one JSON line per epoch (training and validation losses, seconds);
- ``cvae_<hand>.pt`` and ``.json``: the final model's state dict and sidecar.

Killed at any moment and run again with the same arguments, training goes on from the last
finished epoch; every epoch's batches and augmentations derive from (seed, epoch), so the
result does not depend on where it was interrupted. 10 % of the dataset's objects (seeded) are
held out for the validation losses.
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
from optigrasp.dataset import GraspDataset
from optigrasp.errors import InvalidConfig
from optigrasp.prior.checkpoint import TrainingState, claim_run, save_checkpoint
from optigrasp.prior.cvae import LOSS_NAMES, CVAEConfig, GraspCodec, GraspCVAE, HandPoints, cvae_losses, grasp_codec, grid_signed_distance, support_conditions
from optigrasp.prior.data import SDFGrids, TrainingSet, augment, build_sdf_grids, build_training_set, dataset_hash
from optigrasp.prior.sampler import KIND
from optigrasp.provenance import provenance

__all__ = ["TrainConfig", "train_cvae", "batch_tensors"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Attributes:
        epochs: passes over the training grasps.
        batch_size: grasps per step.
        lr: Adam learning rate (cosine decay to ``lr / 20`` over the epochs).
        seed: seeds the object split, batches, point subsets, augmentations and the noise.
        fraction: share of each object's grasps used (data-size studies).
        val_fraction: share of the objects held out for validation.
        augment_rad: largest small rotation of the augmentation, rad.
        kl_warmup_epochs: the KL weight ramps from 0 to its value over these first epochs, so
            that the decoder learns to use the latent before the KL term compresses it.
        threads: torch threads.
    """

    epochs: int = 60
    batch_size: int = 128
    lr: float = 1e-3
    seed: int = 0
    fraction: float = 1.0
    val_fraction: float = 0.1
    augment_rad: float = 0.25
    kl_warmup_epochs: int = 5
    threads: int = 2

    def __post_init__(self):
        if not isinstance(self.kl_warmup_epochs, int) or self.kl_warmup_epochs < 0:
            raise InvalidConfig("kl_warmup_epochs must be a whole number >= 0")
        for name in ("epochs", "batch_size", "threads"):
            check_count(name, getattr(self, name))
        if not self.lr > 0:
            raise InvalidConfig("lr must be > 0")
        if not 0 < self.fraction <= 1:
            raise InvalidConfig("fraction must be in (0, 1]")
        if not 0 < self.val_fraction < 1:
            raise InvalidConfig("val_fraction must be in (0, 1)")


def batch_tensors(ts: TrainingSet, idx: np.ndarray, codec: GraspCodec, n_points: int, rng: np.random.Generator, augment_rad: float,
                  with_frames: bool = False):
    """(cloud, normals, grasp vectors) of grasps ``idx``: a random point subset, rotated together;
    ``with_frames`` adds each grasp's object index and the rotation applied (k, 3, 3)."""
    k = len(idx)
    obj = ts.object_index[idx]
    pick = np.argsort(rng.random((k, ts.clouds.shape[1])), axis=1)[:, :n_points]
    cloud = ts.clouds[obj[:, None], pick]
    normals = ts.normals[obj[:, None], pick]
    A = augment(rng, k, augment_rad) if augment_rad >= 0 else np.broadcast_to(np.eye(3), (k, 3, 3))
    cloud = np.einsum("kij,knj->kni", A, cloud)
    normals = np.einsum("kij,knj->kni", A, normals)
    t = np.einsum("kij,kj->ki", A, ts.wrist_pos[idx])
    R = A @ ts.wrist_rot[idx]
    f = lambda a: torch.tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    grasp = codec.encode(f(t), f(R), f(ts.joints[idx]))
    if with_frames:
        return f(cloud), f(normals), grasp, obj, f(A)
    return f(cloud), f(normals), grasp


def sdf_lookup(sdf: SDFGrids | None, obj: np.ndarray, A: torch.Tensor):
    """The signed distance function of a batch (hand points in the rotated frames of ``A``), or None."""
    if sdf is None:
        return None
    values, lo, hi = (torch.from_numpy(np.ascontiguousarray(a[obj])).float() for a in (sdf.values, sdf.lo, sdf.hi))
    return lambda H: grid_signed_distance(values, lo, hi, H @ A)  # H @ A: the rows of Aᵀ h, back in the canonical frame


def total_loss(losses: dict, config: CVAEConfig, kl_scale: float = 1.0) -> torch.Tensor:
    return sum(config.weight(n) * losses[n] * (kl_scale if n == "kl" else 1.0) for n in LOSS_NAMES if n in losses)


def samples_weighted(config: CVAEConfig) -> bool:
    """Whether training decodes prior samples (only when a ``sample_*`` term has a weight)."""
    return any(config.weight(n) > 0 for n in LOSS_NAMES if n.startswith("sample_"))


def grids_weighted(config: CVAEConfig) -> bool:
    """Whether training reads the objects' signed distance grids (the sample terms that need them)."""
    return config.weight("sample_penetration") > 0 or config.weight("sample_contact") > 0


def batch_conditions(model: GraspCVAE, hand_points: HandPoints, codec: GraspCodec, cloud, grasp, g: torch.Generator):
    """(the support planes of a batch, the true grasps' hand points) for a model that reads
    planes (the points go on to the losses), else (None, None)."""
    if not model.n_condition:
        return None, None
    with torch.no_grad():
        t, R, _, joints = codec.decode(grasp)
        true_points = hand_points(t, R, joints)
        return support_conditions(cloud, true_points, hand_points.radius, g), true_points


def evaluate(model, hand_points, codec, ts: TrainingSet, config: CVAEConfig, seed: int, batch: int = 256, sdf: SDFGrids | None = None) -> dict:
    """Mean losses over ``ts`` (fixed point subsets and noise from ``seed``, no rotation; the
    ``sample_*`` terms on ``sdf``'s grids when given)."""
    rng = np.random.default_rng([seed, 7777])
    g = torch.Generator().manual_seed(seed)
    sums = dict.fromkeys(LOSS_NAMES, 0.0)
    model.eval()
    with torch.no_grad():
        for s in range(0, len(ts), batch):
            idx = np.arange(s, min(len(ts), s + batch))
            cloud, normals, grasp, obj, A = batch_tensors(ts, idx, codec, config.n_points, rng, -1.0, with_frames=True)
            noise = torch.randn(len(idx), config.latent, generator=g)
            prior_noise = torch.randn(len(idx), config.latent, generator=g)
            cond, true_points = batch_conditions(model, hand_points, codec, cloud, grasp, g)
            pred, mu, logvar, sampled = model(cloud, grasp, noise, prior_noise, cond)
            losses = cvae_losses(hand_points, codec, pred, grasp, mu, logvar, cloud, normals, sampled, sdf_lookup(sdf, obj, A), cond, true_points)
            for n, v in losses.items():
                sums[n] += float(v) * len(idx)
    model.train()
    out = {n: v / len(ts) for n, v in sums.items()}
    out["total"] = sum(config.weight(n) * out[n] for n in LOSS_NAMES)
    return out


def split_objects(ts: TrainingSet, val_fraction: float, seed: int) -> tuple[TrainingSet, TrainingSet]:
    names = np.array(sorted(ts.objects.tolist()))
    perm = np.random.default_rng([seed, 4242]).permutation(len(names))
    n_val = max(1, int(round(val_fraction * len(names))))
    val = set(names[perm[:n_val]].tolist())
    return ts.subset_objects(sorted(set(names.tolist()) - val)), ts.subset_objects(sorted(val))


def train_cvae(hand, dataset_dir, out_dir, config: CVAEConfig | None = None, train: TrainConfig | None = None,
               progress: bool = True, command: str | None = None, init=None) -> pathlib.Path:
    """Train (or resume training) the CVAE of ``hand`` on ``dataset_dir``; returns the checkpoint path.

    ``init``: a CVAE checkpoint (same hand, same model sizes) whose weights the run starts from
    (fine-tuning, e.g. with other loss weights); recorded in the settings.
    """
    config = config or CVAEConfig()
    train = train or TrainConfig()
    torch.set_num_threads(train.threads)
    GraspDataset(dataset_dir)  # not a dataset: InvalidDataset now, before any work
    settings = {"cvae": config.to_dict(), "train": dataclasses.asdict(train), "dataset": str(dataset_dir),
                "dataset_hash": dataset_hash(dataset_dir), "hand": hand.name, "init": str(init) if init else None}
    out = claim_run(out_dir, settings)  # the learning-rate schedule spans the epochs: they must match too
    started = provenance()  # the code the run started with (a resumed run: the code of this sitting)
    ts_path = out / "trainset.npz"
    if ts_path.is_file():
        ts = TrainingSet.load(ts_path)
    else:
        log.info("building the training set from %s", dataset_dir)
        ts = build_training_set(dataset_dir, hand.joint_names, seed=train.seed, fraction=train.fraction)
        ts.save(ts_path)
    train_set, val_set = split_objects(ts, train.val_fraction, train.seed)
    with_samples = samples_weighted(config)
    train_sdf = val_sdf = None
    if grids_weighted(config):  # those sample_* terms read each object's signed distance grid, built once per run
        sdf_path = out / "sdf.npz"
        if sdf_path.is_file():
            sdf = SDFGrids.load(sdf_path)
        else:
            log.info("building signed distance grids of %d objects", len(ts.objects))
            sdf = build_sdf_grids(ts)
            sdf.save(sdf_path)
        train_sdf, val_sdf = sdf.subset_objects(train_set.objects), sdf.subset_objects(val_set.objects)
    codec = grasp_codec(hand, config.origin)
    hand_points = HandPoints(hand)
    torch.manual_seed(train.seed)
    model = GraspCVAE(config, codec.size)
    if init is not None:
        from optigrasp.prior.checkpoint import load_init

        # loss weights may change, and a model without the support condition may start one with it
        load_init(model, init, KIND, config.to_dict(), hand, ignore=("weights", "support"), widen=True,
                  complete=lambda c: CVAEConfig.from_dict(c).to_dict())
    opt = torch.optim.Adam(model.parameters(), lr=train.lr)
    steps_per_epoch = int(np.ceil(len(train_set) / train.batch_size))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs * steps_per_epoch, eta_min=train.lr / 20)
    state = TrainingState(out, model, opt, sched)
    start = state.resume()
    log_path = out / "log.jsonl"
    val = None
    for epoch in range(start, train.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng([train.seed, epoch])
        g = torch.Generator().manual_seed(train.seed * 100003 + epoch)
        order = rng.permutation(len(train_set))
        sums = dict.fromkeys(LOSS_NAMES, 0.0)
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{train.epochs}", disable=not progress, leave=False)
        for s in bar:
            kl_scale = min(1.0, (epoch + s / steps_per_epoch) / train.kl_warmup_epochs) if train.kl_warmup_epochs else 1.0
            idx = order[s * train.batch_size:(s + 1) * train.batch_size]
            cloud, normals, grasp, obj, A = batch_tensors(train_set, idx, codec, config.n_points, rng, train.augment_rad, with_frames=True)
            noise = torch.randn(len(idx), config.latent, generator=g)
            prior_noise = torch.randn(len(idx), config.latent, generator=g) if with_samples else None
            cond, true_points = batch_conditions(model, hand_points, codec, cloud, grasp, g)
            pred, mu, logvar, sampled = model(cloud, grasp, noise, prior_noise, cond)
            losses = cvae_losses(hand_points, codec, pred, grasp, mu, logvar, cloud, normals, sampled, sdf_lookup(train_sdf, obj, A), cond, true_points)
            loss = total_loss(losses, config, kl_scale)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            for n in losses:
                sums[n] += losses[n].item() * len(idx)
            bar.set_postfix(loss=f"{loss.item():.3f}")
        train_losses = {n: v / len(train_set) for n, v in sums.items() if n in losses}
        train_losses["total"] = sum(config.weight(n) * train_losses.get(n, 0.0) for n in LOSS_NAMES)
        val = evaluate(model, hand_points, codec, val_set, config, train.seed, sdf=val_sdf)
        seconds = time.perf_counter() - t0
        state.save(epoch + 1)
        line = {"epoch": epoch + 1, "seconds": round(seconds, 2), "train": train_losses, "val": val}
        with open(log_path, "a") as f:
            f.write(json.dumps(line) + "\n")
        msg = f"epoch {epoch + 1}/{train.epochs}: train {train_losses['total']:.4f}, val {val['total']:.4f} ({seconds:.0f} s)"
        log.info(msg)
        if progress:
            tqdm.write(msg)
    if val is None:
        val = evaluate(model, hand_points, codec, val_set, config, train.seed, sdf=val_sdf)
    sidecar = {
        "kind": KIND, "hand": hand.name, "joint_names": list(hand.joint_names), "latent": config.latent,
        "encoder": config.encoder, "config": config.to_dict(), "train": dataclasses.asdict(train),
        "normalisation": {"frame": "canonical (centroid, principal axes, third-moment signs)", "translation_scale_m": 0.1,
                          "rotation": "6-D (first two columns)", "joints": "[-1, 1] by the hand's limits"},
        "dataset": str(dataset_dir), "dataset_hash": settings["dataset_hash"], "dataset_grasps": int(len(ts)), "init": settings["init"],
        "train_objects": int(len(train_set.objects)), "val_objects": int(len(val_set.objects)),
        "final_val_losses": val, "command": command, "provenance": started,
    }
    return save_checkpoint(out / f"{KIND}_{hand.name}.pt", model.state_dict(), sidecar)
