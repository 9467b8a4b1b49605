"""Stage two: train the MV-DeepSDF set network to predict a vehicle's ground-truth latent.

Loss: MSE between the predicted and the stage-one latent; Adam (paper: lr 1e-5, 20 epochs, one
vehicle with all its sweeps per step). The DeepSDF decoder is not needed for training (it stays
frozen and is only used to decode predictions). Each epoch ends with a validation loss on held-out
vehicles and a checkpoint; ``resume`` continues from the last checkpoint and gives the same
weights as an uninterrupted run (data order depends on (seed, epoch) only; the model has no
randomness).

Under ``torchrun`` (:mod:`mvdeepsdf.runtime.distributed`) each rank reads and FPS-samples its own sweep
shards (the dataset splits them), then the ranks exchange the examples, so every rank holds the
training set in the order one process would read it. Every rank forms the same batches of
``batch_vehicles`` vehicles (the global batch) and takes its contiguous part; the network is in
DistributedDataParallel and each rank's loss is its part's summed squared error times the number
of ranks over the global batch's element count, so the averaged gradient is that of the global
batch's MSE and the weights equal a single-process run's up to the order of float sums. A rank
with no vehicle in a batch (fewer vehicles than ranks) runs one with weight 0, to join the
all-reduce. The validation loss is all-reduced; rank 0 writes every file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from mvdeepsdf.runtime import distributed
from mvdeepsdf.runtime.distributed import DistInfo
from mvdeepsdf.setnet.network import MVDeepSDF, MVNetConfig
from data_manifests.storage import Location, open_storage, write_json_atomic
from mvdeepsdf.runtime.metrics_log import MetricsLog
from mvdeepsdf.runtime.runs import RunError, load_torch, save_torch
from mvdeepsdf.setnet.dataset import SetBatch, SweepSetDataset, VehicleSet, collate_sets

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

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainMVConfig:
        """The inverse of :meth:`to_dict` (unknown keys are an error)."""
        d = dict(d)
        net = MVNetConfig(**d.pop("net", {}))
        return cls(net=net, **d)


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


def _item_batches(items: list[VehicleSet], size: int, epoch: int, seed: int, shuffle: bool):
    """Lists of at most ``size`` vehicles: one epoch's (global) batches, in an order set by (seed, epoch)."""
    order = list(range(len(items)))
    if shuffle:
        random.Random(seed * 1_000_003 + epoch).shuffle(order)
    for s in range(0, len(order), size):
        yield [items[i] for i in order[s : s + size]]


def _batches(items: list[VehicleSet], size: int, epoch: int, seed: int, shuffle: bool):
    for batch in _item_batches(items, size, epoch, seed, shuffle):
        yield collate_sets(batch)


def _load_items(data: SweepSetDataset, dist: DistInfo) -> list[VehicleSet]:
    """Every example of ``data``, in single-process order, on every rank.

    Each rank reads (and FPS-samples) only its shards; the ranks then exchange their examples and
    put them back in shard order (the order of one process reading every shard).
    """
    if not dist.enabled:
        return list(data)
    position = {path: i for i, path in enumerate(data.reader.shards)}
    mine = [(position[shard], list(data.shard_examples(shard))) for shard in data.assigned_shards()]
    parts = sorted((part for rank_parts in distributed.all_gather_objects(mine) for part in rank_parts), key=lambda p: p[0])
    return [item for _, items in parts for item in items]


def _local_sse(model: torch.nn.Module, batch: list[VehicleSet], dist: DistInfo) -> tuple[torch.Tensor, float]:
    """This rank's part of a global batch: (the summed squared error, its weight in the loss).

    The weight is ``world_size / (B * D)``, so the rank-averaged gradient of ``sse * weight`` is
    that of the global batch's MSE; a rank without a vehicle runs the batch's first with weight 0.
    """
    part = batch[distributed.split_evenly(len(batch), dist.world_size, dist.rank)]
    weight = dist.world_size / (len(batch) * batch[0].latents.shape[1]) if part else 0.0
    b = collate_sets(part or batch[:1])
    dev = dist.device
    pred = model(b.points.to(dev), b.latents.to(dev), b.lengths.to(dev))  # (B_r, D)
    sse = torch.nn.functional.mse_loss(pred, b.targets.to(dev), reduction="sum")
    return sse, weight


