"""Unsigned distance from query points to a triangle mesh: two back ends and a brute-force reference.

- ``igl`` (default): libigl's AABB tree, exact point-triangle distances in float64.
- ``open3d``: open3d's ``RaycastingScene.compute_distance`` (Embree BVH), about 2x faster but in
  float32: on canonical-frame car meshes it differs from the exact distance by up to about 6e-7
  (measured; of the order of float32 rounding at coordinates near 1), good enough for training
  samples stored as float32 anyway.
- :func:`point_triangle_distance_reference`: every point against every triangle in numpy
  (Ericson's closest-point-on-triangle); slow, obviously correct, used by the tests.

Both back ends need only triangles: open, multi-part, self-intersecting meshes are fine.
"""

from __future__ import annotations

import numpy as np

from pcgen.sdf.config import DISTANCE_BACKENDS  # re-exported: numpy-free, for the command line

__all__ = ["DISTANCE_BACKENDS", "unsigned_distance", "closest_point_on_triangles", "point_triangle_distance_reference"]



def _require_igl():
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - libigl is a declared dependency
        raise ImportError("libigl is needed here (pip install libigl)") from exc
    return igl


def unsigned_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, backend: str = "igl") -> np.ndarray:
    """(N,) float64 distance from each of ``points`` (N, 3) to the mesh ``vertices`` (V, 3), ``faces`` (F, 3).

    Any frame, as long as points and vertices share it.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    if backend == "igl":
        igl = _require_igl()
        dist, _, _, _ = igl.signed_distance(p, v, f, sign_type=igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_UNSIGNED)
        return np.abs(np.asarray(dist, dtype=np.float64))
    if backend == "open3d":
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
        return scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy().astype(np.float64)
    raise ValueError(f"unknown distance back end {backend!r}; choose one of {', '.join(DISTANCE_BACKENDS)}")


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(..., 3) closest point to ``p`` on triangle ``(a, b, c)``, all (..., 3) broadcastable, float64.

    Ericson, Real-Time Collision Detection, 5.1.5, vectorised over pairs; degenerate triangles
    fall into the edge / vertex regions and stay correct.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...i,...i->...", ab, ap)
    d2 = np.einsum("...i,...i->...", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i->...", ab, bp)
    d4 = np.einsum("...i,...i->...", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i->...", ab, cp)
    d6 = np.einsum("...i,...i->...", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = vb / denom
        w_in = vc / denom
        out = a + ab * v_in[..., None] + ac * w_in[..., None]  # interior (default)
        # edge bc
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        out = np.where(m[..., None], b + (c - b) * w_bc[..., None], out)
        # edge ac
        w_ac = d2 / (d2 - d6)
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out = np.where(m[..., None], a + ac * w_ac[..., None], out)
        # edge ab
        v_ab = d1 / (d1 - d3)
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out = np.where(m[..., None], a + ab * v_ab[..., None], out)
    # vertex regions (checked last so they win, matching Ericson's early returns)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    return out


def point_triangle_distance_reference(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, chunk: int = 64) -> np.ndarray:
    """(N,) float64 exact distance by brute force over all triangles; O(N F) memory-chunked. Tests only."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    pts = np.asarray(points, dtype=np.float64)
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk, None, :]
        q = closest_point_on_triangles(p, a, b, c)
        out[s : s + chunk] = np.sqrt(np.min(np.sum((q - p) ** 2, axis=-1), axis=1))
    return out
