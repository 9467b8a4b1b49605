"""Run folders: where a trained decoder (and later MV-DeepSDF models) live on disk.

A run folder is a local folder or an ``s3://`` prefix (:mod:`data_manifests.storage`); every file
in it is written in one atomic step (local: temporary file and rename; S3: one complete upload).

A decoder run folder holds ``decoder.pt``: ``{"config": DecoderConfig.to_dict(), "state_dict": ...,
"decoder_id": str, "epoch": int, "extra": dict}``, written atomically. ``decoder_id`` names the
trained weights (architecture hash + a hash of the weights) and is stored with every latent fitted
against them, so latents and decoders cannot be mixed up silently.
"""

from __future__ import annotations

import hashlib
import io
from typing import Any

import torch

from data_manifests.storage import Location, Storage, StorageError, open_storage
from mvdeepsdf.decoder import DecoderConfig, DeepSDFDecoder

__all__ = [
    "DECODER_FILE", "RunError", "save_decoder", "load_decoder", "weights_id", "resolve_device",
    "save_torch", "load_torch",
]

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


def save_torch(run: Location | Storage, name: str, payload: Any) -> None:
    """``torch.save`` of ``payload`` into the member ``name`` of a run folder, atomically."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    store = open_storage(run)
    store.make()
    store.write_atomic(name, buf.getvalue())


def load_torch(run: Location | Storage, name: str, what: str, missing: str = "not found") -> Any:
    """The payload of the member ``name`` of a run folder (tensors on the CPU, weights only).

    Raises:
        RunError: the member is missing (the message is its location and ``missing``), unreadable
            or not a torch file (``what`` names what it should be).
    """
    store = open_storage(run)
    try:
        data = store.read_bytes(name)
    except FileNotFoundError:
        raise RunError(f"{store.member(name)}: {missing}") from None
    except (OSError, StorageError) as exc:
        raise RunError(f"{store.member(name)}: cannot read the {what}: {exc}") from exc
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, ValueError, OSError) as exc:
        raise RunError(f"{store.member(name)}: not a valid {what}: {exc}") from exc


def save_decoder(run_dir: Location | Storage, decoder: DeepSDFDecoder, epoch: int, extra: dict[str, Any] | None = None) -> str:
    """Write ``run_dir/decoder.pt`` atomically; returns the decoder id."""
    decoder_id = weights_id(decoder)
    payload = {
        "config": decoder.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in decoder.state_dict().items()},
        "decoder_id": decoder_id,
        "epoch": int(epoch),
        "extra": extra or {},
    }
    save_torch(run_dir, DECODER_FILE, payload)
    return decoder_id


def load_decoder(run_dir: Location | Storage, device: str | torch.device = "cpu") -> tuple[DeepSDFDecoder, str]:
    """The decoder of a run folder (in eval mode) and its id."""
    path = open_storage(run_dir).member(DECODER_FILE)
    payload = load_torch(run_dir, DECODER_FILE, "decoder checkpoint",
                         missing=f"no trained decoder here (expected {DECODER_FILE} written by `mvdeepsdf train-decoder`)")
    try:
        config = DecoderConfig.from_dict(payload["config"])
        decoder = DeepSDFDecoder(config)
        decoder.load_state_dict(payload["state_dict"])
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise RunError(f"{path}: not a valid decoder checkpoint: {exc}") from exc
    decoder.eval()
    return decoder.to(device), str(payload["decoder_id"])
