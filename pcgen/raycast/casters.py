"""First-hit ray casters behind one small interface.

Two Embree back ends (open3d's ``RaycastingScene``, the default because it builds scenes about 3x
faster, and ``embreex``) and a slow,
obviously correct numpy reference (Moller-Trumbore against every triangle) used by tests.
Optional back ends are imported lazily, with a clear error when missing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pcgen.raycast.backends import RENDER_BACKENDS, TEST_ONLY_BACKENDS  # the names, stated once without numpy

__all__ = [
    "Hits",
    "RayCaster",
    "EmbreexCaster",
    "Open3dCaster",
    "ReferenceCaster",
    "BACKENDS",
    "RENDER_BACKENDS",
    "TEST_ONLY_BACKENDS",
    "make_caster",
    "check_backend",
]


@dataclass(frozen=True)
class Hits:
    """First hits of N rays."""

    t: np.ndarray
    """(N,) float64 distance along the (unit) ray direction; ``inf`` where the ray misses."""
    normal: np.ndarray
    """(N, 3) float64 unit geometric normal of the hit triangle (winding as stored); 0 on a miss."""
    face: np.ndarray
    """(N,) int64 index of the hit triangle, -1 on a miss."""

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


class RayCaster(Protocol):
    """Casts rays against one fixed triangle mesh."""

    name: str

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """origins, directions: (N, 3), directions of unit length; returns the first hits."""
        ...


def _unit_normals(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=np.float64)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) faces, got {vertices.shape} and {faces.shape}")
    if len(faces) == 0:
        raise ValueError("mesh has no faces")
    return vertices, faces


class EmbreexCaster:
    """Embree 4 through the ``embreex`` binding; single-threaded per call."""

    name = "embreex"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError("the 'embreex' back end needs `pip install embreex`") from exc
        vertices, faces = _check_mesh(vertices, faces)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, vertices.astype(np.float32), faces.astype(np.int32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        n = len(origins)
        if n == 0:
            return Hits(np.empty(0), np.empty((0, 3)), np.empty(0, dtype=np.int64))
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        res = self._scene.run(o, d, output=1)
        face = np.where(res["geomID"] >= 0, res["primID"], -1).astype(np.int64)
        hit = face >= 0
        t = np.where(hit, res["tfar"].astype(np.float64), np.inf)
        normal = np.where(hit[:, None], _unit_normals(res["Ng"]), 0.0)
        return Hits(t=t, normal=normal, face=face)


class Open3dCaster:
    """Embree through open3d's ``RaycastingScene``; ``nthreads`` 0 means all cores."""

    name = "open3d"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, nthreads: int = 1) -> None:
        try:
            from pcgen.raycast.open3d_core import open3d_core

            o3d = open3d_core()  # core and t.geometry, without open3d's visualisation stack
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "the 'open3d' back end needs `pip install open3d` (and the system library libusb-1.0-0)"
            ) from exc
        vertices, faces = _check_mesh(vertices, faces)
        self._o3d = o3d
        self._nthreads = nthreads
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        n = len(origins)
        if n == 0:
            return Hits(np.empty(0), np.empty((0, 3)), np.empty(0, dtype=np.int64))
        rays = np.empty((n, 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        res = self._scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=self._nthreads)
        t = res["t_hit"].numpy().astype(np.float64)  # inf on a miss
        hit = np.isfinite(t)
        face = res["primitive_ids"].numpy().astype(np.int64)
        face[~hit] = -1
        normal = res["primitive_normals"].numpy().astype(np.float64)  # unit length, 0 on a miss
        return Hits(t=t, normal=normal, face=face)


class ReferenceCaster:
    """Moller-Trumbore against every triangle in float64; slow, for tests only."""

    name = "reference"

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, chunk: int = 256) -> None:
        vertices, faces = _check_mesh(vertices, faces)
        tri = vertices[faces]  # (F, 3, 3)
        self._v0 = tri[:, 0]
        self._e1 = tri[:, 1] - tri[:, 0]
        self._e2 = tri[:, 2] - tri[:, 0]
        self._normal = _unit_normals(np.cross(self._e1, self._e2))
        self._chunk = chunk

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        n = len(origins)
        t_best = np.full(n, np.inf)
        f_best = np.full(n, -1, dtype=np.int64)
        eps = 1e-12
        for s in range(0, n, self._chunk):
            o = origins[s : s + self._chunk, None, :]  # (B, 1, 3)
            d = directions[s : s + self._chunk, None, :]
            p = np.cross(d, self._e2[None])  # (B, F, 3)
            det = np.einsum("fk,bfk->bf", self._e1, p)
            ok = np.abs(det) > eps
            inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
            tv = o - self._v0[None]
            u = np.einsum("bfk,bfk->bf", tv, p) * inv
            q = np.cross(tv, self._e1[None])
            v = np.einsum("bk,bfk->bf", d[:, 0], q) * inv
            t = np.einsum("fk,bfk->bf", self._e2, q) * inv
            valid = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
            t = np.where(valid, t, np.inf)
            idx = np.argmin(t, axis=1)
            tb = t[np.arange(len(idx)), idx]
            t_best[s : s + self._chunk] = tb
            f_best[s : s + self._chunk] = np.where(np.isfinite(tb), idx, -1)
        hit = f_best >= 0
        normal = np.where(hit[:, None], self._normal[np.maximum(f_best, 0)], 0.0)
        return Hits(t=t_best, normal=normal, face=f_best)


BACKENDS: dict[str, type] = {"open3d": Open3dCaster, "embreex": EmbreexCaster, "reference": ReferenceCaster}
"""Every caster by name, the default first: what :func:`make_caster` and :func:`check_backend` accept."""


def check_backend(backend: str) -> None:
    """Raise ``ValueError``/``ImportError`` (with the fix) unless ``backend`` can cast here."""
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    make_caster(tri, np.array([[0, 1, 2]]), backend).cast(np.array([[0.2, 0.2, 1.0]]), np.array([[0.0, 0.0, -1.0]]))


def make_caster(vertices: np.ndarray, faces: np.ndarray, backend: str = "open3d") -> RayCaster:
    """A caster for one mesh; ``backend`` is one of :data:`BACKENDS`."""
    try:
        cls = BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown ray-casting back end {backend!r}; choose from {sorted(BACKENDS)}") from None
    return cls(vertices, faces)
