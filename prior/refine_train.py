"""Training of the learned refinement network on the CVAE's samples: self-supervised, resumable, on a CPU.

``train_refine(hand, dataset_dir, out_dir, ...)`` writes into ``out_dir``:

- ``trainset.npz``: the training objects' clouds and normals in canonical frames (built once,
  from the objects of the grasp dataset; its grasps are not used);
- ``state.pt`` after every epoch (atomic; the resume point); ``log.jsonl``, one line per epoch;
- ``refine_<hand>.pt`` and ``.json``: the final model and its sidecar.

Every step draws a batch of training objects, a random subset of each cloud, a rotation (the
CVAE's augmentation: a canonical sign flip and a small rotation), and one CVAE sample per object
(frozen prior, latent from N(0, I)). The sample is first taken through 0, 1 or 2 steps of the
network without gradients (so that the step learns to continue from its own output, as it is
applied 1–3 times), then one step is trained on the losses of ``optigrasp.prior.refine_net``.
Validation: held-out objects, fixed samples, the losses after 0 (the prior's grasps), 1, 2
and 3 steps. Everything random derives from (seed, epoch): an interrupted run resumes to the same result.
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
from optigrasp.prior.checkpoint import TrainingState, claim_run, load_checkpoint, save_checkpoint, shipped_checkpoint
from optigrasp.prior.cvae import CVAEConfig, GraspCodec, GraspCVAE, HandPoints, grasp_codec
from optigrasp.prior.data import TrainingSet, augment, build_training_set, dataset_hash
from optigrasp.prior.refine_net import KIND, LOSS_NAMES, MAX_STEPS, RefineNet, RefineNetConfig, candidate_features, refine_losses, total_loss
from optigrasp.prior.sampler import KIND as CVAE_KIND
from optigrasp.prior.train import split_objects
from optigrasp.provenance import provenance

__all__ = ["RefineTrainConfig", "train_refine"]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RefineTrainConfig:
    """Optimisation settings.

    Attributes:
        epochs: epochs of ``steps_per_epoch`` steps.
        steps_per_epoch: optimizer steps per epoch.
        batch_size: prior samples per step.
        lr: Adam learning rate (cosine decay to ``lr / 20``).
        augment_rad: largest small rotation of the augmentation, rad.
        val_samples: prior samples per held-out object in the validation.
        val_fraction: share of the objects held out.
        seed: seeds everything random.
        threads: torch threads.
    """

    epochs: int = 20
    steps_per_epoch: int = 100
    batch_size: int = 64
    lr: float = 1e-3
    augment_rad: float = 0.25
    val_samples: int = 8
    val_fraction: float = 0.1
    seed: int = 0
    threads: int = 2

    def __post_init__(self):
        for name in ("epochs", "steps_per_epoch", "batch_size", "val_samples", "threads"):
            check_count(name, getattr(self, name))
        if not self.lr > 0:
            raise InvalidConfig("lr must be > 0")
        if not 0 < self.val_fraction < 1:
            raise InvalidConfig("val_fraction must be in (0, 1)")


def _frozen_prior(hand, path) -> tuple[GraspCVAE, pathlib.Path]:
    path = pathlib.Path(shipped_checkpoint(CVAE_KIND, hand.name) if path is None else path)
    state, side = load_checkpoint(path, CVAE_KIND, hand)
    model = GraspCVAE(CVAEConfig.from_dict(side["config"]), GraspCodec(hand.joint_lower, hand.joint_upper).size)
    model.load_state_dict(state)
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval(), path


def _batch(ts: TrainingSet, obj: np.ndarray, n_points: int, n_prior: int, rng, augment_rad: float):
    """(cloud, normals) (k, n_points, 3) of objects ``obj``, rotated, and the prior's input (k, n_prior, 3)."""
    k = len(obj)
    pick = np.argsort(rng.random((k, ts.clouds.shape[1])), axis=1)[:, :n_points]
    cloud, normals = ts.clouds[obj[:, None], pick], ts.normals[obj[:, None], pick]
    A = augment(rng, k, augment_rad) if augment_rad >= 0 else np.broadcast_to(np.eye(3), (k, 3, 3))
    f = lambda a: torch.tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    cloud, normals = f(np.einsum("kij,knj->kni", A, cloud)), f(np.einsum("kij,knj->kni", A, normals))
    return cloud, normals, cloud[:, :n_prior]


