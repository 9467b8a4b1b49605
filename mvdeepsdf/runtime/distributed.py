"""Data-parallel training under ``torchrun``: the process group, this rank's device, collectives.

``torchrun`` starts one process per rank and sets ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` (and
the rendezvous variables) in each. :func:`setup` reads them, joins the process group once per
process (gloo when the device is the CPU, nccl when it is CUDA) and picks this rank's device
(``cuda:LOCAL_RANK``). A process that ``torchrun`` did not start, or a world of one, gets no
process group at all: every helper here is then a no-op, so single-process training runs exactly
the code it ran before distributed training existed.

The trainers use the group like this: every rank computes the same global batch order from the
seed, takes its part of each global batch (the decoder: the shapes it owns; MV-DeepSDF: a
contiguous part, :func:`split_evenly`), scales its loss by ``world_size`` over the
global batch size (DistributedDataParallel averages gradients over ranks, so the average is the
gradient of the global batch's mean loss), and only rank 0 writes files; :func:`barrier` makes the
others wait for those files where it matters. Rank 0 alone holds the run folder's writer lock
(:func:`main_rank_lock`, :mod:`data_manifests.lock`); when it cannot, every rank raises.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from data_manifests.lock import FolderLock, FolderLockedError
from data_manifests.storage import Location, Storage, StorageError
from mvdeepsdf.runtime.runs import RunError, resolve_device

__all__ = [
    "DistInfo",
    "setup",
    "cleanup",
    "env_ranks",
    "rank_and_world",
    "is_main",
    "barrier",
    "all_reduce_sum_",
    "average_gradients_",
    "all_gather_objects",
    "broadcast_object",
    "wrap_ddp",
    "split_evenly",
    "rank_seed",
    "gather_rng_states",
    "restore_rng_state",
    "main_rank_lock",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the (possibly one-process) training job."""

    rank: int
    """Global rank, 0 .. world_size - 1."""
    world_size: int
    """Number of processes; 1: no process group, plain single-process training."""
    local_rank: int
    """Rank on this machine (the CUDA device index under torchrun)."""
    device: torch.device
    """This rank's compute device."""

    @property
    def enabled(self) -> bool:
        """True when there is more than one rank (collectives and DDP are in use)."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """True on rank 0, the rank that writes checkpoints, metrics and outputs."""
        return self.rank == 0


def env_ranks() -> tuple[int, int, int]:
    """``(RANK, WORLD_SIZE, LOCAL_RANK)`` as torchrun set them; ``(0, 1, 0)`` outside torchrun.

    Raises:
        RunError: the variables are set but inconsistent (e.g. RANK >= WORLD_SIZE).
    """
    if "WORLD_SIZE" not in os.environ:
        return 0, 1, 0
    try:
        world = int(os.environ["WORLD_SIZE"])
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", str(rank)))
    except ValueError as exc:
        raise RunError(f"cannot read the torchrun environment (RANK, WORLD_SIZE, LOCAL_RANK): {exc}") from None
    if world < 1 or not 0 <= rank < world or local < 0:
        raise RunError(f"inconsistent torchrun environment: RANK={rank}, WORLD_SIZE={world}, LOCAL_RANK={local}")
    return rank, world, local


def _initialized() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def _rank_device(device: str, local_rank: int, world: int) -> torch.device:
    dev = resolve_device(device)
    if dev.type != "cuda" or world == 1:
        return dev
    if dev.index is not None:
        raise RunError(f"--device {device}: under torchrun every rank uses cuda:LOCAL_RANK; pass --device cuda or auto")
    if local_rank >= torch.cuda.device_count():
        raise RunError(f"LOCAL_RANK {local_rank} but only {torch.cuda.device_count()} CUDA device(s) are visible")
    return torch.device("cuda", local_rank)


def setup(device: str = "auto") -> DistInfo:
    """Join the torchrun process group (once per process) and pick this rank's device.

    Args:
        device: ``auto``, ``cpu`` or ``cuda`` (``cuda[:i]`` outside torchrun). Under torchrun a
            CUDA device becomes ``cuda:LOCAL_RANK`` and the backend nccl; the CPU uses gloo.

    Returns:
        The rank, world size, local rank and device. Outside torchrun (or with one process):
        rank 0 of 1 and the device :func:`mvdeepsdf.runtime.runs.resolve_device` gives, no process group.

    Raises:
        RunError: CUDA asked for without one, an explicit ``cuda:i`` under torchrun, LOCAL_RANK
            beyond the visible devices, or a process group already joined with another backend.
    """
    if _initialized():
        rank, world = torch.distributed.get_rank(), torch.distributed.get_world_size()
        local = env_ranks()[2] if "LOCAL_RANK" in os.environ else rank
        dev = _rank_device(device, local, world)
        backend = torch.distributed.get_backend()
        if world > 1 and dev.type == "cuda" and "nccl" not in backend:
            raise RunError(f"the process group uses {backend}, but device {dev} needs nccl")
    else:
        rank, world, local = env_ranks()
        dev = _rank_device(device, local, world)
        if world > 1:
            if dev.type == "cuda":
                torch.cuda.set_device(dev)
            backend = "nccl" if dev.type == "cuda" else "gloo"
            kwargs = {"device_id": dev} if dev.type == "cuda" else {}
            torch.distributed.init_process_group(backend=backend, **kwargs)
            log.info("rank %d of %d joined the %s process group (device %s)", rank, world, backend, dev)
    if dev.type == "cuda" and world > 1:
        torch.cuda.set_device(dev)
    return DistInfo(rank=rank, world_size=world, local_rank=local, device=dev)


def cleanup() -> None:
    """Leave the process group if this process joined one (call once at the end of the job)."""
    if _initialized():
        import gc

        gc.collect()  # drop finished DDP work objects (they hold tensors) while the interpreter is fully alive
        torch.distributed.destroy_process_group()


def rank_and_world() -> tuple[int, int]:
    """``(rank, world_size)`` of the joined process group; ``(0, 1)`` when there is none."""
    if _initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def is_main() -> bool:
    """True on rank 0: of the joined group, else as torchrun's ``RANK`` says (True outside torchrun)."""
    if _initialized():
        return torch.distributed.get_rank() == 0
    return env_ranks()[0] == 0