def _mse(model: torch.nn.Module, batch: SetBatch, device: torch.device) -> torch.Tensor:
    pred = model(batch.points.to(device), batch.latents.to(device), batch.lengths.to(device))
    return torch.nn.functional.mse_loss(pred, batch.targets.to(device))


def load_mv_model(run_dir: Location, device: str | torch.device = "cpu") -> MVDeepSDF:
    """The trained set network of a run folder (local or ``s3://``), in eval mode."""
    path = open_storage(run_dir).member(MODEL_FILE)
    payload = load_torch(run_dir, MODEL_FILE, "MV-DeepSDF model", missing="no trained MV-DeepSDF model (written by `mvdeepsdf train`)")
    try:
        model = MVDeepSDF(MVNetConfig(**payload["net"]))
        model.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise RunError(f"{path}: not a valid MV-DeepSDF model: {exc}") from exc
    return model.eval().to(device)


def train_mv(
    sweeps: Location,
    sweep_latents: Location,
    targets: Location,
    run_dir: Location,
    config: TrainMVConfig,
    *,
    device: str = "auto",
    resume: bool = False,
    on_epoch: Callable[[MVEpoch], None] | None = None,
    stop_after: int | None = None,
) -> list[MVEpoch]:
    """Train, checkpoint every epoch, write RUN/model.pt; returns the epochs run now.

    Every folder may be local or an ``s3://`` prefix. ``stop_after`` ends the run after that many
    epochs in this call (tests use it to interrupt).
    Under torchrun every rank calls this with the same arguments (see the module docstring).
    """
    run = open_storage(run_dir)
    dist = distributed.setup(device)
    dev = dist.device
    with distributed.main_rank_lock(run, "mvdeepsdf train"):  # rank 0 holds it; before the folder is read
        if dist.is_main:
            run.make()
        data = SweepSetDataset(
            sweeps, sweep_latents, targets, points_per_sweep=config.points_per_sweep,
            split=config.train_split, max_sweeps=config.max_sweeps,
        )
        if data.latent_size != config.net.latent_size:
            raise RunError(
                f"the latents in {sweep_latents} have size {data.latent_size}, the network expects {config.net.latent_size}"
            )
        items = _load_items(data, dist)  # the FPS of every sweep once; training sets fit in memory
        val = [it for it in items if _is_val(it.instance_id, config.val_fraction, config.seed)]
        train = [it for it in items if not _is_val(it.instance_id, config.val_fraction, config.seed)]
        if not train:
            raise RunError(f"{sweeps}: no training vehicles with sweeps, latents and targets (split {config.train_split!r})")
        log.info("stage two: %d training and %d validation vehicles", len(train), len(val))
        if dist.enabled and config.batch_vehicles < dist.world_size:
            log.warning("batch_vehicles = %d < %d ranks: some ranks idle in every step (the result is the same); "
                        "one process trains as fast, or train several models side by side (python -m pipelines "
                        "does: docs/scaling.md)", config.batch_vehicles, dist.world_size)

        torch.manual_seed(config.seed)
        model = MVDeepSDF(config.net).to(dev)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
        start = 0
        ckpt = run.member(CHECKPOINT_FILE)
        has_ckpt = run.is_file(CHECKPOINT_FILE)
        distributed.check_same(has_ckpt, f"whether {ckpt} exists", distributed.SHARED_RUN_HINT)
        if resume and has_ckpt:
            payload = load_torch(run, CHECKPOINT_FILE, "MV-DeepSDF checkpoint")
            if payload.get("config") != config.to_dict():
                raise RunError(f"{ckpt}: cannot resume with a different config")
            model.load_state_dict(payload["model"])
            optimizer.load_state_dict(payload["optimizer"])
            start = int(payload["epoch"])
            log.info("resuming %s after epoch %d", run, start)
        elif not resume and has_ckpt:
            raise RunError(f"{run} already holds a training run; pass --resume to continue it or use another --out")
        distributed.check_same(start, f"the epoch {ckpt} resumes from", distributed.SHARED_RUN_HINT)
        distributed.barrier()  # every rank has checked and read the run folder before rank 0 writes to it
        if dist.is_main:
            write_json_atomic(run.member("config.json"), config.to_dict())
        net = distributed.wrap_ddp(model, dist)

        history: list[MVEpoch] = []
        metrics = MetricsLog(run, _FIELDS, start_epoch=start, tensorboard=config.tensorboard) if dist.is_main else None
        with metrics if metrics is not None else contextlib.nullcontext():
            for epoch in range(start + 1, config.epochs + 1):
                t0 = time.perf_counter()
                if dist.enabled:
                    train_loss, val_loss = _epoch_distributed(net, model, optimizer, train, val, config, epoch, dist)
                else:
                    train_loss, val_loss = _epoch(model, optimizer, train, val, config, epoch, dev)
                stats = MVEpoch(epoch, train_loss, val_loss, config.lr, len(train), time.perf_counter() - t0)
                if dist.is_main:
                    metrics.log(stats.row())
                    save_torch(run, CHECKPOINT_FILE, {"config": config.to_dict(), "model": model.state_dict(), "optimizer": optimizer.state_dict(), "epoch": epoch})
                distributed.barrier()  # a rank past this epoch implies its checkpoint is on disk
                history.append(stats)
                if on_epoch is not None:
                    on_epoch(stats)
                if stop_after is not None and len(history) >= stop_after:
                    return history
        if dist.is_main:
            save_torch(run, MODEL_FILE, {"net": config.net.to_dict(), "state_dict": model.state_dict(), "epochs": config.epochs})
        distributed.barrier()  # every rank returns once model.pt exists
        return history


