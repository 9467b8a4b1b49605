"""Inside or outside: the sign of the SDF, robust on meshes that are not watertight.

Two methods behind one function, :func:`inside_mask`:

- ``winding`` (the default, for any mesh): orient every patch outward (:mod:`pcgen.sdf.orient`),
  then a point is inside where the *generalised winding number* exceeds 1/2 (Jacobson et al.,
  "Robust inside-outside segmentation using generalized winding numbers", 2013), evaluated with
  libigl's fast (Barnes-Hut) winding number (Barill et al. 2018). The winding number is the
  signed solid angle of the surface over 4 pi: exactly 1 inside and 0 outside a closed outward
  surface, and it degrades gracefully where the surface is open -- inside a body with an open
  window it is 1 minus the window's solid angle over 4 pi, so the threshold only errs close to
  the opening. Nested and overlapping parts add up (a seat inside the cabin gives 2, still
  inside), where ray parity would count them out. Chosen over a ray-parity vote (wrong inside
  overlapping parts and behind double faces) and over a voxel flood fill with closing (cannot plug
  a window tens of voxels wide without eroding detail).
- ``parity``: open3d's ``compute_occupancy`` -- crossings of a few rays per point, majority vote.
  Correct for watertight meshes only (the procedural set); kept as the plain reference that the
  robust method must agree with there, and as a fast path (about 25x faster).

:func:`winding_number_reference` is the exact winding number summed over all triangles in numpy
(van Oosterom and Strackee's solid angle), for tests.
"""

from __future__ import annotations

import numpy as np

from pcgen.sdf.config import SIGN_METHODS  # re-exported: numpy-free, for the command line
from pcgen.sdf.orient import OrientConfig, OrientedMesh, orient_outward

__all__ = ["SIGN_METHODS", "inside_mask", "winding_numbers", "winding_number_reference"]



def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) float64 fast generalised winding number of ``points`` (N, 3) w.r.t. the faces as wound."""
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - libigl is a declared dependency
        raise ImportError("sign method 'winding' needs libigl (pip install libigl)") from exc
    return np.asarray(
        igl.fast_winding_number(
            np.ascontiguousarray(vertices, dtype=np.float64),
            np.ascontiguousarray(faces, dtype=np.int64),
            np.ascontiguousarray(points, dtype=np.float64),
        ),
        dtype=np.float64,
    )


def inside_mask(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    method: str = "winding",
    *,
    orient: OrientConfig = OrientConfig(),
    oriented: OrientedMesh | None = None,
) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) lie inside the mesh ``vertices`` (V, 3), ``faces`` (F, 3).

    Any frame shared by points and vertices. ``oriented`` reuses an earlier
    :func:`~pcgen.sdf.orient.orient_outward` result of the same mesh (``winding`` only).
    """
    if method == "winding":
        if oriented is None:
            oriented = orient_outward(vertices, faces, orient)
        return winding_numbers(oriented.vertices, oriented.faces, points) > 0.5
    if method == "parity":
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32))
        )
        occ = scene.compute_occupancy(o3d.core.Tensor(np.asarray(points, dtype=np.float32)), nsamples=3)
        return occ.numpy() > 0.5
    raise ValueError(f"unknown sign method {method!r}; choose one of {', '.join(SIGN_METHODS)}")


def winding_number_reference(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(N,) float64 exact generalised winding number, summed over all triangles; O(N F). Tests only."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    pts = np.asarray(points, dtype=np.float64)
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk, None, None, :]
        r = tri[None] - p  # (n, F, 3, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        det = np.einsum("...i,...i->...", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("...i,...i->...", a, b) * lc
            + np.einsum("...i,...i->...", b, c) * la
            + np.einsum("...i,...i->...", c, a) * lb
        )
        out[s : s + chunk] = np.sum(2.0 * np.arctan2(det, den), axis=1) / (4.0 * np.pi)
    return out
