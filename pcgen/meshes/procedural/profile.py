"""Body outline: side profile, plan view and end rounding, and the loft stations.

Everything here is in the *build frame* (metres): ``x`` in ``[0, length]`` with the rear
bumper at ``x = 0``, ``z`` up from the ground plane; half-widths are measured from the
centre line ``y = 0``.
"""

from __future__ import annotations

import math

import numpy as np

from pcgen.meshes.procedural.constants import (
    _CHIN_RADIUS,
    _FINE_STEP,
    _FRONT_TAPER,
    _PLAN_BULGE,
    _PROFILE_FILLETS,
    _REAR_TAPER,
    _ROOF_FRONT_DIP,
    _STATION_SPACING,
)
from pcgen.meshes.procedural.params import VehicleParams

def _fillet_polyline(points: np.ndarray, radii: np.ndarray, n_arc: int = 12) -> np.ndarray:
    """Blend the interior corners of a 2-D polyline with quadratic Bezier curves.

    ``points``: (P, 2) vertices; ``radii``: (P,) blend half-length at each vertex (ends and
    zero entries are kept sharp).  Each blend starts and ends at most 45 % along the adjacent
    segments, so the output is a (Q, 2) polyline whose x stays strictly increasing whenever
    the input's does.
    """
    out = [points[0]]
    t = np.linspace(0.0, 1.0, n_arc)[:, None]
    for i in range(1, len(points) - 1):
        prev, here, nxt = points[i - 1], points[i], points[i + 1]
        l_in = float(np.linalg.norm(here - prev))
        l_out = float(np.linalg.norm(nxt - here))
        d = min(float(radii[i]), 0.45 * l_in, 0.45 * l_out)
        if d <= 1e-6:
            out.append(here)
            continue
        a = here - (here - prev) * (d / l_in)
        b = here + (nxt - here) * (d / l_out)
        out.extend((1 - t) ** 2 * a + 2 * (1 - t) * t * here + t**2 * b)
    out.append(points[-1])
    return np.asarray(out, dtype=np.float64)


def _top_profile(p: VehicleParams) -> np.ndarray:
    """Dense side profile of the body's centre line, (Q, 2) array of (x, z), x increasing.

    Segments from rear to front: boot lid (or bed rail), rear glass, roof, windscreen, bonnet.
    The heights are rescaled so that the highest point equals ``p.height`` exactly.
    """
    deck_r, roof_rear_r, roof_front_r, cowl_r = _PROFILE_FILLETS[p.body_type]
    length, height = p.length, p.height
    x_deck = p.boot_length
    x_roof_rear = x_deck + p.rear_window_run
    x_cowl = length - p.bonnet_length
    x_roof_front = x_cowl - p.windscreen_run
    x_peak = x_roof_front - 0.35 * (x_roof_front - x_roof_rear)
    pts = [
        (0.0, p.boot_height - p.boot_drop, 0.0),
        (x_deck, p.boot_height, deck_r),
        (x_roof_rear, height - p.roof_drop, roof_rear_r),
        (x_peak, height, 0.6 * (x_roof_front - x_roof_rear)),
        (x_roof_front, height - _ROOF_FRONT_DIP, roof_front_r),
        (x_cowl, p.bonnet_height_rear, cowl_r),
    ]
    # Bonnet: steep near the nose, flat towards the cowl.
    rise = p.bonnet_height_rear - p.bonnet_height_front
    for s in np.linspace(1.0, 0.0, 8)[1:-1]:
        pts.append((length - p.bonnet_length * s, p.bonnet_height_front + rise * (2 * s - s * s), 0.0))
    pts.append((length, p.bonnet_height_front, 0.0))
    arr = np.asarray(pts, dtype=np.float64)
    if np.any(np.diff(arr[:, 0]) <= 0.0):
        raise ValueError(f"inconsistent side profile for {p.body_type}: stations {arr[:, 0]}")
    prof = _fillet_polyline(arr[:, :2], arr[:, 2])
    prof[:, 1] *= height / prof[:, 1].max()
    return prof


def _round_off(radius: float, dist: np.ndarray) -> np.ndarray:
    """Inset of a circular fillet of ``radius`` at distance ``dist`` from the end face, (N,)."""
    d = np.clip(dist, 0.0, radius)
    return radius - np.sqrt(np.maximum(radius * radius - (radius - d) ** 2, 0.0))


def _axles(p: VehicleParams) -> tuple[float, float]:
    """Build-frame x of the rear and front axles."""
    x_front = p.length - p.front_overhang
    return x_front - p.wheelbase, x_front


def _outline(p: VehicleParams, profile: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body outline at build-frame stations ``x`` (N,).

    Returns ``(z_bot, z_top, half_width)``, each (N,): underside height, centre-line top
    height and belt-line half-width, all including the rounding of both ends.
    """
    x_rear, x_front = _axles(p)
    gc = p.ground_clearance
    d_front = p.length - x
    z_top = np.interp(x, profile[:, 0], profile[:, 1])
    z_top = z_top - _round_off(p.nose_radius, d_front) - _round_off(p.tail_radius, x)

    u_f = np.clip((x - x_front) / max(p.length - x_front, 1e-6), 0.0, 1.0)
    u_r = np.clip((x_rear - x) / max(x_rear, 1e-6), 0.0, 1.0)
    # u * sqrt(u), not u**1.5: numpy's power differs in the last bits between its AVX512 and other
    # code paths, and so would every mesh; sqrt and products are correctly rounded on every CPU.
    z_bot = gc + (p.front_underside_height - gc) * (u_f * np.sqrt(u_f)) + (p.rear_underside_height - gc) * (u_r * np.sqrt(u_r))
    z_bot = z_bot + _round_off(_CHIN_RADIUS, d_front) + _round_off(_CHIN_RADIUS, x)

    # Gently curved everywhere in plan view (widest at mid-wheelbase): no side strip of the
    # loft is exactly planar, so the booleans never re-triangulate long coplanar polygons.
    s_mid = (x - 0.5 * (x_rear + x_front)) / (0.5 * p.wheelbase)
    half = 0.5 * p.width * (1.0 - _PLAN_BULGE * s_mid**2 - _FRONT_TAPER * u_f**2 - _REAR_TAPER * u_r**2)
    half = half - _round_off(p.front_corner_radius, d_front) - _round_off(p.rear_corner_radius, x)
    return z_bot, z_top, half


def _stations(p: VehicleParams, profile: np.ndarray) -> np.ndarray:
    """Loft stations (S,) in build-frame x, from 0 to ``length``, equally spaced in outline arc length."""
    n_fine = int(math.ceil(p.length / _FINE_STEP)) + 1
    xf = np.linspace(0.0, p.length, n_fine)
    z_bot, z_top, half = _outline(p, profile, xf)
    step = np.sqrt(np.diff(xf) ** 2 + np.diff(z_top) ** 2 + np.diff(z_bot) ** 2 + np.diff(half) ** 2)
    arc = np.concatenate(([0.0], np.cumsum(step)))
    n_seg = max(40, int(round(arc[-1] / _STATION_SPACING)))
    return np.interp(np.linspace(0.0, arc[-1], n_seg + 1), arc, xf)
