"""Per-shard file checks: Arrow schema (``shard.schema``), file metadata (``shard.metadata``), instance ids (``shard.keys``)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..arrow_arrays import to_numpy
from ..manifest import Manifest
from ..opener import keys_problem, metadata_problems
from ..schemas import ShardKind
from ..shards import ShardInfo
from .report import _Collector

def _check_schema(file_schema: pa.Schema, kind: ShardKind, rel: str, c: _Collector) -> set[str]:
    """Compare a file's schema with the declared one; return the usable (declared, same-typed) columns."""
    c.ran("shard.schema")
    declared = kind.schema
    good: set[str] = set()
    names = file_schema.names
    for fld in declared:
        if fld.name not in names:
            c.error("shard.schema", rel, f"missing column {fld.name!r} ({fld.type})")
            continue
        got = file_schema.field(fld.name)
        if got.type != fld.type:
            c.error("shard.schema", rel, f"column {fld.name!r} has type {got.type}, expected {fld.type}")
            continue
        if got.nullable != fld.nullable:
            c.error(
                "shard.schema", rel, f"column {fld.name!r} nullable={got.nullable}, expected nullable={fld.nullable}"
            )
        good.add(fld.name)
    for name in names:
        if name not in declared.names:
            c.error("shard.schema", rel, f"unexpected column {name!r}")
    common = [n for n in names if n in declared.names]
    if common != [n for n in declared.names if n in names]:
        c.error("shard.schema", rel, "columns are not in the declared order")
    return good


def _check_metadata(pf: pq.ParquetFile, manifest: Manifest, kind: ShardKind, info: ShardInfo, c: _Collector) -> None:
    c.ran("shard.metadata")
    for problem in metadata_problems(pf.schema_arrow.metadata, manifest, kind, info):
        c.error("shard.metadata", info.path, problem)


def _check_keys(inst_arr: pa.Array, info: ShardInfo, c: _Collector) -> np.ndarray:
    """Compare a shard's distinct instance ids with the manifest; return them per row (object array)."""
    rel = info.path
    inst = np.asarray(to_numpy(inst_arr), dtype=object)
    c.ran("shard.keys")
    problem = keys_problem([str(k) for k in pc.unique(inst_arr).to_pylist()], info)
    if problem is not None:
        c.error("shard.keys", rel, problem)
    return inst
