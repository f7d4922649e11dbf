"""Checkpoints of the learned parts: a torch state dict (read with ``weights_only=True``) and a JSON sidecar.

``<name>.pt`` holds tensors only; ``<name>.json`` says what they are: the kind of model, the
hand, its joint names (in order), the model's config, the normalisation, the dataset's hash,
the commit and the final losses. A checkpoint whose sidecar names another hand or another joint
order than the hand it is loaded for is refused (:class:`~optigrasp.errors.InvalidCheckpoint`).
"""

from __future__ import annotations

import json
import logging
import pathlib

import torch

from optigrasp import assets
from optigrasp.dataset import write_json_atomic
from optigrasp.errors import InvalidCheckpoint, InvalidConfig
from optigrasp.grasps import atomic_write

__all__ = ["save_checkpoint", "load_checkpoint", "load_init", "shipped_checkpoint", "atomic_torch_save", "claim_run", "TrainingState"]


def atomic_torch_save(obj, path) -> pathlib.Path:
    """``torch.save`` to a temporary file in the same folder, then rename (:func:`atomic_write`)."""
    return atomic_write(path, lambda f: torch.save(obj, f))


def save_checkpoint(path, state_dict: dict, sidecar: dict) -> pathlib.Path:
    """Write ``path`` (.pt, the state dict) and its sidecar ``path`` with suffix .json."""
    path = pathlib.Path(path).with_suffix(".pt")
    atomic_torch_save({k: v.detach().cpu().contiguous() for k, v in state_dict.items()}, path)
    write_json_atomic(path.with_suffix(".json"), sidecar)
    return path


def load_checkpoint(path, kind: str, hand=None) -> tuple[dict, dict]:
    """(state dict, sidecar) of the checkpoint at ``path``, checked against ``kind`` and ``hand``.

    Raises InvalidCheckpoint when a file is missing or unreadable, the sidecar is of another kind
    of model, or (``hand`` given) of another hand or joint order.
    """
    path = pathlib.Path(path).with_suffix(".pt")
    side = path.with_suffix(".json")
    if not path.is_file() or not side.is_file():
        raise InvalidCheckpoint(f"{path}: checkpoint needs both {path.name} and {side.name}")
    try:
        sidecar = json.loads(side.read_text())
    except json.JSONDecodeError as e:
        raise InvalidCheckpoint(f"{side}: not valid JSON ({e})") from None
    if sidecar.get("kind") != kind:
        raise InvalidCheckpoint(f"{path}: a {sidecar.get('kind')!r} checkpoint, not a {kind!r} one")
    if hand is not None:
        if sidecar.get("hand") != hand.name:
            raise InvalidCheckpoint(f"{path}: made for hand {sidecar.get('hand')!r}, not {hand.name!r}")
        if list(sidecar.get("joint_names", [])) != list(hand.joint_names):
            raise InvalidCheckpoint(
                f"{path}: joint order {sidecar.get('joint_names')} differs from hand {hand.name!r}'s {list(hand.joint_names)}"
            )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged or non-tensor file: torch raises several kinds
        raise InvalidCheckpoint(f"{path}: unreadable state dict ({e})") from None
    if not isinstance(state, dict):
        raise InvalidCheckpoint(f"{path}: not a state dict")
    return state, sidecar


def load_init(model: torch.nn.Module, path, kind: str, config: dict, hand=None, ignore: tuple[str, ...] = (), widen: bool = False,
              complete=None) -> None:
    """Load into ``model`` the weights of the ``kind`` checkpoint at ``path`` (fine-tuning), whose
    sidecar config must equal ``config`` but for the keys in ``ignore``; InvalidConfig if it does not.

    ``widen``: a weight matrix with fewer input columns than the model's takes zeros for the
    missing last columns (a model given a new input, such as a condition, starts as the
    checkpoint did: the new input has no effect until trained). ``complete``: a function giving
    a sidecar's config with the defaults of fields added since it was written.
    """
    state, side = load_checkpoint(path, kind, hand)
    sizes = lambda c: {k: v for k, v in (c or {}).items() if k not in ignore}  # noqa: E731
    if sizes(complete(side.get("config") or {}) if complete else side.get("config")) != sizes(config):
        raise InvalidConfig(f"{path}: a model of other sizes ({sizes(side.get('config'))}) cannot start this run ({sizes(config)})")
    if widen:
        own = model.state_dict()
        for k, v in list(state.items()):
            w = own.get(k)
            if w is not None and v.ndim == 2 and w.ndim == 2 and v.shape[0] == w.shape[0] and v.shape[1] < w.shape[1]:
                state[k] = torch.cat([v, v.new_zeros(v.shape[0], w.shape[1] - v.shape[1])], dim=1)
    model.load_state_dict(state)


def shipped_checkpoint(kind: str, hand_name: str, variant: str | None = None) -> pathlib.Path:
    """Path of the checkpoint of ``kind`` for ``hand_name`` shipped in assets/checkpoints
    (``<kind>_<hand>.pt``; with ``variant``, ``<kind>_<hand>_<variant>.pt``)."""
    suffix = f"_{variant}" if variant else ""
    path = assets.path("checkpoints", f"{kind}_{hand_name}{suffix}.pt")
    if not path.is_file():
        folder = assets.path("checkpoints")
        stems = sorted(p.stem[len(kind) + 1:] for p in folder.glob(f"{kind}_*.pt")) if folder.is_dir() else []
        hands = [s[: len(s) - len(suffix)] for s in stems if s.endswith(suffix)]
        have = [h for h in hands if "_" not in h]  # hand names hold no "_"; the rest are other variants
        what = f"{kind} ({variant})" if variant else kind
        raise InvalidCheckpoint(
            f"no shipped {what} checkpoint for hand {hand_name!r}; shipped: {', '.join(have) or 'none'}"
            f" (train one with `optigrasp train {kind}` and load it by path)"
        )
    return path


def claim_run(out, settings: dict) -> pathlib.Path:
    """Make the run folder ``out`` and record ``settings`` in its settings.json; a folder holding a
    run of other settings is refused (InvalidConfig): its schedule and data would not continue.
    The torch thread count (``settings["train"]["threads"]``) may change between sittings: it
    does not enter the model."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "settings.json"

    def binding(s: dict) -> dict:
        s = json.loads(json.dumps(s))
        if isinstance(s.get("train"), dict):
            s["train"].pop("threads", None)
        return s

    if path.is_file() and binding(json.loads(path.read_text())) != binding(settings):
        raise InvalidConfig(f"{out}: holds a run with other settings ({path}); use another --out, or the same settings to resume it")
    write_json_atomic(path, settings)
    return out


class TrainingState:
    """The resume point of a training run, ``state.pt`` in its folder: model, optimizer, scheduler
    and the epochs finished, written atomically after every epoch."""

    def __init__(self, out, model, optimizer, scheduler):
        self.path = pathlib.Path(out) / "state.pt"
        self.model, self.optimizer, self.scheduler = model, optimizer, scheduler

    def resume(self) -> int:
        """Load the state if there is one; the number of epochs already finished."""
        if not self.path.is_file():
            return 0
        state = torch.load(self.path, map_location="cpu", weights_only=True)
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        logging.getLogger(__name__).info("resuming after epoch %d", int(state["epoch"]))
        return int(state["epoch"])

    def save(self, epochs_done: int) -> None:
        atomic_torch_save({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                           "scheduler": self.scheduler.state_dict(), "epoch": epochs_done}, self.path)
