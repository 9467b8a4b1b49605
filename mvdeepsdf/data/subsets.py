"""Subsets of a sweep folder and of its latents: fewer sweeps per vehicle, fewer points per sweep.

The paper's two studies (docs/method.md section 6) score the methods with the first 3 / 6 / 9 sweeps
of each vehicle and with 256 / 128 points per sweep. Both are inputs, not models: this module
writes them as ordinary folders, so reconstruction, evaluation and validation run on them
unchanged.

- :func:`subset_sweeps` copies a sweep folder keeping only the sweeps with ``sweep_index <
  max_sweeps`` of the vehicles of one split, optionally reducing every sweep to ``points``
  points by farthest point sampling (every per-point column is reduced alike; a sweep with fewer
  points is kept whole, never padded). Rows keep the source shard's schema.
- :func:`choose_sweeps` picks ``k`` sweeps of each vehicle of a long real track by a documented,
  deterministic rule (``spread`` or ``densest``); ``subset_sweeps(keep=...)`` writes them.
- :func:`subset_latents` copies a latents folder keeping the per-sweep codes of the sweeps a
  subset kept, so codes fitted once on all sweeps serve every sweep-count subset.

Both write shards atomically and the manifest last (status ``complete``), recording the source's
config hash in the new config.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from data_manifests import SWEEPS, Dataset, DatasetError, Manifest, ShardKind, ShardWriter, open_dataset
from data_manifests.manifest import MANIFEST_NAME, STATUS_COMPLETE
from mvdeepsdf import __version__
from mvdeepsdf.data.sweeps import SweepDataError
from mvdeepsdf.ops.fps import farthest_point_indices

__all__ = ["SubsetSummary", "SWEEP_RULES", "choose_sweeps", "sweep_counts", "subset_sweeps", "subset_latents", "POINT_COLUMNS"]

log = logging.getLogger(__name__)

POINT_COLUMNS = ("points", "ring", "column", "return_range", "incidence_deg", "intensity")
"""Per-point list columns of a sweep row (all of length ``num_points``)."""


@dataclass(frozen=True)
class SubsetSummary:
    """What a subset kept."""

    out: Path
    """The folder written."""
    vehicles: int
    """Vehicles with at least one kept sweep."""
    sweeps: int
    """Sweep rows kept."""
    points: int
    """Points kept over all sweeps."""
    keys: frozenset[tuple[str, int]]
    """``(instance_id, sweep_index)`` of every kept sweep."""


SWEEP_RULES = ("spread", "densest")
"""Rules of :func:`choose_sweeps`."""


def choose_sweeps(counts: Mapping[str, Sequence[tuple[int, int]]], k: int, rule: str = "spread") -> dict[str, list[int]]:
    """The sweeps (``sweep_index``, ascending) each vehicle keeps: at most ``k`` of its sweeps.

    Args:
        counts: instance id -> ``(sweep_index, num_points)`` of each of its sweeps (any order).
        k: sweeps to keep per vehicle (>= 1); a vehicle with at most ``k`` sweeps keeps all of them.
        rule: ``spread``: the sweeps at ``round(linspace(0, S - 1, k))`` of the vehicle's S sweeps in
            ``sweep_index`` (track) order, first and last included: views spread over the whole
            pass, as the synthetic protocol's poses spread around the car. ``densest``: the ``k``
            sweeps with the most points (ties: the lower index): the closest, best-covered views,
            often neighbouring frames.
    """
    if k < 1:
        raise ValueError(f"sweeps to keep must be >= 1, got {k}")
    if rule not in SWEEP_RULES:
        raise ValueError(f"unknown sweep rule {rule!r}; rules: {', '.join(SWEEP_RULES)}")
    chosen: dict[str, list[int]] = {}
    for iid, sweeps in counts.items():
        ordered = sorted((int(i), int(n)) for i, n in sweeps)
        if len(ordered) <= k:
            chosen[iid] = [i for i, _ in ordered]
        elif rule == "spread":
            positions = np.round(np.linspace(0, len(ordered) - 1, k)).astype(int)
            chosen[iid] = [ordered[p][0] for p in positions]
        else:
            densest = sorted(ordered, key=lambda s: (-s[1], s[0]))[:k]
            chosen[iid] = sorted(i for i, _ in densest)
    return chosen


def sweep_counts(folder: str | Path) -> dict[str, list[tuple[int, int]]]:
    """instance id -> ``(sweep_index, num_points)`` of every sweep of a sweep folder (verified as read)."""
    data = _source(Path(folder), SWEEPS.name)
    out: dict[str, list[tuple[int, int]]] = {}
    try:
        for _, table in data.iter_tables(columns=["instance_id", "sweep_index", "num_points"]):
            for iid, i, n in zip(*(table.column(c).to_pylist() for c in ("instance_id", "sweep_index", "num_points"))):
                out.setdefault(iid, []).append((int(i), int(n)))
    except DatasetError as exc:
        raise SweepDataError.wrap(exc) from None
    return out


def _source(folder: Path, kind: str) -> Dataset:
    try:
        return open_dataset(folder, kind)
    except DatasetError as exc:
        raise SweepDataError.wrap(exc) from None


def _tables(source: Dataset):
    """``(shard, table)`` of every shard of ``source``, each checked before its rows are used."""
    try:
        yield from source.iter_tables()
    except DatasetError as exc:
        raise SweepDataError.wrap(exc) from None


def _reduce_points(table: pa.Table, points: int) -> pa.Table:
    """Rows with every per-point column reduced to the FPS choice of ``points`` points."""
    columns = {name: table.column(name).to_pylist() for name in POINT_COLUMNS if name in table.column_names}
    counts = table.column("num_points").to_pylist()
    for row, n in enumerate(counts):
        if n <= points:
            continue
        xyz = np.asarray(columns["points"][row], dtype=np.float32).reshape(-1, 3)
        keep = np.sort(farthest_point_indices(xyz, points))  # original order: ring/column stay readable
        for name, values in columns.items():
            values[row] = [values[row][i] for i in keep]
        counts[row] = points
    out = table
    for name, values in columns.items():
        i = out.schema.get_field_index(name)
        out = out.set_column(i, out.schema.field(i), pa.array(values, out.schema.field(i).type))
    i = out.schema.get_field_index("num_points")
    return out.set_column(i, out.schema.field(i), pa.array(counts, pa.int32()))


def _renumber(table: pa.Table, keep: Mapping[str, Collection[int]]) -> pa.Table:
    """Rows with each vehicle's kept sweeps numbered 0, 1, ... in their ``sweep_index`` order (the data
    contract wants consecutive sweep indices; a real row's ``frame_id`` still names its scan)."""
    rank = {iid: {int(i): r for r, i in enumerate(sorted(int(i) for i in v))} for iid, v in keep.items()}
    pairs = zip(table.column("instance_id").to_pylist(), table.column("sweep_index").to_pylist())
    index = pa.array([rank[iid][int(i)] for iid, i in pairs], table.schema.field("sweep_index").type)
    i = table.schema.get_field_index("sweep_index")
    return table.set_column(i, table.schema.field(i), index)


