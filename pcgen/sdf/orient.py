"""Making face orientation consistent and outward on meshes that are not watertight (ShapeNet cars).

The winding-number sign (:mod:`pcgen.sdf.sign`) needs outward-facing triangles, and CAD cars break
that in every way: separate parts, open windows, single-sided panels, triangles wound at random,
double-sided (duplicated) faces. :func:`orient_outward` repairs the orientation without changing
the surface:

1. *Clean*: merge bit-identical vertices, drop degenerate triangles and duplicate triangles (the
   same three vertices in any order: a double-sided face counts once).
2. *Patches*: split the faces into orientable patches (connected through manifold edges) and wind
   each patch consistently by breadth-first search (libigl ``bfs_orient``).
3. *Visibility vote* (after Takayama et al., "Simple and efficient mesh orientation by visibility",
   2014): cast orthographic ray grids at the mesh from many directions spread over the sphere
   (Embree through open3d); every first hit votes for its patch: +1 if the ray meets the
   triangle's front side (its normal faces the viewer, i.e. outward), -1 if it meets the back.
   A patch with more back votes is flipped.
4. *Volume fallback*: a patch no ray reaches (an interior part, hidden behind the body) is flipped
   if its signed volume about its own centroid is negative -- exact for closed parts (a seat, an
   engine block), a guess for hidden open sheets, which matter little to the sign.

Everything here is deterministic (fixed direction set and grids, no random numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.sdf.config import OrientConfig  # re-exported: numpy-free, for the command line

__all__ = ["OrientConfig", "OrientedMesh", "clean_mesh", "fibonacci_directions", "orient_outward"]


@dataclass(frozen=True)
class OrientedMesh:
    """A cleaned mesh with outward-oriented faces, and what it took."""

    vertices: np.ndarray
    """(V', 3) float64 vertices (bit-identical duplicates merged), same frame as the input."""
    faces: np.ndarray
    """(F', 3) int64 faces, consistently wound within patches and facing outward."""
    patches: int
    """Orientable patches found."""
    flipped_patches: int
    """Patches whose winding was reversed by the vote or the volume fallback."""
    hidden_patches: int
    """Patches no ray reached (oriented by their signed volume)."""
    removed_faces: int
    """Degenerate and duplicate faces dropped."""


def clean_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge identical vertices, drop degenerate and duplicate faces: ``(V', 3), (F', 3), removed``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    uniq, inverse = np.unique(v, axis=0, return_inverse=True)
    f = inverse.reshape(-1)[f]
    tri = uniq[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    keep = np.flatnonzero(distinct & (area2 > 0))
    _, first = np.unique(np.sort(f[keep], axis=1), axis=0, return_index=True)
    keep = keep[np.sort(first)]
    return uniq, np.ascontiguousarray(f[keep]), len(f) - len(keep)


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (golden-angle spiral)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _visibility_votes(v: np.ndarray, f: np.ndarray, normals: np.ndarray, config: OrientConfig) -> np.ndarray:
    """(F,) front-minus-back first-hit counts per face from orthographic grids around the mesh."""
    import open3d as o3d

    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.sqrt(np.max(np.sum((v - centre) ** 2, axis=1)))) * 1.01
    dirs = fibonacci_directions(config.directions)
    # an orthonormal basis (a, b) perpendicular to each direction
    helper = np.where(np.abs(dirs[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    a = np.cross(dirs, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(dirs, a)
    u = (np.arange(config.grid) + 0.5) / config.grid * 2.0 - 1.0
    uu, vv = (g.ravel() * radius for g in np.meshgrid(u, u, indexing="ij"))
    origins = (
        centre[None, None, :]
        - 2.0 * radius * dirs[:, None, :]
        + uu[None, :, None] * a[:, None, :]
        + vv[None, :, None] * b[:, None, :]
    ).reshape(-1, 3)
    ray_dirs = np.repeat(dirs, len(uu), axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    rays = np.concatenate([origins, ray_dirs], axis=1).astype(np.float32)
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t = hits["t_hit"].numpy()
    prim = hits["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(t)
    face = prim[hit]
    front = np.einsum("ij,ij->i", normals[face], ray_dirs[hit]) < 0
    return np.bincount(face, weights=np.where(front, 1.0, -1.0), minlength=len(f))


def orient_outward(vertices: np.ndarray, faces: np.ndarray, config: OrientConfig = OrientConfig()) -> OrientedMesh:
    """Clean ``vertices`` (V, 3), ``faces`` (F, 3) and orient every patch outward (see module docstring).

    Raises ``ValueError`` when no triangle has a non-zero area.
    """
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - libigl is a declared dependency
        raise ImportError("orienting faces needs libigl (pip install libigl)") from exc

    v, f, removed = clean_mesh(vertices, faces)
    if not len(f):
        raise ValueError("mesh has no non-degenerate triangles")
    f, patch = igl.bfs_orient(f)
    f = np.ascontiguousarray(f, dtype=np.int64)
    patch = np.asarray(patch, dtype=np.int64).reshape(-1)
    n_patches = int(patch.max()) + 1
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted, unnormalised
    votes = np.bincount(patch, weights=_visibility_votes(v, f, normals, config), minlength=n_patches)
    flip = votes < 0
    hidden = votes == 0
    if hidden.any():
        area = 0.5 * np.linalg.norm(normals, axis=1)
        centres = tri.mean(axis=1)
        wsum = np.bincount(patch, weights=area, minlength=n_patches)
        centroid = np.stack(
            [np.bincount(patch, weights=area * centres[:, k], minlength=n_patches) for k in range(3)], axis=1
        ) / np.maximum(wsum, 1e-300)[:, None]
        rel = tri - centroid[patch][:, None, :]
        vol = np.einsum("ij,ij->i", rel[:, 0], np.cross(rel[:, 1], rel[:, 2])) / 6.0
        flip |= hidden & (np.bincount(patch, weights=vol, minlength=n_patches) < 0)
    f = np.where(flip[patch][:, None], f[:, ::-1], f)
    return OrientedMesh(
        vertices=v,
        faces=np.ascontiguousarray(f),
        patches=n_patches,
        flipped_patches=int(flip.sum()),
        hidden_patches=int(hidden.sum()),
        removed_faces=int(removed),
    )
