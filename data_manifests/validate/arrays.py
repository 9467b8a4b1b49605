"""Small pyarrow / numpy helpers of the row checks: one array per column, floats, list offsets, vec3, segment sums."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ..arrow_arrays import to_numpy


def _one_array(col: pa.ChunkedArray | pa.Array) -> pa.Array:
    if isinstance(col, pa.ChunkedArray):
        return col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    return col


def _floats(arr: pa.Array) -> np.ndarray:
    """A float array as float64 numpy, nulls as NaN."""
    return np.asarray(to_numpy(arr), dtype=np.float64)


def _list_offsets_values(arr: pa.Array) -> tuple[np.ndarray, pa.Array]:
    """``(offsets (n+1,), values)`` of a list array; row i is ``values[offsets[i]:offsets[i+1]]``."""
    offsets = np.asarray(to_numpy(arr.offsets), dtype=np.int64)
    return offsets, arr.values


def _vec3(arr: pa.Array, dtype: type = np.float64) -> np.ndarray:
    """A fixed_size_list<float, 3> array as ``(n, 3)`` numpy of ``dtype`` (nulls as NaN)."""
    return np.asarray(to_numpy(arr.flatten()), dtype=dtype).reshape(-1, 3)


def _segment_sum(flags: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-row sums of ``flags`` over list segments given by ``offsets`` (n+1,)."""
    cs = np.concatenate([[0], np.cumsum(flags, dtype=np.int64)])
    return cs[offsets[1:]] - cs[offsets[:-1]]
