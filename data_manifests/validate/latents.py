"""Latent code rows (written by train-decoder and fit-latents): finite codes, known kinds, no duplicates."""

from __future__ import annotations

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..arrow_arrays import to_numpy
from ..schemas import LATENT_KINDS
from ..shards import ShardInfo
from .arrays import _one_array
from .files import _check_keys
from .report import _Collector
LATENTS_KIND = "latents"
"""Manifest kind of latents folders (rows checked by :func:`_check_latent_rows`)."""


def _check_latent_rows(
    pf: pq.ParquetFile, info: ShardInfo, good: set[str], seen: set[tuple[str, int]], decoder_ids: set[str],
    stats: dict[str, int], c: _Collector,
) -> None:
    """Latent rows: finite codes, known kinds, no duplicate (instance_id, sweep_index)."""
    rel = info.path
    needed = {"instance_id", "sweep_index", "kind", "latent", "decoder_id"}
    if not needed <= good:
        return
    table = pf.read(columns=sorted(needed))
    stats["rows"] += table.num_rows
    ids = table.column("instance_id").to_pylist()
    _check_keys(_one_array(table.column("instance_id")), info, c)
    sweeps = [-1 if v is None else int(v) for v in table.column("sweep_index").to_pylist()]
    c.ran("rows.duplicate")
    for iid, si in zip(ids, sweeps):
        if (iid, si) in seen:
            c.error("rows.duplicate", rel, f"instance {iid!r} sweep {None if si < 0 else si}: latent listed twice")
        seen.add((iid, si))
    c.ran("rows.latent_kind")
    for iid, k in zip(ids, table.column("kind").to_pylist()):
        if k not in LATENT_KINDS:
            c.error("rows.latent_kind", rel, f"instance {iid!r}: kind {k!r} is not one of {LATENT_KINDS}")
    c.ran("rows.finite")
    col = _one_array(table.column("latent"))
    dim = col.type.list_size
    values = np.asarray(to_numpy(pc.list_flatten(col)), dtype=np.float64).reshape(-1, dim)
    bad = ~np.isfinite(values).all(axis=1)
    for r in np.flatnonzero(bad):
        c.error("rows.finite", rel, f"instance {ids[r]!r} sweep {None if sweeps[r] < 0 else sweeps[r]}: latent has non-finite values")
    decoder_ids.update(table.column("decoder_id").to_pylist())