def _prior_samples(prior: GraspCVAE, prior_cloud: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    with torch.no_grad():
        z = torch.randn(len(prior_cloud), prior.config.latent, generator=g)
        return prior.decode(prior.object_encoder(prior_cloud), z)


def evaluate(model, prior, hand_points, codec, ts: TrainingSet, config: RefineNetConfig, train: RefineTrainConfig) -> dict:
    """Mean losses over held-out samples after 0..MAX_STEPS steps: {"step0": {...}, "step1": {...}, ...}."""
    rng = np.random.default_rng([train.seed, 9191])
    g = torch.Generator().manual_seed(train.seed + 9191)
    obj = np.repeat(np.arange(len(ts.objects)), train.val_samples)
    sums = {f"step{s}": dict.fromkeys(LOSS_NAMES, 0.0) for s in range(MAX_STEPS + 1)}
    model.eval()
    with torch.no_grad():
        for s in range(0, len(obj), 128):
            o = obj[s:s + 128]
            cloud, normals, prior_cloud = _batch(ts, o, config.n_points, prior.config.n_points, rng, -1.0)
            g0 = _prior_samples(prior, prior_cloud, g)
            gk = g0
            for step in range(MAX_STEPS + 1):
                if step:
                    gk = model(gk, candidate_features(hand_points, codec, gk, cloud, normals))
                # the contact and penetration of the grasp reached; distance: from the prior's sample
                for n, v in refine_losses(hand_points, codec, g0, gk, cloud, normals, config).items():
                    sums[f"step{step}"][n] += float(v) * len(o)
    model.train()
    out = {}
    for key, d in sums.items():
        out[key] = {n: v / len(obj) for n, v in d.items()}
        out[key]["total"] = sum(config.weight(n) * out[key][n] for n in LOSS_NAMES)
    return out


def train_refine(hand, dataset_dir, out_dir, config: RefineNetConfig | None = None, train: RefineTrainConfig | None = None,
                 prior_checkpoint=None, progress: bool = True, command: str | None = None) -> pathlib.Path:
    """Train (or resume training) the refinement network of ``hand``; returns the checkpoint path.

    ``dataset_dir`` names the training objects (a grasp dataset's objects); ``prior_checkpoint``
    the CVAE whose samples it learns to refine (default: the shipped one).
    """
    config = config or RefineNetConfig()
    train = train or RefineTrainConfig()
    torch.set_num_threads(train.threads)
    from optigrasp.dataset import GraspDataset

    GraspDataset(dataset_dir)  # not a dataset: InvalidDataset now, before any work
    prior, prior_path = _frozen_prior(hand, prior_checkpoint)
    settings = {"refine_net": config.to_dict(), "train": dataclasses.asdict(train), "dataset": str(dataset_dir),
                "dataset_hash": dataset_hash(dataset_dir), "hand": hand.name, "prior_checkpoint": str(prior_path)}
    out = claim_run(out_dir, settings)
    started = provenance()
    ts_path = out / "trainset.npz"
    if ts_path.is_file():
        ts = TrainingSet.load(ts_path)
    else:
        log.info("building the training clouds from %s", dataset_dir)
        ts = build_training_set(dataset_dir, hand.joint_names, seed=train.seed, fraction=1e-9)  # one grasp per object: only the clouds are used
        ts.save(ts_path)
    train_set, val_set = split_objects(ts, train.val_fraction, train.seed)
    codec = grasp_codec(hand, prior.config.origin)  # the prior's grasp vectors, which the network refines
    hand_points = HandPoints(hand)
    torch.manual_seed(train.seed)
    model = RefineNet(config, codec.size, hand_points.n_contact)
    opt = torch.optim.Adam(model.parameters(), lr=train.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=train.epochs * train.steps_per_epoch, eta_min=train.lr / 20)
    state = TrainingState(out, model, opt, sched)
    start = state.resume()
    log_path = out / "log.jsonl"
    val = None
    for epoch in range(start, train.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng([train.seed, epoch])
        g = torch.Generator().manual_seed(train.seed * 100003 + epoch)
        sums = dict.fromkeys(LOSS_NAMES, 0.0)
        bar = tqdm(range(train.steps_per_epoch), desc=f"epoch {epoch + 1}/{train.epochs}", disable=not progress, leave=False)
        for _ in bar:
            obj = rng.integers(len(train_set.objects), size=train.batch_size)
            cloud, normals, prior_cloud = _batch(train_set, obj, config.n_points, prior.config.n_points, rng, train.augment_rad)
            g_in = _prior_samples(prior, prior_cloud, g)
            pre = int(rng.integers(MAX_STEPS))  # 0, 1 or 2 steps already taken
            with torch.no_grad():
                for _ in range(pre):
                    g_in = model(g_in, candidate_features(hand_points, codec, g_in, cloud, normals))
            g_out = model(g_in, candidate_features(hand_points, codec, g_in, cloud, normals))
            losses = refine_losses(hand_points, codec, g_in, g_out, cloud, normals, config)
            loss = total_loss(losses, config)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            for n in LOSS_NAMES:
                sums[n] += losses[n].item() / train.steps_per_epoch
            bar.set_postfix(loss=f"{loss.item():.4f}")
        sums["total"] = sum(config.weight(n) * sums[n] for n in LOSS_NAMES)
        val = evaluate(model, prior, hand_points, codec, val_set, config, train)
        seconds = time.perf_counter() - t0
        state.save(epoch + 1)
        with open(log_path, "a") as f:
            f.write(json.dumps({"epoch": epoch + 1, "seconds": round(seconds, 2), "train": sums, "val": val}) + "\n")
        msg = (f"epoch {epoch + 1}/{train.epochs}: train {sums['total']:.5f}; val penetration mm "
               + " → ".join(f"{1e3 * val[f'step{s}']['penetration']:.2f}" for s in range(MAX_STEPS + 1))
               + ", contact mm " + " → ".join(f"{1e3 * val[f'step{s}']['contact']:.1f}" for s in range(MAX_STEPS + 1))
               + f" ({seconds:.0f} s)")
        log.info(msg)
        if progress:
            tqdm.write(msg)
    if val is None:
        val = evaluate(model, prior, hand_points, codec, val_set, config, train)
    sidecar = {
        "kind": KIND, "hand": hand.name, "joint_names": list(hand.joint_names), "config": config.to_dict(),
        "train": dataclasses.asdict(train), "prior_checkpoint": str(prior_path), "dataset": str(dataset_dir),
        "dataset_hash": settings["dataset_hash"], "train_objects": int(len(train_set.objects)), "val_objects": int(len(val_set.objects)),
        "normalisation": {"frame": "canonical frame of the cloud (principal_frame)", "features": "signed distance, normal, offset per contact candidate / 0.02 m"},
        "cvae_origin": prior.config.origin, "final_val_losses": val, "command": command, "provenance": started,
    }
    return save_checkpoint(out / f"{KIND}_{hand.name}.pt", model.state_dict(), sidecar)
