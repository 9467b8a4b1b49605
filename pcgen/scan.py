"""One LiDAR sweep of a mesh: beams -> (culled) casting -> First Peak Averaging -> noise and drop.

Points, ranges and the sensor origin are in the canonical vehicle frame and canonical units; the
``metres_per_unit`` factor converts the sensor's metric parameters (max range, noise, FPA gap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.beams import beam_directions, subray_offsets, visible_window
from pcgen.lidar import LidarConfig
from pcgen.raycast import RayCaster

__all__ = ["SweepPoints", "scan_sweep", "first_peak_average", "INTENSITY_REF_RANGE_M"]

INTENSITY_REF_RANGE_M = 30.0
"""Range at which the intensity proxy of a head-on return falls to one half."""


@dataclass(frozen=True)
class SweepPoints:
    """The returns of one sweep, ordered by (ring, column)."""

    points: np.ndarray
    """(N, 3) float32 return positions, canonical frame."""
    ring: np.ndarray
    """(N,) int16 beam index into the sensor's inclinations."""
    column: np.ndarray
    """(N,) int32 azimuth column index."""
    return_range: np.ndarray
    """(N,) float32 distance from the sensor origin, canonical units."""
    incidence_deg: np.ndarray
    """(N,) float32 angle between the beam and the surface normal, degrees in [0, 90]."""
    intensity: np.ndarray
    """(N,) float32 intensity proxy in (0, 1]: cos(incidence) / (1 + (range_m / 30 m)^2)."""
    rays_cast: int
    """Number of (sub-)rays sent to the caster."""

    def __len__(self) -> int:
        return len(self.points)


def _subray_directions(d: np.ndarray, k: int, half_angle: float) -> np.ndarray:
    """(M, 3) central directions -> (M, k, 3) unit sub-ray directions inside the cone."""
    if k == 1 or half_angle == 0.0:
        return np.repeat(d[:, None, :], k, axis=1)
    up = np.array([0.0, 0.0, 1.0])
    u = np.cross(up, d)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    v = np.cross(d, u)
    off = subray_offsets(k) * np.tan(half_angle)  # (k, 2)
    s = d[:, None, :] + off[None, :, 0:1] * u[:, None, :] + off[None, :, 1:2] * v[:, None, :]
    return s / np.linalg.norm(s, axis=2, keepdims=True)


def first_peak_average(
    origin: np.ndarray, directions: np.ndarray, t: np.ndarray, normals: np.ndarray, gap: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge the K sub-ray hits of M beams into one return each (PCGen's FPA).

    directions (M, K, 3), t (M, K) with ``inf`` for misses, normals (M, K, 3). The return is the
    mean of the sub-ray hit points within ``gap`` of the nearest one; returns behind the first peak
    are ignored. Returns ``hit`` (M,) bool, ``points`` (M, 3) and ``normal`` (M, 3) of the nearest
    sub-ray hit (rows where ``hit`` is false are undefined).
    """
    nearest = np.argmin(t, axis=1)
    rows = np.arange(len(t))
    t_min = t[rows, nearest]
    hit = np.isfinite(t_min)
    in_peak = np.isfinite(t) & (t <= (t_min + gap)[:, None])
    t_safe = np.where(in_peak, t, 0.0)
    p = origin[None, None, :] + directions * t_safe[..., None]
    count = np.maximum(in_peak.sum(axis=1), 1)
    points = (p * in_peak[..., None]).sum(axis=1) / count[:, None]
    return hit, points, normals[rows, nearest]


def scan_sweep(
    caster: RayCaster,
    lidar: LidarConfig,
    origin: np.ndarray,
    phase_deg: float,
    metres_per_unit: float,
    rng: np.random.Generator | None = None,
    bounds: np.ndarray | None = None,
) -> SweepPoints:
    """Scan the caster's mesh from ``origin`` (3,) with the sensor's columns rotated by ``phase_deg``.

    ``bounds`` (2, 3) is the mesh's bounding box: only beams that can reach it are cast (the
    result is identical to the full sweep, ``bounds=None``). ``rng`` drives range noise and ray drop
    (None: exact geometry). Random numbers are drawn per return in (ring, column) order, so culled
    and full sweeps stay identical with noise on.
    """
    origin = np.asarray(origin, dtype=np.float64)
    if bounds is None:
        rings, columns = np.arange(lidar.beams), np.arange(lidar.columns)
    else:
        rings, columns = visible_window(lidar, origin, phase_deg, bounds)
    k = lidar.fpa_subrays
    d = beam_directions(lidar, phase_deg, rings, columns)
    m = len(d)
    if m == 0:
        return _empty(0)
    if k == 1:
        hits = caster.cast(np.broadcast_to(origin, d.shape), d)
        hit = hits.hit
        t = hits.t[hit]
        points = origin[None] + d[hit] * t[:, None]
        normal = hits.normal[hit]
    else:
        sub = _subray_directions(d, k, 0.5e-3 * lidar.beam_divergence_mrad)
        flat = sub.reshape(-1, 3)
        hits = caster.cast(np.broadcast_to(origin, flat.shape), flat)
        hit, points, normal = first_peak_average(
            origin, sub, hits.t.reshape(m, k), hits.normal.reshape(m, k, 3), lidar.fpa_gap_m / metres_per_unit
        )
        points, normal = points[hit], normal[hit]
    beam_dir = d[hit]
    idx = np.flatnonzero(hit)
    ring = rings[idx // len(columns)]
    column = columns[idx % len(columns)]

    offset = points - origin[None]
    rng_units = np.linalg.norm(offset, axis=1)
    keep = rng_units * metres_per_unit <= lidar.max_range_m
    beam_dir, points, normal, ring, column, rng_units = (
        a[keep] for a in (beam_dir, points, normal, ring, column, rng_units)
    )
    cos_inc = np.clip(np.abs(np.einsum("ij,ij->i", beam_dir, normal)), 0.0, 1.0)
    incidence = np.rad2deg(np.arccos(cos_inc))

    if rng is not None:
        noise = rng.standard_normal(len(points)) * (lidar.range_noise_m / metres_per_unit)
        u = rng.random(len(points))
        if lidar.range_noise_m > 0:
            unit = offset[keep] / np.maximum(rng_units, 1e-12)[:, None]
            rng_units = np.maximum(rng_units + noise, 0.0)
            points = origin[None] + unit * rng_units[:, None]
        if not lidar.drop.is_off:
            kept = u < lidar.drop.keep_probability(incidence, rng_units * metres_per_unit, lidar.max_range_m)
            points, ring, column, rng_units, incidence, cos_inc = (
                a[kept] for a in (points, ring, column, rng_units, incidence, cos_inc)
            )
    range_m = rng_units * metres_per_unit
    intensity = cos_inc / (1.0 + (range_m / INTENSITY_REF_RANGE_M) ** 2)
    return SweepPoints(
        points=points.astype(np.float32),
        ring=ring.astype(np.int16),
        column=column.astype(np.int32),
        return_range=rng_units.astype(np.float32),
        incidence_deg=incidence.astype(np.float32),
        intensity=intensity.astype(np.float32),
        rays_cast=m * k,
    )


def _empty(rays: int) -> SweepPoints:
    f = np.empty(0, dtype=np.float32)
    return SweepPoints(np.empty((0, 3), np.float32), np.empty(0, np.int16), np.empty(0, np.int32), f, f, f, rays)
