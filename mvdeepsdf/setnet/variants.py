"""The names of MV-DeepSDF's model variants and head initialisations, without torch (configs validate against them)."""

from __future__ import annotations

__all__ = ["MV_VARIANTS", "HEAD_INITS"]

MV_VARIANTS = ("full", "encoder_only", "multiplicative", "max_pool")
"""``full``: concatenate [PCN feature, latent], average, linear map (the paper's model);
``encoder_only``: PCN feature only, average, linear map; ``multiplicative``: the PCN feature mapped
to the latent size and multiplied with the latent, average, map; ``max_pool``: as full with max
pooling over the sweeps."""


HEAD_INITS = ("default", "mean_latent")
"""Initialisations of the final linear map (see :attr:`MVNetConfig.head_init`)."""
