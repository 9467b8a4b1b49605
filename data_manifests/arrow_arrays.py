"""Arrow arrays from numpy arrays and repeated values, and integer sums, through their buffers.

``pa.array`` asks pyarrow's pandas shim whether its argument is a pandas object, and that first
question imports pandas (about 0.4 s, more than the rest of a one-vehicle ``pcgen render``); so does
``to_numpy``, and it also imports ``pyarrow.compute``. These helpers build the same arrays from
their buffers and read them back the same way, and never ask: the values, types and null counts
(none) are those of ``pa.array`` of the same numpy values, so the Parquet bytes written do not change.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

__all__ = ["numeric_array", "full_array", "string_array", "bool_array", "list_array", "fixed_size_list_array", "integer_sum",
           "to_numpy"]


def numeric_array(values: np.ndarray, type: pa.DataType) -> pa.Array:
    """(N,) ``values`` as an Arrow array of the fixed-width numeric ``type`` (cast as numpy casts)."""
    data = np.ascontiguousarray(values, dtype=type.to_pandas_dtype()).reshape(-1)
    return pa.Array.from_buffers(type, len(data), [None, pa.py_buffer(data)], null_count=0)


def full_array(value: float | int, n: int, type: pa.DataType) -> pa.Array:
    """``n`` times ``value`` as an array of the numeric ``type``."""
    return numeric_array(np.full(n, value, dtype=type.to_pandas_dtype()), type)


def string_array(value: str, n: int) -> pa.Array:
    """``n`` times the string ``value`` (``pa.string()``: 32-bit offsets)."""
    encoded = value.encode()
    offsets = np.arange(n + 1, dtype=np.int32) * np.int32(len(encoded))
    return pa.Array.from_buffers(pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(encoded * n)], null_count=0)


def bool_array(values: np.ndarray) -> pa.Array:
    """(N,) booleans as a ``pa.bool_()`` array (bit-packed, least significant bit first)."""
    values = np.asarray(values, dtype=bool).reshape(-1)
    bits = np.packbits(values, bitorder="little")
    return pa.Array.from_buffers(pa.bool_(), len(values), [None, pa.py_buffer(bits)], null_count=0)


def list_array(offsets: np.ndarray, values: pa.Array) -> pa.ListArray:
    """A list array of ``values`` cut at the (L + 1,) ``offsets`` (row i: ``values[offsets[i]:offsets[i + 1]]``)."""
    return pa.ListArray.from_arrays(numeric_array(offsets, pa.int32()), values)


def fixed_size_list_array(values: np.ndarray, size: int, type: pa.DataType) -> pa.FixedSizeListArray:
    """(N, size) ``values`` as a fixed-size list array of ``type`` items."""
    return pa.FixedSizeListArray.from_arrays(numeric_array(values, type), size)


def integer_sum(column: pa.Array | pa.ChunkedArray) -> int:
    """Sum of an integer array without nulls (int64 accumulation, as ``np.sum(column.to_numpy())``).

    Raises ValueError when the column holds nulls or is not of an integer type.
    """
    total = 0
    for chunk in column.chunks if isinstance(column, pa.ChunkedArray) else [column]:
        if not pa.types.is_integer(chunk.type) or chunk.null_count:
            raise ValueError(f"integer_sum needs integers without nulls, got {chunk.type} with {chunk.null_count} nulls")
        if len(chunk) == 0:
            continue
        dtype = np.dtype(_NUMPY_TYPES[chunk.type])
        values = np.frombuffer(chunk.buffers()[1], dtype=dtype, count=len(chunk), offset=chunk.offset * dtype.itemsize)
        total += int(values.sum(dtype=np.int64 if dtype.kind == "i" else np.uint64))
    return total


_NUMPY_TYPES = {pa.int8(): np.int8, pa.int16(): np.int16, pa.int32(): np.int32, pa.int64(): np.int64,
                pa.uint8(): np.uint8, pa.uint16(): np.uint16, pa.uint32(): np.uint32, pa.uint64(): np.uint64,
                pa.float32(): np.float32, pa.float64(): np.float64}
"""numpy dtype of each fixed-width Arrow number type (``DataType.to_pandas_dtype`` would import pandas)."""


def _bits(buffer: pa.Buffer, offset: int, n: int) -> np.ndarray:
    """(n,) bool of a bit-packed Arrow buffer (least significant bit first) from bit ``offset``."""
    raw = np.frombuffer(buffer, dtype=np.uint8)
    return np.unpackbits(raw, bitorder="little")[offset:offset + n].astype(bool)


def to_numpy(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """``column.to_numpy(zero_copy_only=False)`` (a copy) without pyarrow's pandas shim, for the column types
    the shards hold: fixed-width integers and floats (with nulls: NaN, integers then as float64, as pyarrow gives),
    booleans (with nulls: an object array with None), strings (an object array of str / None).
    Anything else goes to ``to_numpy`` itself (tests/test_data_manifests.py compares the two)."""
    if isinstance(column, pa.ChunkedArray):
        if column.num_chunks == 1:
            column = column.chunk(0)
        elif column.num_chunks == 0:
            column = pa.array([], type=column.type)
        else:
            column = pa.concat_arrays(column.chunks)
    t, n = column.type, len(column)
    valid = None
    if column.null_count:
        valid = _bits(column.buffers()[0], column.offset, n)
    if t in _NUMPY_TYPES:
        dtype = np.dtype(_NUMPY_TYPES[t])
        if n == 0:
            return np.zeros(0, dtype)
        values = np.frombuffer(column.buffers()[1], dtype=dtype, count=n, offset=column.offset * dtype.itemsize).copy()
        if valid is None:
            return values
        out = values if dtype.kind == "f" else values.astype(np.float64)
        out[~valid] = np.nan
        return out
    if pa.types.is_boolean(t):
        values = _bits(column.buffers()[1], column.offset, n) if n else np.zeros(0, bool)
        if valid is None:
            return values
        out = values.astype(object)
        out[~valid] = None
        return out
    if pa.types.is_string(t) or pa.types.is_large_string(t):
        return np.asarray(column.to_pylist(), dtype=object) if n else np.zeros(0, object)
    return column.to_numpy(zero_copy_only=False)