def barrier() -> None:
    """Wait until every rank gets here (a no-op without a process group)."""
    if _initialized() and torch.distributed.get_world_size() > 1:
        torch.distributed.barrier()


def all_reduce_sum_(tensor: torch.Tensor) -> torch.Tensor:
    """Sum ``tensor`` over ranks in place (on this rank's device) and return it; a no-op alone."""
    if _initialized() and torch.distributed.get_world_size() > 1:
        torch.distributed.all_reduce(tensor, op=torch.distributed.ReduceOp.SUM)
    return tensor


def average_gradients_(params: list[nn.Parameter]) -> None:
    """Replace each parameter's gradient by its mean over ranks (what DDP does to its module's).

    A parameter without a gradient on this rank counts as a zero gradient, so every rank takes
    part in the same collective. One flat all-reduce for all of them.
    """
    if not (_initialized() and torch.distributed.get_world_size() > 1) or not params:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    torch.distributed.all_reduce(flat, op=torch.distributed.ReduceOp.SUM)
    flat.div_(torch.distributed.get_world_size())
    offset = 0
    for p in params:
        n = p.grad.numel()
        p.grad.copy_(flat[offset : offset + n].view_as(p.grad))
        offset += n


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order; ``[obj]`` without a process group."""
    if not (_initialized() and torch.distributed.get_world_size() > 1):
        return [obj]
    out: list[Any] = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank; ``obj`` itself without a process group."""
    if not (_initialized() and torch.distributed.get_world_size() > 1):
        return obj
    box = [obj]
    torch.distributed.broadcast_object_list(box, src=src)
    return box[0]


SHARED_RUN_HINT = ("with ranks on several machines the run folder must be storage every rank sees: an s3:// prefix "
                   "or a shared file system")
