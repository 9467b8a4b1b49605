"""One LiDAR sweep of a mesh: beams -> (culled) casting -> First Peak Averaging -> noise -> occlusion -> drop.

Occlusion (a ``Hider``, for pose replay) and drop remove returns after every return's random numbers are
drawn; for the parametric drop the order of the two does not matter, the learned drop
(:mod:`pcgen.lidar.learned_drop`) counts hidden beams as missing neighbours.

Points, ranges and the sensor origin are in the canonical vehicle frame and canonical units; the
``metres_per_unit`` factor converts the sensor's metric parameters (max range, noise, FPA gap).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pcgen.beams import beam_directions, subray_offsets, visible_window
from pcgen.lidar import LidarConfig
from pcgen.lidar.learned_drop import ray_features
from pcgen.raycast import RayCaster

Hider = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``hider(ring (N,), column (N,), return_range (N,) float32 canonical units) -> (N,) bool``: the returns of a
sweep that something outside the mesh hides (:mod:`pcgen.occlusion`, for pose replay)."""

__all__ = ["SweepPoints", "scan_sweep", "scan_sweeps", "first_peak_average", "INTENSITY_REF_RANGE_M"]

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
    hidden: int = 0
    """Returns removed because the sweep's hider hid them (and the drop would have kept them)."""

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
    return scan_sweeps(caster, lidar, [origin], [phase_deg], metres_per_unit, [rng], bounds)[0]


def scan_sweeps(
    caster: RayCaster,
    lidar: LidarConfig,
    origins: list[np.ndarray],
    phases_deg: list[float],
    metres_per_unit: float,
    rngs: list[np.random.Generator | None],
    bounds: np.ndarray | None = None,
    *,
    box: np.ndarray | None = None,
    hiders: list[Hider | None] | None = None,
) -> list[SweepPoints]:
    """Several sweeps of one mesh with a single call to the caster (see :func:`scan_sweep`).

    ``box`` (2, 3) is the mesh's bounding box for the learned drop's height feature (default ``bounds``;
    a sensor with ``[drop.learned]`` needs one of them). ``hiders`` (one per sweep, or None) remove the
    returns something else hides: after noise, and before the learned drop's neighbour feature is taken
    (a hidden beam is no neighbour); the random numbers of every return are drawn first, so the returns
    that are not hidden keep their draws.
    """
    k = lidar.fpa_subrays
    half_div = 0.5e-3 * lidar.beam_divergence_mrad
    plans, ray_o, ray_d = [], [], []
    for origin, phase in zip(origins, phases_deg):
        origin = np.asarray(origin, dtype=np.float64)
        if bounds is None:
            rings, columns = np.arange(lidar.beams), np.arange(lidar.columns)
        else:
            rings, columns = visible_window(lidar, origin, phase, bounds)
        d = beam_directions(lidar, phase, rings, columns)
        sub = d[:, None, :] if k == 1 else _subray_directions(d, k, half_div)
        plans.append((origin, rings, columns, d, sub))
        ray_d.append(sub.reshape(-1, 3))
        ray_o.append(np.broadcast_to(origin, (len(d) * k, 3)))
    box = bounds if box is None else box
    if lidar.drop.learned is not None and box is None:
        raise ValueError(f"sensor {lidar.name}: its learned drop needs the mesh's bounding box (pass box=)")
    hiders = [None] * len(plans) if hiders is None else hiders
    hits = caster.cast(np.concatenate(ray_o), np.concatenate(ray_d))
    out, start = [], 0
    for (origin, rings, columns, d, sub), rng, hider in zip(plans, rngs, hiders):
        m = len(d)
        t = hits.t[start : start + m * k].reshape(m, k)
        normals = hits.normal[start : start + m * k].reshape(m, k, 3)
        start += m * k
        out.append(_finish(lidar, origin, rings, columns, d, sub, t, normals, metres_per_unit, rng, box, hider))
    return out


