"""Pieces shared by the sweep and SDF row checks: row labels, the per-instance accumulator, provenance, bounds."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..arrow_arrays import to_numpy
from ..manifest import STATUS_COMPLETE, Manifest
from ..shards import ShardInfo
from .arrays import _floats, _one_array, _segment_sum, _vec3
from .report import _Collector

@dataclass
class _InstanceAcc:
    """What is kept about one instance across shards."""

    sweeps: list[np.ndarray] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    rows: int = 0
    """Rows seen (SDF sets: must be 1)."""
    az_min: float = np.inf
    az_max: float = -np.inf


_Sources = dict[str, dict[str, Any]]
"""The manifest's source record of each instance id."""
_Accs = dict[str, _InstanceAcc]
"""What is kept about each instance id across shards."""


@dataclass
class _Shard:
    """One shard under row checks, with what the row checks of its data set share."""

    pf: pq.ParquetFile
    info: ShardInfo
    good: set[str]
    """Columns whose type matched the schema: the only ones read."""
    manifest: Manifest
    sources: _Sources
    acc: _Accs
    stats: dict[str, int]
    c: _Collector

    @property
    def rel(self) -> str:
        return self.info.path

    @property
    def n(self) -> int:
        return self.pf.metadata.num_rows

    def read(self, name: str) -> pa.Array:
        return _one_array(self.pf.read(columns=[name]).column(0))


def _listed_instances(acc: _Accs, sources: _Sources, failed: set[str], c: _Collector) -> Iterator[tuple[str, _InstanceAcc]]:
    """Each instance with rows, after its unknown-instance and failed-instance findings."""
    for iid, a in acc.items():
        if iid not in sources:
            c.error("rows.unknown_instance", None, f"instance {iid!r} has rows but is not listed in sources")
        if iid in failed:
            c.warning("rows.failed_instance", None, f"instance {iid!r} is listed in failures but has rows")
        yield iid, a


def _expected_instances(manifest: Manifest, sources: _Sources, acc: _Accs) -> list[str]:
    """The instances that must have rows: a complete run promises every source, an interrupted one only those it wrote."""
    return list(sources) if manifest.status == STATUS_COMPLETE else [i for i in sources if i in acc]


def _report_nonfinite_vec3(name: str, values: pa.Array, offsets: np.ndarray, ctx: _RowCtx, c: _Collector) -> np.ndarray:
    """One ``rows.finite`` error per row of list column ``name`` with non-finite coordinates; the ``(total, 3)`` float32 coordinates."""
    coords = _vec3(values, np.float32)  # kept float32 to bound memory
    bad = _segment_sum((~np.isfinite(coords)).sum(axis=1), offsets)
    for i in np.flatnonzero(bad):
        c.error("rows.finite", ctx.rel, f"{ctx.label(i)}: {name} has {int(bad[i])} non-finite value(s)")
    return coords


class _RowCtx:
    """Row labels of one shard, for issue details."""

    def __init__(self, rel: str, inst: np.ndarray | None, sweep: np.ndarray | None, n: int) -> None:
        self.rel = rel
        self.inst = inst
        self.sweep = sweep
        self.n = n

    def label(self, i: int) -> str:
        parts = []
        if self.inst is not None:
            parts.append(f"instance {self.inst[i]!r}")
        if self.sweep is not None:
            parts.append(f"sweep {int(self.sweep[i])}")
        return " ".join(parts) if parts else f"row {i}"


def _check_provenance(
    read: Any, good: set[str], rel: str, iid: str, idx: np.ndarray, src: dict[str, Any], prov: dict[str, np.ndarray], c: _Collector
) -> None:
    """Rows ``idx`` of instance ``iid``: split / source / mesh / scale columns against its source record."""
    c.ran("rows.provenance")
    for name, values in prov.items():
        if name not in src:
            continue
        want = src[name]
        got = values[idx]
        if name == "metres_per_unit":
            ok = np.isclose(got, float(want), rtol=1e-6, atol=0.0)
            if not ok.all():
                c.error("rows.provenance", rel, f"instance {iid!r}: metres_per_unit {got[~ok][0]:.7g} != source {want}")
        else:
            mism = [v for v in dict.fromkeys(got.tolist()) if v != want]
            if mism:
                c.error("rows.provenance", rel, f"instance {iid!r}: {name} {mism[0]!r} != source {want!r}")


def _provenance_columns(read: Any, good: set[str]) -> dict[str, np.ndarray]:
    prov: dict[str, np.ndarray] = {}
    for name in ("split", "source", "mesh_sha256", "metres_per_unit"):
        if name in good:
            arr = read(name)
            prov[name] = (
                _floats(arr) if name == "metres_per_unit" else np.asarray(to_numpy(arr), dtype=object)
            )
    return prov


def _report_outside(
    check: str, noun: str, coords: np.ndarray, offsets: np.ndarray, outside: np.ndarray, b: float, ctx: _RowCtx, c: _Collector
) -> None:
    """One ``check`` error per row with ``outside`` entries: how many, and the worst coordinate.

    ``coords`` is ``(total, 3)``, ``offsets`` the ``(n+1,)`` row segments, ``outside`` the per-entry flags
    and ``b`` the bound (``[-b, b]^3``); ``noun`` names an entry in the detail (``"point"``, ``"sample"``).
    """
    n_out = _segment_sum(outside, offsets)
    for i in np.flatnonzero(n_out):
        seg = coords[offsets[i] : offsets[i + 1]]
        seg_abs = np.where(np.isfinite(seg), np.abs(seg), 0.0)
        j, axis = np.unravel_index(int(np.argmax(seg_abs)), seg_abs.shape)
        c.error(
            check,
            ctx.rel,
            f"{ctx.label(i)}: {int(n_out[i])} {noun}(s) outside [-{b:g}, {b:g}]^3; "
            f"worst {'xyz'[axis]}={seg[j, axis]:.6g} ({noun} {int(j)})",
        )
