"""Stage two: train the MV-DeepSDF set network to predict a vehicle's ground-truth latent.

Loss: MSE between the predicted and the stage-one latent; Adam (paper: lr 1e-5, 20 epochs, one
vehicle with all its sweeps per step). The DeepSDF decoder is not needed for training (it stays
frozen and is only used to decode predictions). Each epoch ends with a validation loss on held-out
vehicles and a checkpoint; ``resume`` continues from the last checkpoint and gives the same
weights as an uninterrupted run (data order depends on (seed, epoch) only; the model has no
randomness).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mvdeepsdf.mvnet import MVDeepSDF, MVNetConfig
from mvdeepsdf.runs import RunError, resolve_device
from mvdeepsdf.set_data import SweepSetDataset, VehicleSet, collate_sets
from mvdeepsdf.tracking import MetricsLog, atomic_bytes, atomic_json

__all__ = ["TrainMVConfig", "MVEpoch", "train_mv", "load_mv_model", "MODEL_FILE", "CHECKPOINT_FILE"]

log = logging.getLogger(__name__)

MODEL_FILE = "model.pt"
CHECKPOINT_FILE = "checkpoint.pt"
_FIELDS = ("epoch", "train_loss", "val_loss", "lr", "vehicles", "seconds")


@dataclass(frozen=True)
class TrainMVConfig:
    """How stage two is trained."""

    net: MVNetConfig = field(default_factory=MVNetConfig)
    """The set network (its latent size must match the latents)."""
    epochs: int = 20
    """Passes over the training vehicles."""
    lr: float = 1e-5
    """Adam learning rate (the paper's)."""
    batch_vehicles: int = 1
    """Vehicles per optimisation step (the paper: 1, with all its sweeps)."""
    points_per_sweep: int = 256
    """FPS points per sweep."""
    max_sweeps: int | None = None
    """Use at most this many sweeps per vehicle (None: all)."""
    train_split: str | None = "train"
    """Split of the sweep rows to train on (None: every vehicle)."""
    val_fraction: float = 0.1
    """Share of the training vehicles held out for the validation loss (by a hash of the id)."""
    seed: int = 0
    """Seed of the weight initialisation and of the data order."""
    tensorboard: bool = True
    """Also log to RUN/tensorboard."""

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["net"] = self.net.to_dict()
        return d


@dataclass(frozen=True)
class MVEpoch:
    """One epoch's numbers."""

    epoch: int
    train_loss: float
    val_loss: float
    lr: float
    vehicles: int
    seconds: float

    def row(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _is_val(instance_id: str, fraction: float, seed: int) -> bool:
    h = hashlib.sha256(f"{seed}:val:{instance_id}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64 < fraction


def _batches(items: list[VehicleSet], size: int, epoch: int, seed: int, shuffle: bool):
    order = list(range(len(items)))
    if shuffle:
        random.Random(seed * 1_000_003 + epoch).shuffle(order)
    for s in range(0, len(order), size):
        yield collate_sets([items[i] for i in order[s : s + size]])


def _mse(model: MVDeepSDF, batch, device: torch.device) -> torch.Tensor:
    pred = model(batch.points.to(device), batch.latents.to(device), batch.lengths.to(device))
    return torch.nn.functional.mse_loss(pred, batch.targets.to(device))


def _save(path: Path, payload: dict) -> None:
    buf = io.BytesIO()
    torch.save(payload, buf)
    atomic_bytes(path, buf.getvalue())


def load_mv_model(run_dir: str | Path, device: str | torch.device = "cpu") -> MVDeepSDF:
    """The trained set network of a run folder, in eval mode."""
    path = Path(run_dir) / MODEL_FILE
    if not path.is_file():
        raise RunError(f"{path}: no trained MV-DeepSDF model (written by `mvdeepsdf train`)")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    model = MVDeepSDF(MVNetConfig(**payload["net"]))
    model.load_state_dict(payload["state_dict"])
    return model.eval().to(device)


def train_mv(
    sweeps: str | Path,
    sweep_latents: str | Path,
    targets: str | Path,
    run_dir: str | Path,
    config: TrainMVConfig,
    *,
    device: str = "auto",
    resume: bool = False,
    on_epoch: Callable[[MVEpoch], None] | None = None,
    stop_after: int | None = None,
) -> list[MVEpoch]:
    """Train, checkpoint every epoch, write RUN/model.pt; returns the epochs run now.

    ``stop_after`` ends the run after that many epochs in this call (tests use it to interrupt).
    """
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    dev = resolve_device(device)
    data = SweepSetDataset(
        sweeps, sweep_latents, targets, points_per_sweep=config.points_per_sweep,
        split=config.train_split, max_sweeps=config.max_sweeps,
    )
    if data.latent_size != config.net.latent_size:
        raise RunError(
            f"the latents in {sweep_latents} have size {data.latent_size}, the network expects {config.net.latent_size}"
        )
    items = list(data)  # the FPS of every sweep once; training sets fit in memory
    val = [it for it in items if _is_val(it.instance_id, config.val_fraction, config.seed)]
    train = [it for it in items if not _is_val(it.instance_id, config.val_fraction, config.seed)]
    if not train:
        raise RunError(f"{sweeps}: no training vehicles with sweeps, latents and targets (split {config.train_split!r})")
    log.info("stage two: %d training and %d validation vehicles", len(train), len(val))

    torch.manual_seed(config.seed)
    model = MVDeepSDF(config.net).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    start = 0
    ckpt = run / CHECKPOINT_FILE
    if resume and ckpt.is_file():
        payload = torch.load(ckpt, map_location="cpu", weights_only=True)
        if payload["config"] != config.to_dict():
            raise RunError(f"{ckpt}: cannot resume with a different config")
        model.load_state_dict(payload["model"])
        optimizer.load_state_dict(payload["optimizer"])
        start = int(payload["epoch"])
        log.info("resuming %s after epoch %d", run, start)
    elif not resume and ckpt.is_file():
        raise RunError(f"{run} already holds a training run; pass --resume to continue it or use another --out")
    atomic_json(run / "config.json", config.to_dict())

    history: list[MVEpoch] = []
    with MetricsLog(run, _FIELDS, start_epoch=start, tensorboard=config.tensorboard) as metrics:
        for epoch in range(start + 1, config.epochs + 1):
            t0 = time.perf_counter()
            model.train()
            total, n = 0.0, 0
            for batch in _batches(train, config.batch_vehicles, epoch, config.seed, shuffle=True):
                optimizer.zero_grad()
                loss = _mse(model, batch, dev)
                loss.backward()
                optimizer.step()
                total += loss.item() * len(batch.instance_ids)
                n += len(batch.instance_ids)
            model.eval()
            with torch.no_grad():
                vl = [(_mse(model, b, dev).item(), len(b.instance_ids)) for b in _batches(val, 16, epoch, 0, False)]
            val_loss = sum(a * b for a, b in vl) / max(sum(b for _, b in vl), 1) if vl else math.nan
            stats = MVEpoch(epoch, total / n, val_loss, config.lr, n, time.perf_counter() - t0)
            metrics.log(stats.row())
            _save(ckpt, {"config": config.to_dict(), "model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch})
            history.append(stats)
            if on_epoch is not None:
                on_epoch(stats)
            if stop_after is not None and len(history) >= stop_after:
                return history
    _save(run / MODEL_FILE, {"net": config.net.to_dict(), "state_dict": model.state_dict(), "epochs": config.epochs})
    return history
