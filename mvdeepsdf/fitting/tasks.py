"""Latent fitting as executor tasks: one batch of latents per task, anywhere.

The ``fit-latents`` job cuts its latents into batches of ``batch`` consecutive latents (the same
batches whichever executor runs them) and fits each batch with :func:`fit_problems`: in this
process (the ``local`` executor), or as a Ray task (:func:`fit_batch_task`) that receives a
:class:`FitContext` -- the decoder's weights, the protocol, the sample config, the training
latents -- once through the object store. A task builds the fitting samples of its latents from
the raw points itself (so that work is spread too) and fits them on one CPU thread.

A latent's fit depends on its points, its seeds, the decoder and its batch mates' count only to
float rounding (see :mod:`mvdeepsdf.fitting.optimize`); with the same batches and the same torch
thread count (``--threads 1`` locally, one per Ray task) the latents are the same bits.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mvdeepsdf.decoder.network import DecoderConfig, DeepSDFDecoder
from mvdeepsdf.fitting.optimize import LatentFit, fit_latents
from mvdeepsdf.fitting.protocols import FitProtocol
from mvdeepsdf.fitting.samples import SampleConfig, make_fit_samples

__all__ = ["LatentProblem", "FitContext", "fit_problems", "fit_batch_task"]

TASK_THREADS = 1
"""torch threads of one fit task (a Ray task holds one CPU; a local worker process is one of ``workers``)."""



@dataclass(frozen=True)
class LatentProblem:
    """One latent to fit: a cloud and its seeds."""

    instance_id: str
    """Vehicle key."""
    sweep_index: int | None
    """The sweep (None for a stacked latent of the whole vehicle)."""
    points: np.ndarray
    """(N, 3) float32 returns, canonical frame."""
    origins: np.ndarray
    """(3,) sensor origin, or (N, 3) one per return (stacked sweeps)."""
    sample_seed: int
    """Seed of the fitting samples."""
    optim_seed: int
    """Seed of the optimisation."""


@dataclass(frozen=True)
class FitContext:
    """What every fit task needs besides its problems (sent once per job)."""

    decoder_config: dict
    """:meth:`DecoderConfig.to_dict` of the decoder."""
    decoder_state: dict[str, np.ndarray]
    """Its ``state_dict`` as numpy arrays."""
    decoder_id: str
    """Its id (the key of the per-process decoder cache)."""
    protocol: FitProtocol
    """The optimisation protocol."""
    samples: SampleConfig
    """How fitting samples are built from a cloud."""
    train_latents: np.ndarray | None
    """(K, D) training codes for the ``mean`` / ``candidates`` inits, or None."""

    @classmethod
    def of(cls, decoder: DeepSDFDecoder, decoder_id: str, protocol: FitProtocol, samples: SampleConfig,
           train_latents: np.ndarray | None) -> FitContext:
        from mvdeepsdf.decoder.network import decoder_arrays

        return cls(decoder.config.to_dict(), decoder_arrays(decoder), decoder_id, protocol, samples, train_latents)

    def decoder(self) -> DeepSDFDecoder:
        """The decoder on the CPU in eval mode, rebuilt once per process."""
        from mvdeepsdf.decoder.network import process_decoder

        return process_decoder(self.decoder_id, self.decoder_config, self.decoder_state)


def fit_problems(
    decoder: DeepSDFDecoder,
    problems: Sequence[LatentProblem],
    samples: SampleConfig,
    protocol: FitProtocol,
    *,
    train_latents: np.ndarray | None = None,
    device: torch.device | str | None = None,
    on_done: Callable[[int, LatentFit], None] | None = None,
) -> list[LatentFit]:
    """Build the fitting samples of every problem and fit them as one batch (:func:`fit_latents`)."""
    pools = [make_fit_samples(p.points, p.origins, samples, p.sample_seed) for p in problems]
    return fit_latents(
        decoder, pools, [p.optim_seed for p in problems], protocol,
        train_latents=train_latents, device=device, on_done=on_done,
    )


def fit_batch_task(context: FitContext, problems: Sequence[LatentProblem]) -> list[LatentFit]:
    """An executor task: fit one batch on the CPU with :data:`TASK_THREADS` torch threads (the process's
    own setting is put back afterwards: a local executor runs a job of one batch in the calling process)."""
    before = torch.get_num_threads()
    torch.set_num_threads(TASK_THREADS)
    try:
        return fit_problems(
            context.decoder(), problems, context.samples, context.protocol,
            train_latents=context.train_latents, device="cpu",
        )
    finally:
        torch.set_num_threads(before)