"""What :func:`check_same` tells the user when the ranks see different run folders."""


def check_same(value: Any, what: str, hint: str = "") -> None:
    """Raise :class:`~mvdeepsdf.runtime.runs.RunError` on every rank unless every rank holds the same ``value``.

    ``what`` names the value in the message (with each rank's), ``hint`` says what to do. A no-op
    without a process group.
    """
    values = all_gather_objects(value)
    if any(v != values[0] for v in values):
        seen = ", ".join(f"rank {r}: {v!r}" for r, v in enumerate(values))
        raise RunError(f"the ranks disagree on {what} ({seen}){'; ' + hint if hint else ''}")


def wrap_ddp(module: nn.Module, info: DistInfo) -> nn.Module:
    """``module`` in DistributedDataParallel when there are several ranks, else ``module`` itself.

    The wrapped module's parameters are the module's own (state dicts of ``module`` stay valid);
    DDP broadcasts rank 0's parameters once when it is built.
    """
    if not info.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=ids)


def split_evenly(n: int, world_size: int, rank: int) -> slice:
    """The contiguous part of ``range(n)`` that ``rank`` takes: sizes differ by at most one.

    The first ``n % world_size`` ranks take one more (as :func:`numpy.array_split`); with
    ``n < world_size`` the last ranks take nothing.
    """
    base, extra = divmod(n, world_size)
    lo = rank * base + min(rank, extra)
    return slice(lo, lo + base + (1 if rank < extra else 0))


def rank_seed(seed: int, rank: int, salt: int = 0) -> int:
    """The torch seed of ``rank`` (dropout): ``seed`` itself on rank 0 (salt 0), a distinct stream elsewhere."""
    if rank == 0 and salt == 0:
        return seed
    return int(np.random.SeedSequence([seed, 0xD15, rank, salt]).generate_state(1, dtype=np.uint64)[0] >> 1)


def gather_rng_states(info: DistInfo) -> list[dict[str, torch.Tensor | None]]:
    """Every rank's torch RNG states (CPU, and its own CUDA device), in rank order, on every rank.

    For checkpoints: with dropout each rank draws its own masks, so a resumed run needs each
    rank's stream back. A collective when ``info.enabled``.
    """
    own = {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(info.device) if info.device.type == "cuda" else None,
    }
    return all_gather_objects(own)


def restore_rng_state(states: list[dict[str, Any]] | None, info: DistInfo) -> bool:
    """Restore this rank's entry of :func:`gather_rng_states`; False when there is none for it."""
    if not states or info.rank >= len(states):
        return False
    mine = states[info.rank]
    torch.set_rng_state(mine["torch"])
    if mine.get("cuda") is not None and info.device.type == "cuda":
        torch.cuda.set_rng_state(mine["cuda"], info.device)
    return True


@contextlib.contextmanager
def main_rank_lock(location: Location | Storage, job: str) -> Iterator[None]:
    """Rank 0 holds the writer's lock of ``location`` (:mod:`data_manifests.lock`) for the block.

    The other ranks take no lock (they write nothing); when rank 0 cannot take it, every rank
    raises (a :class:`~data_manifests.FolderLockedError` with rank 0's message), so no rank waits
    for the others in a collective. Outside torchrun: this process holds the lock.
    """
    rank, world = rank_and_world()
    lock = None
    failure: tuple[str, str] | None = None
    if rank == 0:
        try:
            lock = FolderLock(location, job).acquire()
        except FolderLockedError as exc:
            if world == 1:
                raise
            failure = ("locked", str(exc))
        except (OSError, StorageError) as exc:
            if world == 1:
                raise
            failure = ("storage", str(exc))
    if world > 1:
        failure = broadcast_object(failure)
    if failure is not None:
        if lock is not None:
            lock.release()
        raise (FolderLockedError if failure[0] == "locked" else StorageError)(failure[1])
    try:
        yield
    finally:
        if lock is not None:
            lock.release()
