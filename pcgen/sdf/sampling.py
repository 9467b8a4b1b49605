"""Where the SDF of a mesh is sampled: DeepSDF's near-surface + uniform protocol (docs/method.md section 4).

DeepSDF draws about 500k query points per mesh: 47/50 (94 %) near the surface -- area-weighted
surface points moved by isotropic Gaussian noise, half with variance 0.005 and half with variance
0.0005 -- and 3/50 (6 %) uniformly in the bounding cube. Its variances are in the units of its own
normalisation, the *unit sphere*: the mesh is centred at its bounding-box centre and divided by
1.03 x its farthest vertex distance from that centre.

Unit conversion (our choice): the canonical frame (x forward, y left, z up, bounding-box centre at
the origin, largest half-extent 1) has the same centre, so one DeepSDF unit is
``s = 1.03 * max_i |v_i|`` canonical units -- about 1.13-1.20 for a car, whose farthest vertex is a
bumper corner at distance sqrt(1 + w^2 + h^2). The noise standard deviations are therefore
``sqrt(variance) * s`` per mesh: about 0.08 and 0.026 canonical units (18 and 6 cm on a 4.5 m car).
This reproduces DeepSDF's sampling of a mesh exactly, whatever its proportions.

Uniform samples fill the cube ``[-b, b]^3`` with ``b = 1.05`` by default (DeepSDF: its unit cube;
ours is the canonical extraction cube [-1, 1]^3 plus a 5 % margin). Near-surface samples that the
noise pushes out of that cube are redrawn, so every sample lies in ``[-b, b]^3`` (which the
validator checks) and the counts are exact; only the far tails beyond the front and rear bumpers
are lost, where DeepSDF's clamped loss (delta = 0.1) sees a constant anyway.

Samples are stored in blocks, in this order: ``n_coarse`` (variance 0.005), ``n_fine`` (variance
0.0005), ``n_uniform``; see :func:`split_counts`. All randomness comes from ``rng`` (the job passes
:func:`pcgen.seeding.instance_rng` of ``(seed, instance_id, "sdf")``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.sdf.config import SamplingConfig  # re-exported: numpy-free, for the command line

__all__ = ["SamplingConfig", "SampleCounts", "SamplePoints", "split_counts", "deepsdf_unit", "sample_surface", "sample_points"]

_MAX_REDRAWS = 64


@dataclass(frozen=True)
class SampleCounts:
    """How many samples of each kind one mesh gets."""

    coarse: int
    """Near-surface samples with the larger variance (first block)."""
    fine: int
    """Near-surface samples with the smaller variance (second block)."""
    uniform: int
    """Uniform samples in the cube (last block)."""

    @property
    def total(self) -> int:
        return self.coarse + self.fine + self.uniform


@dataclass(frozen=True)
class SamplePoints:
    """The query points of one mesh."""

    xyz: np.ndarray
    """(N, 3) float32 query points, canonical frame, blocks coarse | fine | uniform."""
    counts: SampleCounts
    """Block sizes."""
    sigmas: tuple[float, float]
    """Noise standard deviations used, canonical units (coarse, fine)."""


def split_counts(config: SamplingConfig) -> SampleCounts:
    """Block sizes: ``round(N * near_fraction)`` near samples, split in half (coarse gets the odd one)."""
    n_near = int(round(config.num_samples * config.near_fraction))
    fine = n_near // 2
    return SampleCounts(coarse=n_near - fine, fine=fine, uniform=config.num_samples - n_near)


def deepsdf_unit(vertices: np.ndarray, buffer: float = 1.03) -> float:
    """Canonical units per DeepSDF unit-sphere unit: ``buffer * max |v|`` of (V, 3) canonical vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    return float(buffer * np.sqrt(np.max(np.einsum("ij,ij->i", v, v))))


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 points uniform over the surface (area-weighted triangle, uniform barycentric).

    ``vertices`` (V, 3), ``faces`` (F, 3); every triangle counts, interior parts included.
    """
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    if not cdf[-1] > 0:
        raise ValueError("mesh has zero surface area")
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(cdf) - 1)
    r = rng.random((n, 2))
    su = np.sqrt(r[:, 0:1])
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    return (1.0 - su) * a + su * (1.0 - r[:, 1:2]) * b + su * r[:, 1:2] * c


def sample_points(vertices: np.ndarray, faces: np.ndarray, config: SamplingConfig, rng: np.random.Generator) -> SamplePoints:
    """Draw the query points of one canonical-frame mesh (``vertices`` (V, 3), ``faces`` (F, 3)).

    Returns float32 points (the stored precision; distances are computed at exactly these points).
    """
    counts = split_counts(config)
    unit = deepsdf_unit(vertices, config.unit_sphere_buffer)
    sigmas = tuple(float(np.sqrt(v) * unit) for v in config.variances)
    b = float(config.bound)
    blocks = []
    for n, sigma in ((counts.coarse, sigmas[0]), (counts.fine, sigmas[1])):
        pts = np.empty((n, 3), dtype=np.float32)
        todo = np.arange(n)
        for _ in range(_MAX_REDRAWS):
            if not todo.size:
                break
            cand = sample_surface(vertices, faces, todo.size, rng) + rng.normal(0.0, sigma, (todo.size, 3))
            cand = cand.astype(np.float32)
            pts[todo] = cand
            todo = todo[(np.abs(cand) > b).any(axis=1)]
        if todo.size:  # practically never: clamp the last stragglers onto the cube
            pts[todo] = np.clip(pts[todo], -b, b)
        blocks.append(pts)
    uniform = rng.uniform(-b, b, (counts.uniform, 3)).astype(np.float32)
    blocks.append(np.clip(uniform, -b, b))
    return SamplePoints(xyz=np.concatenate(blocks, axis=0), counts=counts, sigmas=sigmas)
