"""Run folders: where a trained decoder (and later MV-DeepSDF models) live on disk.

A decoder run folder holds ``decoder.pt``: ``{"config": DecoderConfig.to_dict(), "state_dict": ...,
"decoder_id": str, "epoch": int, "extra": dict}``, written atomically. ``decoder_id`` names the
trained weights (architecture hash + a hash of the weights) and is stored with every latent fitted
against them, so latents and decoders cannot be mixed up silently.
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import Any

import torch

from mvdeepsdf.decoder import DecoderConfig, DeepSDFDecoder

__all__ = ["DECODER_FILE", "RunError", "save_decoder", "load_decoder", "weights_id", "resolve_device"]

DECODER_FILE = "decoder.pt"


class RunError(ValueError):
    """A run folder is missing, incomplete or inconsistent; the message names the file."""


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> cuda when available, else cpu; ``cuda`` without a GPU is an error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for but no CUDA device is available")
    return torch.device(device)


def weights_id(decoder: DeepSDFDecoder) -> str:
    """``<architecture hash>-<weights hash>`` (16 + 12 hex digits)."""
    h = hashlib.sha256()
    for name, tensor in sorted(decoder.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return f"{decoder.config.config_hash()}-{h.hexdigest()[:12]}"


def save_decoder(run_dir: str | Path, decoder: DeepSDFDecoder, epoch: int, extra: dict[str, Any] | None = None) -> str:
    """Write ``run_dir/decoder.pt`` atomically; returns the decoder id."""
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    decoder_id = weights_id(decoder)
    payload = {
        "config": decoder.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in decoder.state_dict().items()},
        "decoder_id": decoder_id,
        "epoch": int(epoch),
        "extra": extra or {},
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    tmp = run / f".{DECODER_FILE}.tmp"
    with open(tmp, "wb") as f:
        f.write(buf.getvalue())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, run / DECODER_FILE)
    return decoder_id


def load_decoder(run_dir: str | Path, device: str | torch.device = "cpu") -> tuple[DeepSDFDecoder, str]:
    """The decoder of a run folder (in eval mode) and its id."""
    path = Path(run_dir) / DECODER_FILE
    if not path.is_file():
        raise RunError(f"{path}: no trained decoder here (expected {DECODER_FILE} written by `mvdeepsdf train-decoder`)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        config = DecoderConfig.from_dict(payload["config"])
        decoder = DeepSDFDecoder(config)
        decoder.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError, ValueError, EOFError) as exc:
        raise RunError(f"{path}: not a valid decoder checkpoint: {exc}") from exc
    decoder.eval()
    return decoder.to(device), str(payload["decoder_id"])
