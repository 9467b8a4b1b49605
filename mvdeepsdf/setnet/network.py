"""The MV-DeepSDF set network (docs/method.md section 5) and the paper's ablation variants.

Per sweep (element): the shared PCN encoder turns its FPS points into a global feature in [-1, 1]
(tanh), which is merged with that sweep's DeepSDF latent. Over the set: a symmetric pooling over
the vehicle's sweeps and one linear map to the predicted latent. Ragged sets are padded tensors
plus lengths; padded sweeps never reach the pooling, so the prediction depends only on the valid
sweeps and not on their order.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from mvdeepsdf.setnet.variants import HEAD_INITS, MV_VARIANTS

__all__ = ["MVNetConfig", "MV_VARIANTS", "HEAD_INITS", "PCNEncoder", "MVDeepSDF"]




@dataclass(frozen=True)
class MVNetConfig:
    """Architecture of the set network."""

    latent_size: int = 256
    """Size of the DeepSDF latents (input per sweep and output)."""
    feature_size: int = 1024
    """PCN global feature size (the paper: 1024)."""
    first_width: int = 256
    """PCN first-stage feature size (the paper: 128 -> 256)."""
    variant: str = "full"
    """One of :data:`MV_VARIANTS`."""
    head_init: str = "default"
    """``default``: PyTorch's initialisation of the final linear map (the paper's); ``mean_latent``:
    the map starts as the identity on the latent part of the element and zero on the PCN feature,
    so the untrained ``full`` model predicts the mean of the per-sweep latents (the non-learning
    baseline) and training learns a correction (``max_pool``: the element-wise maximum; not for
    ``encoder_only`` / ``multiplicative``, which carry no latent to pass through)."""

    def __post_init__(self) -> None:
        if self.variant not in MV_VARIANTS:
            raise ValueError(f"unknown MV-DeepSDF variant {self.variant!r}; choose from {MV_VARIANTS}")
        if self.head_init not in HEAD_INITS:
            raise ValueError(f"unknown head_init {self.head_init!r}; choose from {HEAD_INITS}")
        if self.head_init == "mean_latent" and self.variant not in ("full", "max_pool"):
            raise ValueError(f"head_init 'mean_latent' needs the latent in the element (full, max_pool), not {self.variant!r}")
        if min(self.latent_size, self.feature_size, self.first_width) < 1:
            raise ValueError(f"sizes must be positive: {self}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class PCNEncoder(nn.Module):
    """PCN encoder: points (B, P, 3) -> global feature (B, feature_size) in [-1, 1] (tanh).

    Two shared point-wise MLP stages (1x1 convolutions, no batch norm) with a max-pool after
    each; the first stage's global feature is concatenated back to every point feature.
    """

    def __init__(self, first_width: int = 256, feature_size: int = 1024) -> None:
        super().__init__()
        half = max(first_width // 2, 1)
        self.first = nn.Sequential(nn.Conv1d(3, half, 1), nn.ReLU(), nn.Conv1d(half, first_width, 1))
        second = max(feature_size // 2, 1)
        self.second = nn.Sequential(nn.Conv1d(2 * first_width, second, 1), nn.ReLU(), nn.Conv1d(second, feature_size, 1))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.transpose(1, 2)  # (B, 3, P)
        f = self.first(x)  # (B, C1, P)
        g = f.max(dim=2, keepdim=True).values.expand_as(f)
        h = self.second(torch.cat([f, g], dim=1))  # (B, C2, P)
        return torch.tanh(h.max(dim=2).values)


class MVDeepSDF(nn.Module):
    """Sweeps of vehicles -> one predicted latent per vehicle."""

    def __init__(self, config: MVNetConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = PCNEncoder(c.first_width, c.feature_size)
        if c.variant in ("full", "max_pool"):
            element = c.feature_size + c.latent_size
        elif c.variant == "encoder_only":
            element = c.feature_size
        else:  # multiplicative
            self.to_latent = nn.Linear(c.feature_size, c.latent_size)
            element = c.latent_size
        self.head = nn.Linear(element, c.latent_size)
        if c.head_init == "mean_latent":  # element = [feature (F), latent (D)]: pass the pooled latent through
            with torch.no_grad():
                self.head.weight.zero_()
                self.head.weight[:, c.feature_size :].copy_(torch.eye(c.latent_size))
                self.head.bias.zero_()

    def element_features(self, points: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """points (M, P, 3) and latents (M, D) of M sweeps -> (M, E) element representations."""
        feat = self.encoder(points)
        v = self.config.variant
        if v in ("full", "max_pool"):
            return torch.cat([feat, latents], dim=-1)
        if v == "encoder_only":
            return feat
        return torch.tanh(self.to_latent(feat)) * latents

    def forward(self, points: torch.Tensor, latents: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """points (B, S, P, 3), latents (B, S, D), lengths (B,) valid sweeps -> (B, D) latents.

        Sweeps at index >= lengths[b] are padding and are ignored.
        """
        b, s, p, _ = points.shape
        if latents.shape[:2] != (b, s):
            raise ValueError(f"latents {tuple(latents.shape)} do not match points {tuple(points.shape)}")
        if latents.shape[2] != self.config.latent_size:
            raise ValueError(f"latent size {latents.shape[2]} != model latent size {self.config.latent_size}")
        lengths = lengths.to(points.device)
        if (lengths < 1).any() or (lengths > s).any():
            raise ValueError(f"lengths must lie in 1..{s}, got {lengths.tolist()}")
        mask = torch.arange(s, device=points.device)[None, :] < lengths[:, None]  # (B, S)
        # Encode only the valid sweeps (padding costs nothing and cannot leak into the result).
        elements = self.element_features(points[mask], latents[mask])  # (M, E)
        full = elements.new_zeros(b, s, elements.shape[-1])
        full[mask] = elements
        if self.config.variant == "max_pool":
            pooled = full.masked_fill(~mask[..., None], float("-inf")).max(dim=1).values
        else:
            pooled = full.sum(dim=1) / lengths[:, None].to(full.dtype)
        return self.head(pooled)
