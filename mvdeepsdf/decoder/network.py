"""The DeepSDF decoder f(z, x) (docs/method.md section 4) and its named presets.

Input: a latent code z (D,) concatenated with a query point x (3,) in the canonical frame; fully
connected layers with ReLU, weight normalisation and dropout; the input is concatenated again
before the layer(s) in ``skip_in``; a last linear layer to 1 and tanh. Output: the (clamped-range)
signed distance, negative inside.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import torch
from torch import nn

from data_manifests.config_fields import config_from_dict, config_to_dict

__all__ = ["DecoderConfig", "DECODER_PRESETS", "DeepSDFDecoder", "decoder_preset"]


@dataclass(frozen=True)
class DecoderConfig:
    """Architecture of a DeepSDF decoder."""

    latent_size: int = 256
    """Length D of each latent code."""
    width: int = 512
    """Units of every hidden layer."""
    depth: int = 8
    """Number of hidden layers."""
    skip_in: tuple[int, ...] = (4,)
    """Hidden layers (0-based) whose input is concatenated with [z, x] again."""
    dropout: float = 0.2
    """Dropout probability after every hidden layer (0 disables)."""
    weight_norm: bool = True
    """Weight-normalise every hidden linear layer."""

    def __post_init__(self) -> None:
        if self.latent_size < 1 or self.width < 1 or self.depth < 1:
            raise ValueError(f"latent_size, width and depth must be >= 1: {self}")
        if any(not 0 < k < self.depth for k in self.skip_in):
            raise ValueError(f"skip_in layers must lie in 1..{self.depth - 1}, got {self.skip_in}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict:
        return config_to_dict(self, tuple_fields=("skip_in",))

    @classmethod
    def from_dict(cls, d: dict) -> "DecoderConfig":
        return config_from_dict(cls, d, "decoder config", tuple_fields=("skip_in",))

    def config_hash(self) -> str:
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


DECODER_PRESETS: dict[str, DecoderConfig] = {
    # The reference architecture (DeepSDF / MV-DeepSDF): 8 x 512, 256-d codes.
    "paper": DecoderConfig(latent_size=256, width=512, depth=8, skip_in=(4,), dropout=0.2),
    # CPU preset: 6 x 128, about 1/22 of the paper's FLOPs per sample. Chosen with
    # benchmarks/bench_decoder.py: for an equal training time on 2 CPU cores it fits 8 and 24
    # procedural cars best of the sizes tried (docs/decoder.md, "Choosing the cpu preset").
    "cpu": DecoderConfig(latent_size=64, width=128, depth=6, skip_in=(3,), dropout=0.0),
    # Tiny, for tests.
    "tiny": DecoderConfig(latent_size=16, width=64, depth=4, skip_in=(2,), dropout=0.0),
}


def decoder_preset(name: str) -> DecoderConfig:
    try:
        return DECODER_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown decoder preset {name!r}; presets: {', '.join(DECODER_PRESETS)}") from None


class DeepSDFDecoder(nn.Module):
    """f(z, x) -> sdf."""

    def __init__(self, config: DecoderConfig) -> None:
        super().__init__()
        self.config = config
        d_in = config.latent_size + 3
        layers = []
        for i in range(config.depth):
            # A skip layer's input is the previous output (width - d_in) plus [z, x] (d_in): width.
            fan_in = d_in if i == 0 else config.width
            fan_out = config.width - d_in if (i + 1) in config.skip_in else config.width
            if fan_out < 1:
                raise ValueError(f"width {config.width} too small for a skip with input size {d_in}")
            lin = nn.Linear(fan_in, fan_out)
            layers.append(nn.utils.parametrizations.weight_norm(lin) if config.weight_norm else lin)
        self.layers = nn.ModuleList(layers)
        self.out = nn.Linear(config.width, 1)
        self.dropout = nn.Dropout(config.dropout) if config.dropout > 0 else nn.Identity()

    def forward(self, latent: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """latent (N, D) and xyz (N, 3) -> sdf (N,)."""
        inp = torch.cat([latent, xyz], dim=-1)
        h = inp
        for i, layer in enumerate(self.layers):
            if i in self.config.skip_in:
                h = torch.cat([h, inp], dim=-1)
            h = self.dropout(torch.relu(layer(h)))
        return torch.tanh(self.out(h)).squeeze(-1)


def decoder_arrays(decoder: DeepSDFDecoder) -> dict:
    """A decoder's ``state_dict`` as numpy arrays (what worker processes receive to rebuild it)."""
    return {k: v.detach().cpu().numpy().copy() for k, v in decoder.state_dict().items()}


_PROCESS_DECODERS: dict[str, DeepSDFDecoder] = {}
"""The decoder this process rebuilt last, by id (a worker process serves many tasks of one decoder)."""


def process_decoder(decoder_id: str, config: dict, state: dict) -> DeepSDFDecoder:
    """The decoder ``decoder_id`` (from :meth:`DecoderConfig.to_dict` ``config`` and :func:`decoder_arrays`
    ``state``) on the CPU in eval mode, rebuilt once per process."""
    import numpy as np

    if decoder_id not in _PROCESS_DECODERS:
        _PROCESS_DECODERS.clear()
        decoder = DeepSDFDecoder(DecoderConfig.from_dict(config))
        decoder.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in state.items()})
        _PROCESS_DECODERS[decoder_id] = decoder.eval()
    return _PROCESS_DECODERS[decoder_id]
