"""Sanity checks of a mesh before normalisation: degenerate inputs are named, not rendered as specks.

Normalisation (:mod:`pcgen.meshes.normalize`) scales the bounding box of the vertices to the
canonical cube, so anything that sets the bounding box without being the vehicle shrinks the
vehicle: a stray vertex at 1e9 makes a box a speck that renders no point and whose SDF samples hold
no inside point. :func:`prepare_mesh` runs, in this order, for every source (files and the built-in
procedural vehicles alike):

1. **Unreferenced vertices** (used by no face) are dropped: they are no surface, and OBJ exports
   often carry them. Nothing else changes (a mesh without them keeps its arrays as they are).
2. **Zero area**: every face is degenerate (its area is at most :data:`DEGENERATE_FACE` times the
   square of its longest edge: collinear or repeated vertices). Such a mesh has no surface to hit
   or to sign.
3. **A small separate part sets the extent**: the connected components (faces joined by vertices
   at the same position) are ranked by area and the largest ones holding :data:`MAIN_AREA_SHARE` of
   the surface area are "the vehicle". When the bounding box of all the mesh is more than
   :data:`EXTENT_RATIO` times larger (largest side) than the vehicle's, the other parts -- together
   at most 1 % of the area -- would shrink it that many times.
4. **A few stray vertices set the extent**: removing the at most ``max(8, 0.1 %)`` vertices farthest
   from the median vertex shrinks the bounding box more than :data:`EXTENT_RATIO` times, and the
   faces using them are negligible surface: at most :data:`STRAY_AREA_SHARE` of the area, or all
   needles (width below :data:`NEEDLE_WIDTH` of their length -- a sliver from the body to a far
   vertex). The area test keeps a coarse body (a box of 8 corners around 10^4 vertices of detail)
   from being mistaken for strays: its corners carry most of the area.

Why these thresholds: a real vehicle has no part with 1 % of its surface spanning more than half
of its length, so ``EXTENT_RATIO = 2`` refuses only meshes that would come out at most half their
size; the broken meshes this is for have far larger ratios (a tiny part 100 m from a 4.5 m box:
23; a stray vertex at 1e9: 2e8). Legitimate thin parts (antennas, mirrors, wipers) are short next
to the body and never double the extent. The 48 procedural vehicles of seeds 0 and 7 all pass.

Two later checks catch what gets through: the render job refuses a vehicle with 0 points in every
sweep (:func:`pcgen.render.render_mesh`), the SDF job one with no sample inside (``sdf < 0``).

A problem is returned as one readable sentence; :func:`pcgen.meshes.sources.load_mesh` raises it
as a :class:`~pcgen.meshes.sources.MeshError` naming the file, which every job records in its
manifest's ``failures`` (and ``pcgen meshes export`` prints) before going on with the next mesh.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from pcgen.meshes.bounds import axis_extents

__all__ = [
    "DEGENERATE_FACE",
    "MAIN_AREA_SHARE",
    "EXTENT_RATIO",
    "STRAY_AREA_SHARE",
    "NEEDLE_WIDTH",
    "drop_unreferenced",
    "face_areas",
    "face_areas_reference",
    "mesh_problem",
    "prepare_mesh",
]

log = logging.getLogger(__name__)

DEGENERATE_FACE = 1e-10
"""A face is degenerate when its area is at most this times its longest edge squared (its height
is below 2e-10 of its length: collinear or repeated vertices up to float64 rounding)."""
MAIN_AREA_SHARE = 0.99
"""Share of the surface area held by the largest components that make "the vehicle"."""
EXTENT_RATIO = 2.0
"""Largest tolerated ratio of the whole bounding box (largest side) to the vehicle's own."""
STRAY_AREA_SHARE = 0.01
"""Faces at stray vertices holding at most this share of the area are negligible surface."""
NEEDLE_WIDTH = 0.01
"""A face narrower than this times its longest edge (width = 2 area / longest edge) is a needle."""
_STRAY_MIN, _STRAY_SHARE = 8, 0.001
"""Stray vertices considered: at most ``max(_STRAY_MIN, _STRAY_SHARE * V)`` (and fewer than half)."""