def _epoch(
    model: MVDeepSDF, optimizer: torch.optim.Optimizer, train: list[VehicleSet], val: list[VehicleSet],
    config: TrainMVConfig, epoch: int, dev: torch.device,
) -> tuple[float, float]:
    """One single-process epoch: (mean train MSE over vehicles, validation MSE or NaN)."""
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
    return total / n, val_loss


def _epoch_distributed(
    net: torch.nn.Module, model: MVDeepSDF, optimizer: torch.optim.Optimizer, train: list[VehicleSet],
    val: list[VehicleSet], config: TrainMVConfig, epoch: int, dist: DistInfo,
) -> tuple[float, float]:
    """One epoch on this rank's part of every global batch (``net``: ``model`` in DDP).

    Returns the same numbers as :func:`_epoch` (all-reduced): train and validation MSE.
    """
    net.train()
    train_sse = val_sse = 0.0  # this rank's summed squared errors
    for batch in _item_batches(train, config.batch_vehicles, epoch, config.seed, shuffle=True):
        optimizer.zero_grad()
        sse, weight = _local_sse(net, batch, dist)
        (sse * weight).backward()
        optimizer.step()
        train_sse += sse.item() if weight else 0.0
    model.eval()
    with torch.no_grad():  # the plain module: no gradient, nothing for DDP to synchronise
        for batch in _item_batches(val, 16, epoch, 0, False):
            sse, weight = _local_sse(model, batch, dist)
            val_sse += sse.item() if weight else 0.0
    sums = torch.tensor([train_sse, val_sse], dtype=torch.float64, device=dist.device)
    train_sse, val_sse = distributed.all_reduce_sum_(sums).tolist()
    d = config.net.latent_size
    return train_sse / (len(train) * d), (val_sse / (len(val) * d) if val else math.nan)
