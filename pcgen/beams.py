"""Beam geometry of a spinning LiDAR and the window of beams that can reach a box.

Sensor frame = canonical vehicle frame translated to the sensor origin (the sensor spins about
+z). Beam (ring i, column j) points at inclination ``inclinations_deg[i]`` and azimuth
``phase_deg + j * 360 / columns`` (counter-clockwise from +x).
"""

from __future__ import annotations

import numpy as np

from pcgen.lidar import LidarConfig

__all__ = ["beam_directions", "column_azimuths_rad", "visible_window", "subray_offsets"]

_EPS = 1e-7


def column_azimuths_rad(lidar: LidarConfig, phase_deg: float, columns: np.ndarray) -> np.ndarray:
    """(C,) azimuths of the given column indices, radians; one formula for full and culled sweeps."""
    return np.deg2rad(phase_deg + columns.astype(np.float64) * (360.0 / lidar.columns))


def beam_directions(lidar: LidarConfig, phase_deg: float, rings: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(R*C, 3) float64 unit directions, ring-major: row ``i * C + j`` is (rings[i], columns[j])."""
    incl = np.deg2rad(np.asarray(lidar.inclinations_deg, dtype=np.float64)[rings])
    az = column_azimuths_rad(lidar, phase_deg, columns)
    ci, si = np.cos(incl)[:, None], np.sin(incl)[:, None]
    d = np.empty((len(rings), len(columns), 3))
    d[..., 0] = ci * np.cos(az)[None]
    d[..., 1] = ci * np.sin(az)[None]
    d[..., 2] = si
    return d.reshape(-1, 3)


def _wrap(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def visible_window(
    lidar: LidarConfig, origin: np.ndarray, phase_deg: float, bounds: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rings and columns whose beams can reach the axis-aligned box ``bounds`` ((2, 3): min, max).

    Conservative: every beam (and every FPA sub-ray inside its divergence cone) that could hit
    anything inside the box is included, so casting only this window gives exactly the hits of the
    full sweep. Returns sorted ``rings`` (R,) and ``columns`` (C,) index arrays.
    """
    ox, oy, oz = (float(v) for v in origin)
    (x0, y0, z0), (x1, y1, z1) = np.asarray(bounds, dtype=np.float64)
    half_div = 0.5e-3 * lidar.beam_divergence_mrad
    incl = np.deg2rad(np.asarray(lidar.inclinations_deg, dtype=np.float64))

    # Horizontal distances from the sensor to the box footprint.
    dx = max(x0 - ox, 0.0, ox - x1)
    dy = max(y0 - oy, 0.0, oy - y1)
    h_min = float(np.hypot(dx, dy))
    cx = np.array([x0, x1, x1, x0]) - ox
    cy = np.array([y0, y0, y1, y1]) - oy
    h_max = float(np.max(np.hypot(cx, cy)))

    # Elevation bounds: the extreme elevation over the box is reached on its top or bottom face at
    # the nearest or farthest horizontal distance.
    top, bottom = z1 - oz, z0 - oz
    e_hi = np.arctan2(top, h_min if top > 0 else h_max)
    e_lo = np.arctan2(bottom, h_min if bottom < 0 else h_max)
    margin = half_div + 1e-6
    rings = np.flatnonzero((incl >= e_lo - margin) & (incl <= e_hi + margin))

    all_columns = np.arange(lidar.columns)
    if h_min <= _EPS or len(rings) == 0:
        return rings, (all_columns if len(rings) else all_columns[:0])
    # The sensor is outside the footprint, so the box spans less than 180 deg of azimuth and its
    # extreme azimuths are at footprint corners.
    centre = np.arctan2(0.5 * (y0 + y1) - oy, 0.5 * (x0 + x1) - ox)
    rel = _wrap(np.arctan2(cy, cx) - centre)
    cos_incl = max(float(np.min(np.cos(incl[rings]))), 1e-3)
    az_margin = np.deg2rad(lidar.azimuth_step_deg) + half_div / cos_incl + 1e-6
    lo, hi = float(rel.min()) - az_margin, float(rel.max()) + az_margin
    if hi - lo >= 2.0 * np.pi:
        return rings, all_columns
    # Columns j with phase + j * step inside [centre + lo, centre + hi], one extra on each side
    # against rounding (extra beams only cost a cast; a missing one would change the output).
    step = np.deg2rad(lidar.azimuth_step_deg)
    phase = np.deg2rad(phase_deg)
    first = int(np.floor((centre + lo - phase) / step)) - 1
    last = int(np.ceil((centre + hi - phase) / step)) + 1
    if last - first + 1 >= lidar.columns:
        return rings, all_columns
    columns = np.sort(np.arange(first, last + 1) % lidar.columns)  # distinct (fewer than `columns`): np.unique's values
    return rings, columns


def subray_offsets(k: int) -> np.ndarray:
    """(k, 2) fixed sub-ray offsets inside the unit disk (sunflower pattern; k = 1: the centre)."""
    if k == 1:
        return np.zeros((1, 2))
    i = np.arange(k, dtype=np.float64)
    radius = np.sqrt((i + 0.5) / k)
    angle = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