def drop_unreferenced(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """(vertices, faces, number dropped) without the vertices no face uses; the same arrays when none."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    dropped = int(len(vertices) - used.sum())
    if dropped == 0:
        return vertices, faces, 0
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces].astype(faces.dtype, copy=False), dropped


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) triangle areas and (F,) squared longest edge lengths (float64).

    Coordinates are gathered per axis from contiguous (3, V) rows and the cross product written out
    per component: the arithmetic of :func:`face_areas_reference` (``np.cross`` computes the same
    products), three times faster on a 22k-face car (tests/test_meshes.py checks them equal)."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).T)  # (3, V)
    f = np.ascontiguousarray(np.asarray(faces).T)  # (3, F)
    a, b, c = (np.take(v, f[i], axis=1) for i in range(3))  # (3, F) each
    ab, ac, bc = b - a, c - a, c - b
    nx = ab[1] * ac[2] - ab[2] * ac[1]
    ny = ab[2] * ac[0] - ab[0] * ac[2]
    nz = ab[0] * ac[1] - ab[1] * ac[0]
    area = 0.5 * np.sqrt(nx * nx + ny * ny + nz * nz)

    def sq(e: np.ndarray) -> np.ndarray:
        return e[0] * e[0] + e[1] * e[1] + e[2] * e[2]

    return area, np.maximum(np.maximum(sq(ab), sq(ac)), sq(bc))


def face_areas_reference(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`face_areas` with ``np.cross`` and ``einsum`` on (F, 3) rows (for tests)."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = (v[faces[:, i]] for i in range(3))
    ab, ac, bc = b - a, c - a, c - b
    n = np.cross(ab, ac)
    area = 0.5 * np.sqrt(np.einsum("ij,ij->i", n, n))
    sq = np.maximum(np.maximum(np.einsum("ij,ij->i", ab, ab), np.einsum("ij,ij->i", ac, ac)), np.einsum("ij,ij->i", bc, bc))
    return area, sq


def _extent(v: np.ndarray) -> float:
    return float(np.max(axis_extents(v))) if len(v) else 0.0


def _components(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) component label of each face; faces are joined by vertices at the same position."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    _, ids = np.unique(vertices, axis=0, return_inverse=True)
    f = ids.reshape(-1)[faces]
    n = int(ids.max()) + 1
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    return label[f[:, 0]]


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _count(n: int, noun: str, plural: str | None = None) -> str:
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def _shortest_interval(x: np.ndarray, w: np.ndarray, share: float) -> float:
    """Length of the shortest interval of the line holding ``share`` of the weight ``w`` at ``x``."""
    order = np.argsort(x, kind="stable")
    xs, cw = x[order], np.concatenate([[0.0], np.cumsum(w[order])])
    need = share * cw[-1] * (1 - 1e-12)
    start = np.arange(len(xs))
    end = np.searchsorted(cw, cw[:-1] + need, side="left") - 1  # smallest j with weight of xs[i..j] >= need
    ok = end < len(xs)
    return float((xs[end[ok]] - xs[start[ok]]).min()) if ok.any() else float(xs[-1] - xs[0])


def _interval_lower_bound(x: np.ndarray, w: np.ndarray, share: float, bins: int = 1024) -> float:
    """A lower bound of :func:`_shortest_interval` from a histogram of ``x`` (no sort): O(len(x)).

    The points of an interval of length L fall in at most ``L / width + 2`` consecutive bins (the bin
    index is monotone in x), which hold at least their weight; so when the shortest run of bins
    holding ``share`` of the weight has k bins, L >= (k - 2) width. The bound returned, (k - 4) width,
    keeps a bin for the rounding of the bin index and one for ``x`` given to a few ulps of the values
    the exact interval is measured on, and asks for a little less weight than
    :func:`_shortest_interval` (sums rounded in another order): it never exceeds the exact length.
    """
    lo, hi = float(x.min()), float(x.max())
    width = (hi - lo) / bins
    if not width > 0:
        return 0.0
    index = np.minimum(((x - lo) / width).astype(np.int64), bins - 1)
    cw = np.concatenate([[0.0], np.cumsum(np.bincount(index, weights=w, minlength=bins))])
    need = share * cw[-1] * (1 - 1e-9)
    # k[i]: the fewest bins from bin i on holding `need` (none: the run is cut at the last bin).
    end = np.searchsorted(cw, cw[:-1] + need, side="left")
    ok = end <= bins
    if not ok.any():
        return 0.0
    k = int((end[ok] - np.arange(bins)[ok]).min())
    return max(k - 4, 0) * width * (1 - 1e-9)


def _separate_parts(vertices: np.ndarray, faces: np.ndarray, area: np.ndarray, total: float, extent: float) -> str | None:
    # Cheap necessary condition first: the vehicle's faces (>= 99 % of the area) have their centroids
    # inside its box, so along the longest axis some interval no longer than its extent holds 99 %
    # of the area by centroid. When the shortest such interval is longer than extent / ratio, the
    # vehicle's extent is too, and the components need not be computed.
    axis = int(np.argmax(axis_extents(vertices)))
    coord = np.ascontiguousarray(vertices[:, axis])
    # The centroids summed column by column (faster than the mean below, equal to a few ulps) bound the
    # shortest interval from below without a sort: when the bound passes, so does the test below.
    approx = (np.take(coord, faces[:, 0]) + np.take(coord, faces[:, 1]) + np.take(coord, faces[:, 2])) / 3.0
    if _interval_lower_bound(approx, area, MAIN_AREA_SHARE) * EXTENT_RATIO >= extent:
        return None
    centroid = np.take(coord, faces).mean(axis=1)  # vertices[faces, axis].mean(axis=1), faster
    if _shortest_interval(centroid, area, MAIN_AREA_SHARE) * EXTENT_RATIO >= extent:
        return None
    label = _components(vertices, faces)
    comp_area = np.bincount(label, weights=area)
    if len(comp_area) < 2:
        return None
    order = np.argsort(-comp_area, kind="stable")
    held = np.cumsum(comp_area[order])
    n_main = int(np.searchsorted(held, MAIN_AREA_SHARE * total * (1 - 1e-12)) + 1)
    main = np.zeros(len(comp_area), dtype=bool)
    main[order[:n_main]] = True
    main_faces = main[label]
    main_v = vertices[np.unique(faces[main_faces])]
    main_extent = _extent(main_v)
    if not extent > EXTENT_RATIO * main_extent:
        return None
    lo, hi = main_v.min(axis=0), main_v.max(axis=0)
    other = np.unique(faces[~main_faces])
    outside = np.maximum(lo - vertices[other], vertices[other] - hi).max(axis=1)
    far = outside >= 0.5 * main_extent
    far[np.argmax(outside)] = True
    far_parts = np.unique(label[np.isin(faces, other[far]).any(axis=1) & ~main_faces])
    share = comp_area[far_parts].sum() / total
    return (
        f"extent set by {_count(len(far_parts), 'small separate part')} (of {len(comp_area)}; "
        f"{100 * share:.2g} % of the surface area) up to {_fmt(float(outside.max()))} away from the rest, which spans "
        f"{_fmt(main_extent)} of the whole {_fmt(extent)}: normalising would shrink the vehicle "
        f"{_fmt(extent / max(main_extent, 1e-300))} times; remove {'it' if len(far_parts) == 1 else 'them'} from the file"
    )


def _median_rows(v: np.ndarray) -> np.ndarray:
    """``np.median(v, axis=0)`` of finite (N, 3) ``v``, bit for bit, without its NaN check (which imports numpy.ma).

    numpy's own steps (numpy/lib/_function_base_impl.py, ``_median``): partition at the middle rank(s)
    and the last, then the mean of the middle one or two rows.
    """
    h = len(v) // 2
    if len(v) % 2:
        return np.mean(np.partition(v, [h, -1], axis=0)[h : h + 1], axis=0)
    return np.mean(np.partition(v, [h - 1, h, -1], axis=0)[h - 1 : h + 1], axis=0)


def _kept_extent_bound(vertices: np.ndarray, r: np.ndarray, k_max: int) -> float:
    """A lower bound of the extent left after removing any k <= ``k_max`` of the vertices farthest by ``r``.

    The vertices with r below the ``k_max``-th largest r are never among those removed, so the extent
    of the rest is at least theirs (0 when there are none). O(V): a partition, no sort.
    """
    threshold = np.partition(r, len(r) - k_max)[len(r) - k_max]
    kept = r < threshold
    if not kept.any():
        return 0.0
    return max(float(np.ptp(vertices[:, j][kept])) for j in range(3))


def _stray_vertices(vertices: np.ndarray, faces: np.ndarray, area: np.ndarray, longest_sq: np.ndarray,
                    total: float, extent: float) -> str | None:
    n = len(vertices)
    k_max = min(max(_STRAY_MIN, math.ceil(_STRAY_SHARE * n)), (n - 1) // 2)
    if k_max < 1:
        return None
    d = np.abs(vertices - _median_rows(vertices))
    r = np.maximum(np.maximum(d[:, 0], d[:, 1]), d[:, 2])  # d.max(axis=1): the same values, faster
    if not extent > EXTENT_RATIO * _kept_extent_bound(vertices, r, k_max):
        return None  # no k <= k_max can shrink the box enough (the test below finds no hit), without a sort
    order = np.argsort(-r, kind="stable")
    ranked = vertices[order]
    lo = np.minimum.accumulate(ranked[::-1], axis=0)[::-1]  # lo[k]: min over ranked[k:]
    hi = np.maximum.accumulate(ranked[::-1], axis=0)[::-1]
    rest_extent = (hi - lo).max(axis=1)[1 : k_max + 1]  # removing the k = 1..k_max farthest
    hits = np.nonzero(extent > EXTENT_RATIO * rest_extent)[0]
    if len(hits) == 0:
        return None
    k = int(hits[0]) + 1
    stray = np.zeros(n, dtype=bool)
    stray[order[:k]] = True
    at = stray[faces].any(axis=1)
    share = area[at].sum() / total
    needles = bool(np.all(2.0 * area[at] <= NEEDLE_WIDTH * longest_sq[at]))
    if not (share <= STRAY_AREA_SHARE or needles):
        return None
    rest = ranked[k:]
    rlo, rhi = rest.min(axis=0), rest.max(axis=0)
    dist = float(np.maximum(rlo - ranked[:k], ranked[:k] - rhi).max())
    n_at = int(at.sum())
    if needles and share > STRAY_AREA_SHARE:
        what = "is a needle (a sliver)" if n_at == 1 else "are all needles (slivers)"
    else:
        what = f"{'holds' if n_at == 1 else 'hold'} {100 * share:.2g} % of the surface area"
    return (
        f"extent set by {_count(k, 'stray vertex', 'stray vertices')} (of {n}) up to {_fmt(dist)} away from the rest, which spans "
        f"{_fmt(float(rest_extent[k - 1]))} of the whole {_fmt(extent)}; the {_count(n_at, 'face')} using {'it' if k == 1 else 'them'} "
        f"{what}: normalising would shrink the vehicle {_fmt(extent / max(float(rest_extent[k - 1]), 1e-300))} times; "
        f"remove {'it' if k == 1 else 'them'} from the file"
    )


def mesh_problem(vertices: np.ndarray, faces: np.ndarray) -> str | None:
    """Why the mesh (every vertex referenced) cannot be normalised into a vehicle, or None when it can.

    The checks of the module docstring (2-4), cheapest first.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area, longest_sq = face_areas(v, f)
    good = area > DEGENERATE_FACE * longest_sq
    if not good.any():
        return f"mesh has zero surface area ({len(f)} faces, all degenerate: collinear or repeated vertices)"
    total = float(area.sum())
    extent = _extent(v)
    return _separate_parts(v, f, area, total, extent) or _stray_vertices(v, f, area, longest_sq, total, extent)


def prepare_mesh(vertices: np.ndarray, faces: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray, str | None]:
    """(vertices, faces, problem): unreferenced vertices dropped, then :func:`mesh_problem`.

    ``name`` is only used in the log line about dropped vertices.
    """
    vertices, faces, dropped = drop_unreferenced(vertices, faces)
    if dropped:
        log.info("%s: dropped %d unreferenced vertices (used by no face)", name, dropped)
    return vertices, faces, mesh_problem(vertices, faces)
