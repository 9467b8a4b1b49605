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

__all__ = ["numeric_array", "full_array", "string_array", "bool_array", "list_array", "fixed_size_list_array", "integer_sum"]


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
        dtype = np.dtype(chunk.type.to_pandas_dtype())
        values = np.frombuffer(chunk.buffers()[1], dtype=dtype, count=len(chunk), offset=chunk.offset * dtype.itemsize)
        total += int(values.sum(dtype=np.int64 if dtype.kind == "i" else np.uint64))
    return total
