"""The real points that can hide a vehicle in one scan (written by ``pcgen extract`` as ``occluders/``).

Frames as :mod:`pcgen.extract.crop`: the box frame (x heading, y left, z up, origin the box centre,
metres). Seen from the sensor origin ``o`` in that frame, the vehicle's box grown by ``margin_m``
spans an **angular window**: azimuths (about +z, counter-clockwise from +x) between those of its
footprint corners, elevations between the lowest and highest over the box (the top face at its
nearest or farthest horizontal distance, the bottom face likewise). The occluders of a scan are its
points

- outside the grown box (the vehicle's own points are the sweep);
- nearer to ``o`` than the grown box's farthest corner (a point behind the whole box hides nothing);
- whose direction from ``o`` lies in the window widened by ``window_margin_deg`` on every side (a
  couple of beam spacings: 1 deg is two of the HDL-64E's 0.34-0.51 deg elevation gaps and five of its
  0.18 deg column steps), so that every real point in the footprint of a replayed beam reaching the
  box is kept (replay's footprints reach half a step or spacing past a beam, :mod:`pcgen.occlusion`);
- and, as a cheap first cut made in the scan's own frame, whose direction is within the cone of the
  box's bounding sphere widened by sqrt(2) window margins: every direction to the box lies in that cone
  (the window's corners need not, but no replayed beam reaching the box points there).

Ground points count: a ray that reaches the road before the vehicle is hidden as much as by a car.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pcgen.extract.config import WINDOW_MARGIN_DEG  # stated beside ExtractConfig (numpy-free); re-exported
from pcgen.extract.crop import points_in_box
from pcgen.extract.geometry import transform_points

__all__ = ["WINDOW_MARGIN_DEG", "AngularWindow", "box_window", "select_occluders"]


@dataclass(frozen=True)
class AngularWindow:
    """The directions a box spans from a viewpoint outside its footprint (radians)."""

    centre_az: float
    """Azimuth of the footprint centre; the azimuth bounds are relative to it."""
    az_lo: float
    az_hi: float
    el_lo: float
    el_hi: float
    far: float
    """Distance from the viewpoint to the farthest box corner (the box's units)."""
    full_azimuth: bool
    """The viewpoint is over the footprint: every azimuth is in the window."""


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def box_window(origin: np.ndarray, half: np.ndarray) -> AngularWindow:
    """The window of the axis-aligned box ``[-half, half]`` ((3,), box frame) seen from ``origin`` (3,)."""
    ox, oy, oz = (float(v) for v in origin)
    hx, hy, hz = (float(v) for v in half)
    dx, dy = max(-hx - ox, 0.0, ox - hx), max(-hy - oy, 0.0, oy - hy)
    h_min = float(np.hypot(dx, dy))
    cx, cy = np.array([-hx, hx, hx, -hx]) - ox, np.array([-hy, -hy, hy, hy]) - oy
    h_max = float(np.max(np.hypot(cx, cy)))
    top, bottom = hz - oz, -hz - oz
    el_hi = float(np.arctan2(top, h_min if top > 0 else h_max))
    el_lo = float(np.arctan2(bottom, h_min if bottom < 0 else h_max))
    far = float(np.sqrt(h_max * h_max + max(top * top, bottom * bottom)))
    centre = float(np.arctan2(-oy, -ox))
    if h_min <= 1e-9:
        return AngularWindow(centre, -np.pi, np.pi, el_lo, el_hi, far, True)
    rel = _wrap(np.arctan2(cy, cx) - centre)  # outside the footprint: the box spans < 180 deg, extremes at corners
    return AngularWindow(centre, float(rel.min()), float(rel.max()), el_lo, el_hi, far, False)


def select_occluders(points_sensor: np.ndarray, sensor_from_box: np.ndarray, size_m: tuple[float, float, float],
                     margin_m: float, window_margin_deg: float = WINDOW_MARGIN_DEG) -> np.ndarray:
    """(M, 3) float64 box-frame points (metres) of the scan ``points_sensor`` (N, 3, sensor frame) that can
    hide the box ``sensor_from_box`` (4, 4) of ``size_m`` (l, w, h) grown by ``margin_m`` (module docstring),
    in scan order."""
    pts = np.asarray(points_sensor, dtype=np.float64).reshape(-1, 3)
    box_from_sensor = np.linalg.inv(sensor_from_box)
    origin = box_from_sensor[:3, 3]
    half = np.asarray(size_m, dtype=np.float64) / 2.0 + margin_m
    window = box_window(origin, half)
    # Cheap first cut in the sensor frame, rigid-invariant (distances and angles are the same in the box
    # frame, up to KITTI's slightly non-rigid calibration chain: allow 1 %): nearer than the farthest
    # corner, and inside the cone around the box centre that holds the box's bounding sphere widened by
    # sqrt(2) margins (a direction off the box's directions by the margin in azimuth and in elevation is
    # at most that far from them).
    m = np.deg2rad(window_margin_deg)
    r2 = np.einsum("ij,ij->i", pts, pts)
    keep = r2 <= (1.01 * window.far) ** 2
    centre = np.asarray(sensor_from_box[:3, 3], dtype=np.float64)
    reach, dist_c = 1.01 * float(np.linalg.norm(half)), float(np.linalg.norm(centre))
    if dist_c > reach:
        cone = float(np.arcsin(reach / dist_c)) + np.sqrt(2.0) * m + 1e-6
        if cone < np.pi:
            keep &= pts @ centre >= np.sqrt(r2) * dist_c * np.cos(cone)
    near = np.flatnonzero(keep)
    local = transform_points(box_from_sensor, pts[near])
    d = local - origin[None]
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    keep = (dist < window.far) & ~points_in_box(local, size_m, margin_m)
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    keep &= (el >= window.el_lo - m) & (el <= window.el_hi + m)
    if not window.full_azimuth:
        rel = _wrap(np.arctan2(d[:, 1], d[:, 0]) - window.centre_az)
        keep &= (rel >= window.az_lo - m) & (rel <= window.az_hi + m)
    return local[keep]