def subset_sweeps(
    src: str | Path,
    dst: str | Path,
    *,
    max_sweeps: int | None = None,
    points: int | None = None,
    split: str | None = None,
    keep: Mapping[str, Collection[int]] | None = None,
) -> SubsetSummary:
    """Write the subset of sweep folder ``src`` into ``dst`` (see the module docstring).

    Args:
        max_sweeps: keep sweeps ``0 .. max_sweeps - 1`` of each vehicle (None: all).
        points: reduce sweeps with more points to this many by FPS (None: keep every point).
        split: keep only vehicles of this split (None: all).
        keep: instance id -> the ``sweep_index`` values to keep (e.g. from :func:`choose_sweeps`);
            vehicles not in it are dropped; the kept sweeps are numbered 0, 1, ... in their order
            (the manifest's config records the source indices under ``keep``; None: no such filter).

    Raises:
        SweepDataError: ``src`` is not a complete sweep folder, or nothing is left.
        ValueError: ``max_sweeps`` or ``points`` below 1.
    """
    if max_sweeps is not None and max_sweeps < 1 or points is not None and points < 1:
        raise ValueError(f"max_sweeps and points must be >= 1, got {max_sweeps}, {points}")
    src, dst = Path(src), Path(dst)
    data = _source(src, SWEEPS.name)
    source = data.manifest
    manifest = Manifest(
        kind=source.kind, schema_version=source.schema_version, created_by=f"mvdeepsdf {__version__} subset",
        config={"subset_of": source.config_hash, "max_sweeps": max_sweeps, "points": points, "split": split,
                **({} if keep is None else {"keep": {iid: sorted(int(i) for i in v) for iid, v in sorted(keep.items())}}),
                "source": source.config},
        expectations=dict(source.expectations),
    )
    if max_sweeps is not None and "sweeps_per_instance" in manifest.expectations:
        manifest.expectations["sweeps_per_instance"] = min(int(manifest.expectations["sweeps_per_instance"]), max_sweeps)
    if keep is not None:  # the count now differs between vehicles
        manifest.expectations.pop("sweeps_per_instance", None)
    dst.mkdir(parents=True, exist_ok=True)
    (dst / MANIFEST_NAME).unlink(missing_ok=True)  # the manifest is written last
    for old in dst.glob("*.parquet"):
        old.unlink()

    wanted = None if keep is None else {(iid, int(i)) for iid, v in keep.items() for i in v}
    keys: set[tuple[str, int]] = set()
    total_points = 0
    kind: ShardKind | None = None
    writer: ShardWriter | None = None
    try:
        for _, table in _tables(data):
            if kind is None:  # the source's own schema, so a newer or older schema version passes through
                kind = ShardKind(name=SWEEPS.name, schema=table.schema.remove_metadata(), version=source.schema_version)
                writer = ShardWriter(dst, kind, on_close=manifest.shards.append)
            mask = np.ones(table.num_rows, dtype=bool)
            if split is not None:
                mask &= np.asarray(table.column("split").to_pylist()) == split
            if max_sweeps is not None:
                mask &= table.column("sweep_index").to_numpy() < max_sweeps
            if keep is not None:
                pairs = zip(table.column("instance_id").to_pylist(), table.column("sweep_index").to_pylist())
                mask &= np.array([(iid, int(i)) in wanted for iid, i in pairs], dtype=bool)
            table = table.filter(pa.array(mask))
            if keep is not None and table.num_rows:
                table = _renumber(table, keep)
            if points is not None and table.num_rows:
                table = _reduce_points(table, points)
            for iid in dict.fromkeys(table.column("instance_id").to_pylist()):  # one vehicle per write
                rows = table.filter(pc.equal(table.column("instance_id"), iid))
                writer.write(rows)
                keys.update((iid, int(s)) for s in rows.column("sweep_index").to_pylist())
                total_points += int(pc.sum(rows.column("num_points")).as_py() or 0)
        if writer is not None:
            writer.close()
    except BaseException:
        if writer is not None:
            writer.discard()
        raise
    vehicles = sorted({k for k, _ in keys})
    if not vehicles:
        raise SweepDataError(f"{src}: no sweeps left after the subset (split {split!r}, max_sweeps {max_sweeps})")
    manifest.sources = [s for s in source.sources if s.get("instance_id") in set(vehicles)]
    manifest.status = STATUS_COMPLETE
    manifest.totals = {"instances": len(vehicles), "sweeps": len(keys), "points": total_points, "failures": 0}
    manifest.write(dst)
    log.info("subset of %s: %d vehicles, %d sweeps, %d points -> %s", src, len(vehicles), len(keys), total_points, dst)
    return SubsetSummary(out=dst, vehicles=len(vehicles), sweeps=len(keys), points=total_points, keys=frozenset(keys))


