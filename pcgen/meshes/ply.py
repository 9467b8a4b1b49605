"""A small PLY reader in numpy for the common case, so rendering a mesh file does not import trimesh.

:func:`read_ply` reads triangle meshes in ``binary_little_endian``, ``binary_big_endian`` and
``ascii`` PLY: one ``vertex`` element (scalar properties including ``x y z``; extra ones such as
normals and colours are skipped) and one ``face`` element (one ``vertex_indices`` or
``vertex_index`` list of 3 integers per face, plus optional scalar properties). It gives the
arrays trimesh gives for such a file (``trimesh.load(path, process=False)``): values read in the
declared types, then vertices as float64 and faces as int64 (ascii: each number parsed as trimesh
parses it, then cast to the declared type). ``tests/test_ply.py`` checks both on several files.

Anything else returns None and :func:`pcgen.meshes.sources.read_mesh_file` falls back to trimesh,
the reference: other elements (edges), polygons that are not triangles, texture coordinates
(trimesh splits vertices at UV seams), list properties besides the faces, a file whose size or
ascii layout is not exactly what the header says. A broken file is never read here: trimesh then
reads it as before and gives the same error.
"""

from __future__ import annotations

import numpy as np

__all__ = ["read_ply", "PLY_TYPES"]

PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2", "int32": "i4", "uint32": "u4",
    "int64": "i8", "uint64": "u8", "float": "f4", "float16": "f2", "float32": "f4", "float64": "f8",
    "double": "f8",
}
"""PLY property types and their numpy codes (without byte order): the names trimesh accepts."""
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_TEXTURE = {"texture_u", "texture_v", "u", "v", "s", "t", "texcoord"}
"""Property names trimesh reads as texture coordinates (and then splits vertices): not read here."""
_INDEX_NAMES = ("vertex_indices", "vertex_index")
_MAX_HEADER = 1 << 16


def _header(data: bytes) -> tuple[str, list[tuple[str, int, list[tuple]]], int] | None:
    """(format, elements, data offset) of a PLY header, or None when the fast path does not apply.

    Each element is (name, count, properties); a property is ``(name, code)`` for a scalar or
    ``(name, count code, item code)`` for a list.
    """
    end = data.find(b"end_header", 0, _MAX_HEADER)
    if end < 0:
        return None
    stop = data.find(b"\n", end)
    if stop < 0:
        return None
    try:
        lines = data[: stop + 1].decode("ascii").split("\n")[:-1]
    except UnicodeDecodeError:
        return None
    if len(lines) < 3 or lines[0].strip() != "ply" or lines[-1].strip() != "end_header":
        return None
    fmt = lines[1].split()
    if len(fmt) != 3 or fmt[0] != "format" or fmt[1] not in _FORMATS:
        return None
    elements: list[tuple[str, int, list[tuple]]] = []
    for line in lines[2:-1]:
        words = line.split()
        if not words:
            return None  # trimesh fails on an empty header line
        if words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3 and words[1] in PLY_TYPES:
            elements[-1][2].append((words[2], PLY_TYPES[words[1]]))
        elif (words[0] == "property" and elements and len(words) == 5 and words[1] == "list"
              and words[2] in PLY_TYPES and words[3] in PLY_TYPES):
            elements[-1][2].append((words[4], PLY_TYPES[words[2]], PLY_TYPES[words[3]]))
        else:
            return None
    return fmt[1], elements, stop + 1


def _layout(elements: list[tuple[str, int, list[tuple]]]) -> bool:
    """Whether the elements are what the fast path reads: a vertex and a triangle face element."""
    names = [e[0] for e in elements]
    if sorted(names) != ["face", "vertex"]:
        return False
    for name, count, props in elements:
        if count < 1 or len({p[0] for p in props}) != len(props) or any(p[0] in _TEXTURE for p in props):
            return False
        lists = [p for p in props if len(p) == 3]
        if name == "vertex" and (lists or not {"x", "y", "z"} <= {p[0] for p in props}):
            return False
        if name == "face" and (len(lists) != 1 or lists[0][0] not in _INDEX_NAMES
                               or lists[0][1][0] not in "iu" or lists[0][2][0] not in "iu"):
            return False
    return True


