"""Per-instance random streams: randomness depends on (global seed, instance id, stream) only.

So output never depends on worker count, processing order or which other instances are rendered.
"""

from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["instance_rng"]


def instance_rng(seed: int, instance_id: str, stream: str) -> np.random.Generator:
    """A generator for one named stream (``"poses"``, ``"noise"``, ...) of one instance."""
    digest = hashlib.sha256(f"{int(seed)}\x00{instance_id}\x00{stream}".encode()).digest()
    words = np.frombuffer(digest, dtype="<u4").astype(np.uint64)
    return np.random.default_rng(np.random.SeedSequence(words.tolist()))