def _finish(
    lidar: LidarConfig,
    origin: np.ndarray,
    rings: np.ndarray,
    columns: np.ndarray,
    d: np.ndarray,
    sub: np.ndarray,
    t: np.ndarray,
    normals: np.ndarray,
    metres_per_unit: float,
    rng: np.random.Generator | None,
    box: np.ndarray | None = None,
    hider: Hider | None = None,
) -> SweepPoints:
    """Hits of one sweep's M beams (t (M, K), normals (M, K, 3)) -> its returns."""
    # Rows are selected with np.take on index arrays: the same values as boolean indexing, faster.
    m, k = t.shape
    if k == 1:
        idx = np.flatnonzero(np.isfinite(t[:, 0]))
        rng_units = np.take(t[:, 0], idx)
        beam_dir = np.take(d, idx, axis=0)
        points = origin[None] + beam_dir * rng_units[:, None]
        normal = np.take(normals[:, 0], idx, axis=0)
    else:
        hit, points, normal = first_peak_average(origin, sub, t, normals, lidar.fpa_gap_m / metres_per_unit)
        idx = np.flatnonzero(hit)
        points, normal = np.take(points, idx, axis=0), np.take(normal, idx, axis=0)
        rng_units = np.sqrt(np.einsum("ij,ij->i", points - origin[None], points - origin[None]))
        beam_dir = np.take(d, idx, axis=0)
    ring = rings[idx // len(columns)]
    column = columns[idx % len(columns)]

    keep = rng_units * metres_per_unit <= lidar.max_range_m
    if not keep.all():
        beam_dir, points, normal, ring, column, rng_units = _rows(np.flatnonzero(keep), beam_dir, points, normal, ring,
                                                                  column, rng_units)
    cos_inc = np.minimum(np.abs(np.einsum("ij,ij->i", beam_dir, normal)), 1.0)

    incidence, keep, hidden = None, None, None
    if rng is not None:
        noise = rng.standard_normal(len(points))
        u = rng.random(len(points))
        if lidar.range_noise_m > 0:
            unit = (points - origin[None]) / np.maximum(rng_units, 1e-12)[:, None]
            rng_units = np.maximum(rng_units + noise * (lidar.range_noise_m / metres_per_unit), 0.0)
            points = origin[None] + unit * rng_units[:, None]
    if hider is not None and len(points):
        hidden = np.asarray(hider(ring, column, rng_units.astype(np.float32)), bool)
    if rng is not None and not lidar.drop.is_off:
        incidence = np.rad2deg(np.arccos(cos_inc))
        p = lidar.drop.keep_probability(incidence, rng_units * metres_per_unit, lidar.max_range_m)
        if lidar.drop.learned is not None:
            visible = np.ones(len(points), bool) if hidden is None else ~hidden
            features = ray_features(ring, column, lidar.columns, lidar.inclinations_deg, rng_units * metres_per_unit,
                                    cos_inc, points[:, 2], (box[0][2], box[1][2]), visible)
            p = p * lidar.drop.learned.keep_probability(features)
        keep = u < p
    hidden_count = 0
    if hidden is not None and hidden.any():
        hidden_count = int(np.count_nonzero(hidden if keep is None else hidden & keep))
        keep = ~hidden if keep is None else keep & ~hidden
    if keep is not None:
        points, ring, column, rng_units, cos_inc = _rows(np.flatnonzero(keep), points, ring, column, rng_units, cos_inc)
        if incidence is not None:
            incidence = np.take(incidence, np.flatnonzero(keep))
    range_m = rng_units * metres_per_unit
    intensity = cos_inc / (1.0 + (range_m / INTENSITY_REF_RANGE_M) ** 2)
    return SweepPoints(
        points=points.astype(np.float32),
        ring=ring.astype(np.int16),
        column=column.astype(np.int32),
        return_range=rng_units.astype(np.float32),
        incidence_deg=(np.rad2deg(np.arccos(cos_inc)) if incidence is None else incidence).astype(np.float32),
        intensity=intensity.astype(np.float32),
        rays_cast=m * k,
        hidden=hidden_count,
    )


def _rows(index: np.ndarray, *arrays: np.ndarray) -> list[np.ndarray]:
    """The rows ``index`` (sorted) of each array."""
    return [np.take(a, index, axis=0) for a in arrays]