def _columns(props: list[tuple]) -> list[tuple[str, str, int]]:
    """(name, numpy code, width) of each property of a row, lists of 3 as (count, 3 items)."""
    out = []
    for p in props:
        if len(p) == 2:
            out.append((p[0], p[1], 1))
        else:
            out += [(p[0] + " count", p[1], 1), (p[0], p[2], 3)]  # PLY names hold no space
    return out


def _binary(data: bytes, offset: int, endian: str, elements: list) -> dict[str, np.ndarray] | None:
    blocks = {}
    for name, count, props in elements:
        dtype = np.dtype([(c, endian + code, (width,)) if width > 1 else (c, endian + code)
                          for c, code, width in _columns(props)])
        size = count * dtype.itemsize
        if offset + size > len(data):
            return None
        blocks[name] = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        offset += size
    return blocks if offset == len(data) else None


def _ascii(data: bytes, offset: int, elements: list) -> dict[str, dict[str, np.ndarray]] | None:
    try:
        text = data[offset:].decode("utf-8")
    except UnicodeDecodeError:
        return None
    # The exact layout trimesh reads: one row per line, each with as many numbers as the header says.
    widths = [sum(w for _, _, w in _columns(props)) for _, _, props in elements]
    raw = np.frombuffer(data, dtype=np.uint8, offset=offset)
    space = (raw == 32) | (raw == 9) | (raw == 13) | (raw == 10)
    starts = np.flatnonzero(~space & np.concatenate([[True], space[:-1]]))
    per_line = np.bincount(np.searchsorted(np.flatnonzero(raw == 10), starts))  # numbers on each line
    expected = np.concatenate([np.full(count, w) for (_, count, _), w in zip(elements, widths)])
    if len(per_line) < len(expected) or not (np.array_equal(per_line[: len(expected)], expected)
                                             and not per_line[len(expected):].any()):
        return None  # a row split over lines, a blank line between rows, numbers after the last row...
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a token that is not a number
        try:
            numbers = np.fromstring(text, sep=" ")  # the parser trimesh uses, line by line
        except (ValueError, DeprecationWarning):
            return None
    if len(numbers) != len(starts):
        return None
    blocks, start = {}, 0
    for (name, count, props), width in zip(elements, widths):
        rows = numbers[start : start + count * width].reshape(count, width)
        start += count * width
        cols, at = {}, 0
        for c, code, w in _columns(props):
            cols[c] = rows[:, at : at + w].astype(code)  # as trimesh: parsed as float64, cast to the declared type
            at += w
        blocks[name] = cols
    return blocks


def read_ply(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """(V, 3) float64 vertices and (F, 3) int64 faces of the PLY file ``data``, or None.

    None: the file is not one the fast path reads (module docstring); read it with trimesh. The
    arrays are not checked (:func:`pcgen.meshes.sources.check_arrays` does that for both paths).
    """
    parsed = _header(data)
    if parsed is None:
        return None
    fmt, elements, offset = parsed
    if not _layout(elements):
        return None
    blocks = _ascii(data, offset, elements) if fmt == "ascii" else _binary(data, offset, _FORMATS[fmt], elements)
    if blocks is None:
        return None
    vertex, face = blocks["vertex"], blocks["face"]
    index = next(p[0] for name, _, props in elements if name == "face" for p in props if len(p) == 3)
    if not np.all(face[index + " count"] == 3):
        return None  # polygons: trimesh triangulates them
    vertices = np.empty((len(vertex["x"]), 3))
    for i, axis in enumerate("xyz"):
        vertices[:, i] = vertex[axis].reshape(-1)
    return vertices, np.asarray(face[index], dtype=np.int64).reshape(-1, 3)