def subset_latents(src: str | Path, dst: str | Path, keep: set[tuple[str, int]] | frozenset[tuple[str, int]]) -> int:
    """Copy the per-sweep codes of latents folder ``src`` whose ``(instance_id, sweep_index)`` is in ``keep``.

    Whole-vehicle codes (null ``sweep_index``) are dropped: they belong to all sweeps.
    Returns the number of codes written.

    Raises:
        SweepDataError: ``src`` is not a complete latents folder, or no code is kept.
    """
    src, dst = Path(src), Path(dst)
    data = _source(src, "latents")
    source = data.manifest
    tables = [t for _, t in _tables(data)]
    table = pa.concat_tables(tables) if tables else None
    if table is None or not table.num_rows:
        raise SweepDataError(f"{src}: no latents")
    pairs = zip(table.column("instance_id").to_pylist(), table.column("sweep_index").to_pylist())
    mask = pa.array([s is not None and (i, int(s)) in keep for i, s in pairs])
    table = table.filter(mask)
    if not table.num_rows:
        raise SweepDataError(f"{src}: none of its codes belongs to the kept sweeps")
    dim = table.schema.field("latent").type.list_size
    kind = ShardKind(name="latents", schema=table.schema.remove_metadata(), version=source.schema_version)
    ids = set(table.column("instance_id").to_pylist())
    manifest = Manifest(
        kind="latents", schema_version=source.schema_version, created_by=f"mvdeepsdf {__version__} subset",
        config={"subset_of": source.config_hash, "sweeps": sorted(map(list, keep)), "source": source.config},
        sources=[s for s in source.sources if s.get("instance_id") in ids],
    )
    dst.mkdir(parents=True, exist_ok=True)
    (dst / MANIFEST_NAME).unlink(missing_ok=True)
    for old in dst.glob("*.parquet"):
        old.unlink()
    with ShardWriter(dst, kind, prefix="latents", max_rows=table.num_rows, on_close=manifest.shards.append) as w:
        w.write(table)
    manifest.status = STATUS_COMPLETE
    manifest.totals = {"latents": table.num_rows, "latent_size": dim}
    manifest.write(dst)
    return table.num_rows
