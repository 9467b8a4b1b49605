"""Deterministic, parametric passenger-car body meshes.

This module is the embedded default data set of the virtual LiDAR toolkit: since no data can
be downloaded, these meshes stand in for ShapeNet cars when rendering LiDAR sweeps and when
computing SDF training samples.  Six body types are generated (:data:`BODY_TYPES`); every
continuous parameter is drawn from type-specific ranges with ``np.random.default_rng([seed,
index])``, so the same ``(index, seed)`` always yields the same vehicle, bit for bit.

Construction (all lengths in metres)
------------------------------------
1. A *side profile* ``z_top(x)`` (rear bumper at ``x = 0``, front bumper at ``x = length``)
   is built from bonnet, windscreen, roof, rear-window and boot/bed segments whose corners are
   blended with quadratic Bezier fillets.  The underside ``z_bot(x)`` sits at the ground
   clearance between the axles and rises towards both bumpers; the plan-view half-width
   ``w(x)`` is widest at mid-wheelbase and tapers slightly towards the ends.  Both ends are
   rounded with circular fillets in plan view (corner radius), at the top (nose / tail edge)
   and at the bottom (chin).
2. The body is *lofted* along ``x``: each station carries one closed cross-section ring in the
   ``(y, z)`` plane -- a rounded box whose side follows ``w(x) * shape(z)``, where ``shape``
   tucks the sill in slightly and applies tumblehome above the belt line (shoulder crease).
   Stations are spaced by arc length of the outline so steep segments get enough of them.
   The two end rings are closed with planar fans.
3. `manifold3d` booleans subtract the wheel wells (cylinders covering only the outer part of
   the body, so each side gets a well, not a tunnel), subtract the cargo bed of a pickup (a box
   minus the wheel-house humps, leaving walls, a floor and a tailgate) and add four revolved
   tyres (tread, rounded shoulders, recessed rims) plus short axle stubs that tie each wheel
   to the body, so the result is one closed, manifold, outward-oriented solid.
4. The few near-degenerate sliver triangles the booleans leave are repaired by edge collapses
   and flips, and the arrays are put into a canonical order (vertices sorted by position).

Output frame: x forward (front at +x), y left, z up; the ground plane is ``z = 0`` (tyre
bottoms touch it exactly), and the bounding-box centre has ``x = y = 0``.

manifold3d booleans were checked to be deterministic (same input -> byte-identical output,
across repeated calls, concurrent threads and fresh processes); the canonical ordering makes
the result independent of the order in which a parallel boolean emits triangles, and
``tests/test_procedural.py`` guards the byte identity.  A typical vehicle has ~19-24k
triangles and builds in ~0.1 s on one CPU core.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import manifold3d
import numpy as np
import trimesh

__all__ = [
    "BODY_TYPES",
    "VehicleParams",
    "sample_vehicle_params",
    "build_vehicle_mesh",
    "procedural_instance_id",
    "procedural_vehicle",
]

logger = logging.getLogger(__name__)

BODY_TYPES: tuple[str, ...] = ("sedan", "hatchback", "wagon", "suv", "pickup", "van")

# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VehicleParams:
    """Complete, metric description of one procedural vehicle (lengths in metres).

    Longitudinal positions quoted below are measured in the *build frame* whose ``x`` runs
    from the rear bumper (``x = 0``) to the front bumper (``x = length``); heights ``z`` are
    above the ground plane.  The roof length is derived (:attr:`roof_length`).
    """

    body_type: str
    """Body style, one of :data:`BODY_TYPES`."""
    length: float
    """Overall length, bumper to bumper."""
    width: float
    """Overall body width (mirrors omitted)."""
    height: float
    """Overall height, ground to highest point of the roof."""
    wheelbase: float
    """Distance between the front and rear axles."""
    wheel_radius: float
    """Outer tyre radius; the axle height equals this value."""
    wheel_width: float
    """Tyre section width."""
    ground_clearance: float
    """Height of the flat underbody between the axles."""
    front_overhang_ratio: float
    """Share of ``length - wheelbase`` that lies ahead of the front axle."""
    bonnet_length: float
    """Horizontal distance from the front bumper to the base of the windscreen."""
    bonnet_height_front: float
    """Height of the bonnet top at the front end (before the nose is rounded off)."""
    bonnet_height_rear: float
    """Height of the bonnet at the windscreen base (the cowl)."""
    windscreen_rake_deg: float
    """Angle between the windscreen and the horizontal, degrees."""
    rear_window_rake_deg: float
    """Angle between the rear glass (hatch, tailgate, pickup cab back) and the horizontal, degrees."""
    boot_length: float
    """Horizontal distance from the rear bumper to the base of the rear window (pickup: bed length)."""
    boot_height: float
    """Height of the boot lid / hatch lip at the base of the rear window (pickup: bed-rail height)."""
    boot_drop: float
    """How much lower the boot lid is at the rear end than at the rear window (negative: lip)."""
    roof_drop: float
    """How much lower the rear edge of the roof is than its highest point."""
    belt_height: float
    """Height of the belt line (bottom of the side glass) where tumblehome starts."""
    tumblehome: float
    """Fraction of the half-width by which the greenhouse sides lean in at roof height."""
    front_underside_height: float
    """Height of the underside at the front bumper (approach angle)."""
    rear_underside_height: float
    """Height of the underside at the rear bumper (departure angle)."""
    front_corner_radius: float
    """Plan-view radius of the two front corners."""
    rear_corner_radius: float
    """Plan-view radius of the two rear corners."""
    nose_radius: float
    """Radius of the rounded top edge of the front end."""
    tail_radius: float
    """Radius of the rounded top edge of the rear end."""
    shoulder_radius: float
    """Vertical radius of the upper cross-section corners (roof / bonnet / boot edges)."""
    sill_radius: float
    """Radius of the lower cross-section corners (sills)."""
    arch_clearance: float
    """Radial gap between the tyre and its wheel arch."""
    bed_floor_height: float
    """Height of the cargo-bed floor (pickup only; 0.0 for other body types)."""

    def __post_init__(self) -> None:
        if self.body_type not in BODY_TYPES:
            raise ValueError(f"unknown body_type {self.body_type!r}; expected one of {BODY_TYPES}")
        for name in ("length", "width", "height", "wheelbase", "wheel_radius", "wheel_width"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")

    @property
    def front_overhang(self) -> float:
        """Distance from the front bumper to the front axle."""
        return (self.length - self.wheelbase) * self.front_overhang_ratio

    @property
    def rear_overhang(self) -> float:
        """Distance from the rear axle to the rear bumper."""
        return (self.length - self.wheelbase) * (1.0 - self.front_overhang_ratio)

    @property
    def windscreen_run(self) -> float:
        """Horizontal extent of the windscreen (cowl to roof front edge)."""
        rise = self.height - _ROOF_FRONT_DIP - self.bonnet_height_rear
        return rise / math.tan(math.radians(self.windscreen_rake_deg))

    @property
    def rear_window_run(self) -> float:
        """Horizontal extent of the rear glass (roof rear edge to boot lid / bed rail)."""
        rise = self.height - self.roof_drop - self.boot_height
        return rise / math.tan(math.radians(self.rear_window_rake_deg))

    @property
    def roof_length(self) -> float:
        """Horizontal roof length between the windscreen and the rear glass (derived)."""
        return (
            self.length
            - self.bonnet_length
            - self.windscreen_run
            - self.rear_window_run
            - self.boot_length
        )


_ROOF_FRONT_DIP = 0.015
"""The roof's front edge sits this far below the roof peak (slight crown in side view)."""

# Ranges per body type: (low, high).  Heights marked "*H" are fractions of the height, the
# "*_w" entries are relative weights that share the horizontal length left over by the glass.
_Range = tuple[float, float]
_RANGES: dict[str, dict[str, _Range]] = {
    "hatchback": dict(
        length=(3.8, 4.3), width=(1.70, 1.80), height=(1.40, 1.50), wheelbase_ratio=(0.60, 0.64),
        wheel_radius=(0.29, 0.33), ground_clearance=(0.13, 0.16), wheel_width=(0.185, 0.215),
        front_overhang_ratio=(0.52, 0.58), bonnet_w=(0.85, 1.00), roof_w=(1.45, 1.75),
        boot_w=(0.04, 0.08), nose_h=(0.48, 0.53), cowl_h=(0.62, 0.66), windscreen=(26.0, 32.0),
        rear_window=(52.0, 65.0), boot_h=(0.64, 0.70), boot_drop=(0.0, 0.03),
        roof_drop=(0.03, 0.06), belt_h=(0.62, 0.66), tumblehome=(0.15, 0.21),
        front_under=(0.08, 0.13), rear_under=(0.14, 0.22), front_corner=(0.30, 0.42),
        rear_corner=(0.22, 0.32), nose_r=(0.10, 0.15), tail_r=(0.06, 0.10),
        shoulder_r=(0.07, 0.10), sill_r=(0.06, 0.09), arch_clearance=(0.04, 0.06),
    ),
    "sedan": dict(
        length=(4.5, 5.0), width=(1.78, 1.88), height=(1.40, 1.50), wheelbase_ratio=(0.57, 0.60),
        wheel_radius=(0.31, 0.35), ground_clearance=(0.13, 0.16), wheel_width=(0.215, 0.245),
        front_overhang_ratio=(0.44, 0.50), bonnet_w=(1.00, 1.25), roof_w=(0.85, 1.10),
        boot_w=(0.85, 1.05), nose_h=(0.47, 0.53), cowl_h=(0.62, 0.66), windscreen=(24.0, 30.0),
        rear_window=(24.0, 32.0), boot_h=(0.68, 0.73), boot_drop=(-0.02, 0.03),
        roof_drop=(0.02, 0.05), belt_h=(0.63, 0.67), tumblehome=(0.16, 0.22),
        front_under=(0.08, 0.14), rear_under=(0.12, 0.20), front_corner=(0.30, 0.45),
        rear_corner=(0.25, 0.40), nose_r=(0.10, 0.16), tail_r=(0.08, 0.12),
        shoulder_r=(0.07, 0.10), sill_r=(0.06, 0.09), arch_clearance=(0.04, 0.06),
    ),
    "wagon": dict(
        length=(4.6, 4.95), width=(1.80, 1.88), height=(1.45, 1.55), wheelbase_ratio=(0.57, 0.60),
        wheel_radius=(0.31, 0.35), ground_clearance=(0.14, 0.17), wheel_width=(0.205, 0.235),
        front_overhang_ratio=(0.42, 0.48), bonnet_w=(1.00, 1.20), roof_w=(2.10, 2.50),
        boot_w=(0.04, 0.08), nose_h=(0.46, 0.52), cowl_h=(0.61, 0.65), windscreen=(25.0, 30.0),
        rear_window=(65.0, 78.0), boot_h=(0.63, 0.69), boot_drop=(0.0, 0.02),
        roof_drop=(0.02, 0.06), belt_h=(0.61, 0.65), tumblehome=(0.15, 0.20),
        front_under=(0.08, 0.13), rear_under=(0.12, 0.18), front_corner=(0.30, 0.42),
        rear_corner=(0.15, 0.25), nose_r=(0.10, 0.15), tail_r=(0.06, 0.09),
        shoulder_r=(0.07, 0.10), sill_r=(0.06, 0.09), arch_clearance=(0.04, 0.06),
    ),
    "suv": dict(
        length=(4.4, 5.0), width=(1.82, 2.00), height=(1.60, 1.80), wheelbase_ratio=(0.57, 0.61),
        wheel_radius=(0.34, 0.40), ground_clearance=(0.18, 0.23), wheel_width=(0.235, 0.275),
        front_overhang_ratio=(0.45, 0.52), bonnet_w=(1.00, 1.20), roof_w=(1.90, 2.30),
        boot_w=(0.04, 0.09), nose_h=(0.56, 0.62), cowl_h=(0.64, 0.68), windscreen=(30.0, 38.0),
        rear_window=(66.0, 80.0), boot_h=(0.61, 0.67), boot_drop=(0.0, 0.02),
        roof_drop=(0.01, 0.04), belt_h=(0.60, 0.65), tumblehome=(0.10, 0.15),
        front_under=(0.08, 0.14), rear_under=(0.12, 0.20), front_corner=(0.20, 0.32),
        rear_corner=(0.15, 0.25), nose_r=(0.08, 0.13), tail_r=(0.05, 0.08),
        shoulder_r=(0.06, 0.09), sill_r=(0.05, 0.08), arch_clearance=(0.04, 0.06),
    ),
    "pickup": dict(
        length=(5.3, 5.9), width=(1.90, 2.05), height=(1.75, 1.95), wheelbase_ratio=(0.60, 0.64),
        wheel_radius=(0.38, 0.42), ground_clearance=(0.22, 0.27), wheel_width=(0.255, 0.285),
        front_overhang_ratio=(0.40, 0.46), bonnet_w=(1.25, 1.45), roof_w=(1.30, 1.60),
        boot_w=(1.85, 2.10), nose_h=(0.60, 0.65), cowl_h=(0.65, 0.70), windscreen=(30.0, 38.0),
        rear_window=(80.0, 86.0), boot_h=(0.66, 0.72), boot_drop=(0.0, 0.0),
        roof_drop=(0.0, 0.03), belt_h=(0.66, 0.72), tumblehome=(0.10, 0.14),
        front_under=(0.10, 0.16), rear_under=(0.20, 0.30), front_corner=(0.15, 0.26),
        rear_corner=(0.05, 0.08), nose_r=(0.06, 0.10), tail_r=(0.03, 0.05),
        shoulder_r=(0.04, 0.06), sill_r=(0.05, 0.08), arch_clearance=(0.045, 0.065),
        bed_floor=(0.40, 0.46),
    ),
    "van": dict(
        length=(4.8, 5.3), width=(1.90, 2.00), height=(1.75, 2.00), wheelbase_ratio=(0.58, 0.62),
        wheel_radius=(0.32, 0.36), ground_clearance=(0.15, 0.18), wheel_width=(0.205, 0.235),
        front_overhang_ratio=(0.50, 0.56), bonnet_w=(0.45, 0.65), roof_w=(3.00, 3.50),
        boot_w=(0.02, 0.05), nose_h=(0.44, 0.50), cowl_h=(0.52, 0.58), windscreen=(34.0, 44.0),
        rear_window=(82.0, 87.0), boot_h=(0.50, 0.56), boot_drop=(0.0, 0.0),
        roof_drop=(0.0, 0.02), belt_h=(0.53, 0.58), tumblehome=(0.06, 0.10),
        front_under=(0.08, 0.14), rear_under=(0.12, 0.20), front_corner=(0.25, 0.38),
        rear_corner=(0.08, 0.15), nose_r=(0.10, 0.16), tail_r=(0.04, 0.07),
        shoulder_r=(0.08, 0.12), sill_r=(0.05, 0.08), arch_clearance=(0.04, 0.06),
    ),
}
"""Sampling ranges per body type (see :func:`sample_vehicle_params`)."""

# Order in which the continuous values are drawn from the generator (part of the contract:
# changing it changes every sampled vehicle).
_DRAW_ORDER: tuple[str, ...] = (
    "length", "width", "height", "wheelbase_ratio", "wheel_radius", "ground_clearance",
    "wheel_width", "front_overhang_ratio", "bonnet_w", "roof_w", "boot_w", "nose_h", "cowl_h",
    "windscreen", "rear_window", "boot_h", "boot_drop", "roof_drop", "belt_h", "tumblehome",
    "front_under", "rear_under", "front_corner", "rear_corner", "nose_r", "tail_r",
    "shoulder_r", "sill_r", "arch_clearance", "bed_floor",
)


def sample_vehicle_params(index: int, seed: int = 0) -> VehicleParams:
    """Draw the parameters of procedural vehicle ``index`` of data set ``seed``.

    ``body_type = BODY_TYPES[index % 6]``; all continuous values come from
    ``np.random.default_rng([seed, index])`` inside the type's ranges, so the result is a
    pure function of ``(index, seed)``.  The horizontal length not taken by the windscreen and
    rear glass is shared between bonnet, roof and boot/bed by sampled weights.
    """
    if index < 0 or seed < 0:
        raise ValueError(f"index and seed must be non-negative, got index={index}, seed={seed}")
    body_type = BODY_TYPES[index % len(BODY_TYPES)]
    ranges = _RANGES[body_type]
    rng = np.random.default_rng([seed, index])
    draws = rng.uniform(size=len(_DRAW_ORDER))
    v: dict[str, float] = {}
    for name, u in zip(_DRAW_ORDER, draws):
        lo, hi = ranges.get(name, (0.0, 0.0))
        v[name] = float(lo + (hi - lo) * u)

    length, height = v["length"], v["height"]
    cowl = v["cowl_h"] * height
    boot_h = v["boot_h"] * height
    roof_drop = v["roof_drop"]
    windscreen_run = (height - _ROOF_FRONT_DIP - cowl) / math.tan(math.radians(v["windscreen"]))
    rear_run = (height - roof_drop - boot_h) / math.tan(math.radians(v["rear_window"]))
    free = length - windscreen_run - rear_run
    weights = v["bonnet_w"] + v["roof_w"] + v["boot_w"]
    bonnet_length = free * v["bonnet_w"] / weights
    boot_length = free * v["boot_w"] / weights
    wheelbase = v["wheelbase_ratio"] * length
    belt = boot_h if body_type == "pickup" else v["belt_h"] * height
    if body_type == "pickup":
        # The bed must reach past the rear wheel house; take any shortfall from the cab roof.
        rear_overhang = (length - wheelbase) * (1.0 - v["front_overhang_ratio"])
        min_bed = rear_overhang + v["wheel_radius"] + v["arch_clearance"] + 2 * _BED_WALL + 0.1
        boot_length = max(boot_length, min_bed)
    gc = v["ground_clearance"]
    return VehicleParams(
        body_type=body_type,
        length=length,
        width=v["width"],
        height=height,
        wheelbase=wheelbase,
        wheel_radius=v["wheel_radius"],
        wheel_width=v["wheel_width"],
        ground_clearance=gc,
        front_overhang_ratio=v["front_overhang_ratio"],
        bonnet_length=bonnet_length,
        bonnet_height_front=v["nose_h"] * height,
        bonnet_height_rear=cowl,
        windscreen_rake_deg=v["windscreen"],
        rear_window_rake_deg=v["rear_window"],
        boot_length=boot_length,
        boot_height=boot_h,
        boot_drop=v["boot_drop"],
        roof_drop=roof_drop,
        belt_height=belt,
        tumblehome=v["tumblehome"],
        front_underside_height=gc + v["front_under"],
        rear_underside_height=gc + v["rear_under"],
        front_corner_radius=v["front_corner"],
        rear_corner_radius=v["rear_corner"],
        nose_radius=v["nose_r"],
        tail_radius=v["tail_r"],
        shoulder_radius=v["shoulder_r"],
        sill_radius=v["sill_r"],
        arch_clearance=v["arch_clearance"],
        bed_floor_height=v["bed_floor"] * height if body_type == "pickup" else 0.0,
    )


def procedural_instance_id(index: int, seed: int = 0) -> str:
    """Stable instance name: ``"{body_type}-{index:04d}"`` (seed 0) or ``"{body_type}-s{seed}-{index:04d}"``."""
    body_type = BODY_TYPES[index % len(BODY_TYPES)]
    if seed == 0:
        return f"{body_type}-{index:04d}"
    return f"{body_type}-s{seed}-{index:04d}"


def procedural_vehicle(index: int, seed: int = 0) -> tuple[str, trimesh.Trimesh, VehicleParams]:
    """Return ``(instance_id, mesh, params)`` for procedural vehicle ``index`` of data set ``seed``."""
    params = sample_vehicle_params(index, seed)
    return procedural_instance_id(index, seed), build_vehicle_mesh(params), params


# --------------------------------------------------------------------------------------------
# Tessellation settings and fixed style constants
# --------------------------------------------------------------------------------------------

_STATION_SPACING = 0.05
"""Target arc-length spacing of loft stations along the body outline."""
_FINE_STEP = 0.002
"""Sampling step of the dense grid used to place stations."""
_RING_COUNTS = (4, 4, 7, 5, 6, 8)
"""Points per half ring: bottom edge, sill arc, side below / above the belt, shoulder arc, top edge."""
_TYRE_SEGMENTS = 48
"""Angular segments of each tyre (and wheel well)."""
_STUB_SEGMENTS = 16
"""Angular segments of each axle stub."""

_SILL_TUCK = 0.02
"""Fractional inward tuck of the body side at the sill relative to the belt line."""
_FRONT_TAPER = 0.03
"""Fractional plan-view narrowing of the body from the front axle to the front bumper."""
_REAR_TAPER = 0.02
"""Fractional plan-view narrowing of the body from the rear axle to the rear bumper."""
_PLAN_BULGE = 0.006
"""Fractional plan-view narrowing at the axles relative to mid-wheelbase (no straight side strips)."""
_UNDERBODY_CAMBER = 0.012
"""Rise of the underbody from the centre line to the sills (keeps the floor non-planar)."""
_CROWN = 0.025
"""Transverse camber of roof / bonnet / boot: the centre line is this much above the edges."""
_CHIN_RADIUS = 0.08
"""Radius of the rounded bottom edges of the front and rear ends."""
_WELL_MARGIN = 0.05
"""Gap between the inner face of a tyre and the inner wall of its wheel well."""
_TYRE_SIDE_INSET = 0.02
"""Inset of the tyre's outer face from the body side at axle height."""
_BED_WALL = 0.05
"""Thickness of the pickup bed side walls, tailgate, front wall and wheel-house humps."""

# Side-profile fillet radii per body type: deck crease, roof rear edge, roof front edge, cowl.
_PROFILE_FILLETS: dict[str, tuple[float, float, float, float]] = {
    "sedan": (0.06, 0.14, 0.16, 0.06),
    "hatchback": (0.05, 0.10, 0.16, 0.06),
    "wagon": (0.05, 0.10, 0.16, 0.06),
    "suv": (0.05, 0.08, 0.14, 0.06),
    "pickup": (0.02, 0.06, 0.12, 0.06),
    "van": (0.04, 0.10, 0.20, 0.08),
}


# --------------------------------------------------------------------------------------------
# Side profile, plan view and end rounding (build frame: x in [0, length], rear at x = 0)
# --------------------------------------------------------------------------------------------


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
    z_bot = gc + (p.front_underside_height - gc) * u_f**1.5 + (p.rear_underside_height - gc) * u_r**1.5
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


# --------------------------------------------------------------------------------------------
# Cross-sections and loft
# --------------------------------------------------------------------------------------------


def _width_shape(p: VehicleParams, z: np.ndarray) -> np.ndarray:
    """Half-width factor at height ``z`` (any shape): quadratic sill tuck below the belt line,
    linear tumblehome above it; 1.0 exactly at the belt line, where the shoulder crease is."""
    belt, gc = p.belt_height, p.ground_clearance
    lower = 1.0 - _SILL_TUCK * np.clip((belt - z) / max(belt - gc, 1e-6), 0.0, 1.0) ** 2
    upper = 1.0 - p.tumblehome * np.clip((z - belt) / max(p.height - belt, 1e-6), 0.0, 1.0)
    return np.where(z <= belt, lower, upper)


def _section_rings(p: VehicleParams, z_bot: np.ndarray, z_top: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Cross-section rings for S stations, (S, M, 2) array of (y, z).

    Each ring is a rounded box: an underbody at ``z_bot`` on the centre line with a slight
    camber towards the sills, elliptic sill arcs, sides at
    ``half * shape(z)``, elliptic shoulder arcs and a cambered top whose centre is at ``z_top``.
    The ring starts at the bottom centre, runs up the +y side, over the top and down the -y
    side; consecutive rings have corresponding points, so the loft is a plain quad grid.
    """
    n_bot, n_sill, n_low, n_up, n_sh, n_top = _RING_COUNTS
    h = z_top - z_bot
    rz_b = np.minimum(p.sill_radius, 0.25 * h)
    ry_b = np.minimum(p.sill_radius, 0.3 * half)
    rz_t = np.minimum(p.shoulder_radius, 0.3 * h)
    crown = np.minimum(_CROWN, 0.1 * h)
    camber = np.minimum(_UNDERBODY_CAMBER, 0.05 * h)
    z_side0 = z_bot + camber + rz_b
    z_side1 = z_top - crown - rz_t
    hw_side0 = half * _width_shape(p, z_side0)
    hw_side1 = half * _width_shape(p, z_side1)
    ry_t = np.minimum(1.3 * p.shoulder_radius, 0.3 * hw_side1)
    cy_b = hw_side0 - ry_b
    cy_t = hw_side1 - ry_t

    col = lambda a: a[:, None]  # noqa: E731  (per-station column)
    parts_y, parts_z = [], []
    k = np.arange(n_bot) / n_bot
    parts_y.append(col(cy_b) * k)
    parts_z.append(col(z_bot) + col(camber) * k * k)
    a = -0.5 * np.pi + 0.5 * np.pi * np.arange(n_sill) / n_sill
    parts_y.append(col(cy_b) + col(ry_b) * np.cos(a))
    parts_z.append(col(z_side0) + col(rz_b) * np.sin(a))
    # Side: one run of points below the belt line and one above, so the shoulder crease is
    # always a ring vertex and corresponding points of neighbouring stations stay comparable.
    span = z_side1 - z_side0
    z_split = np.clip(p.belt_height, z_side0 + 0.3 * span, z_side0 + 0.7 * span)
    zs = np.concatenate(
        [
            col(z_side0) + col(z_split - z_side0) * (np.arange(n_low) / n_low),
            col(z_split) + col(z_side1 - z_split) * (np.arange(n_up) / n_up),
        ],
        axis=1,
    )
    parts_y.append(col(half) * _width_shape(p, zs))
    parts_z.append(zs)
    a = 0.5 * np.pi * np.arange(n_sh) / n_sh
    parts_y.append(col(cy_t) + col(ry_t) * np.cos(a))
    parts_z.append(col(z_side1) + col(rz_t) * np.sin(a))
    k = 1.0 - np.arange(n_top + 1) / n_top
    parts_y.append(col(cy_t) * k)
    parts_z.append(col(z_top) - col(crown) * k * k)
    y_half = np.concatenate(parts_y, axis=1)
    z_half = np.concatenate(parts_z, axis=1)
    y = np.concatenate([y_half, -y_half[:, -2:0:-1]], axis=1)
    z = np.concatenate([z_half, z_half[:, -2:0:-1]], axis=1)
    return np.stack([y, z], axis=-1)


def _loft(x: np.ndarray, rings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed loft through S rings at stations ``x`` (S,), ``rings`` (S, M, 2) of (y, z).

    The end rings are closed with fans around their centres.  Returns ``(vertices (V, 3),
    faces (F, 3))`` with outward-facing triangles.
    """
    n_st, m = rings.shape[:2]
    verts = np.empty((n_st * m + 2, 3))
    verts[: n_st * m, 0] = np.repeat(x, m)
    verts[: n_st * m, 1:] = rings.reshape(-1, 2)
    for end, s in ((n_st * m, 0), (n_st * m + 1, n_st - 1)):
        verts[end] = (x[s], 0.0, 0.5 * (rings[s, :, 1].min() + rings[s, :, 1].max()))
    j = np.arange(m)
    jn = (j + 1) % m
    s = np.arange(n_st - 1)[:, None] * m
    a, b, c, d = s + j, s + jn, s + m + jn, s + m + j
    quads = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=1).reshape(-1, 3)
    last = (n_st - 1) * m
    cap0 = np.stack([np.full(m, n_st * m), jn, j], -1)
    cap1 = np.stack([np.full(m, n_st * m + 1), last + j, last + jn], -1)
    faces = np.concatenate([quads, cap0, cap1]).astype(np.int64)
    return _orient_outward(verts, faces)


def _orient_outward(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip all faces if the closed mesh's signed volume is negative."""
    tri = verts[faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if vol < 0.0:
        faces = faces[:, ::-1].copy()
    return verts, faces


# --------------------------------------------------------------------------------------------
# Solids of revolution about axes parallel to y (tyres, wheel wells, axle stubs) and boxes
# --------------------------------------------------------------------------------------------


def _revolve_y(
    profile: np.ndarray, centre: tuple[float, float, float], segments: int, angle_offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Revolve a (P, 2) profile of (radius, axial offset) about the y-parallel axis through ``centre``.

    The profile must start and end on the axis (radius 0) and have positive radius in
    between; both axis points become poles.  Angles start at the bottom (-z) plus
    ``angle_offset`` (radians); with no offset a ring of radius ``centre[2]`` touches ``z = 0``
    at a vertex.  Returns outward-oriented
    ``(vertices (V, 3), faces (F, 3))``.
    """
    r, a = profile[1:-1, 0], profile[1:-1, 1]
    n_ring = len(r)
    theta = -0.5 * np.pi + angle_offset + 2.0 * np.pi * np.arange(segments) / segments
    cx, cy, cz = centre
    ring_x = cx + r[:, None] * np.cos(theta)
    ring_z = cz + r[:, None] * np.sin(theta)
    ring_y = np.repeat(cy + a[:, None], segments, axis=1)
    verts = np.concatenate(
        [
            np.stack([ring_x, ring_y, ring_z], -1).reshape(-1, 3),
            [[cx, cy + profile[0, 1], cz], [cx, cy + profile[-1, 1], cz]],
        ]
    )
    k = np.arange(segments)
    kn = (k + 1) % segments
    s = np.arange(n_ring - 1)[:, None] * segments
    a0, b0, c0, d0 = s + k, s + kn, s + segments + kn, s + segments + k
    quads = np.concatenate([np.stack([a0, b0, c0], -1), np.stack([a0, c0, d0], -1)], axis=1).reshape(-1, 3)
    pole0, pole1 = n_ring * segments, n_ring * segments + 1
    last = (n_ring - 1) * segments
    fan0 = np.stack([np.full(segments, pole0), kn, k], -1)
    fan1 = np.stack([np.full(segments, pole1), last + k, last + kn], -1)
    faces = np.concatenate([quads, fan0, fan1]).astype(np.int64)
    return _orient_outward(verts, faces)


def _cylinder_y(
    radius: float, y0: float, y1: float, xz: tuple[float, float], segments: int, angle_offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder of ``radius`` about the y-parallel axis through (x, z) = ``xz``, y in [y0, y1]."""
    prof = np.array([[0.0, y0], [radius, y0], [radius, y1], [0.0, y1]])
    return _revolve_y(prof, (xz[0], 0.0, xz[1]), segments, angle_offset)


def _tyre_profile(radius: float, width: float) -> np.ndarray:
    """Tyre half-profile (P, 2) of (radius, axial offset); +offset is the outer (visible) side.

    Recessed rim face on the outside, rounded shoulders, flat tread, flat inner side wall.
    """
    hw = 0.5 * width
    sh = min(0.35 * hw, 0.045)
    rim = 0.62 * radius
    dish = 0.025
    phi = np.linspace(0.0, 0.5 * np.pi, 5)[1:-1]
    outer_shoulder = np.stack([radius - sh + sh * np.sin(phi), hw - sh + sh * np.cos(phi)], -1)
    inner_shoulder = np.stack([radius - sh + sh * np.cos(phi), -hw + sh - sh * np.sin(phi)], -1)
    return np.concatenate(
        [
            [[0.0, hw - dish], [0.3 * radius, hw - dish], [rim - 0.015, hw - dish],
             [rim, hw - 0.008], [rim + 0.02, hw - 0.002], [radius - sh, hw]],
            outer_shoulder,
            [[radius, hw - sh], [radius, -hw + sh]],
            inner_shoulder,
            [[radius - sh, -hw], [rim, -hw], [0.0, -hw]],
        ]
    )


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` as (8, 3) vertices, (12, 3) faces."""
    x = (lo[0], hi[0])
    y = (lo[1], hi[1])
    z = (lo[2], hi[2])
    verts = np.array([[x[i], y[j], z[k]] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.float64)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.int64,
    )
    return _orient_outward(verts, faces)


# --------------------------------------------------------------------------------------------
# Clean-up of boolean slivers and canonical ordering
# --------------------------------------------------------------------------------------------

_MIN_FACE_HEIGHT = 1e-5
"""Triangles lower than this (twice the area over the longest edge, metres) are repaired."""
_MAX_COLLAPSE = 2e-3
"""Longest edge that may be collapsed while repairing a needle triangle."""


def _face_normals_heights(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unnormalised normals (F, 3) and heights (F,) = 2 * area / longest edge of triangles ``faces``."""
    tri = verts[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    longest = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).max(axis=1)
    return cross, np.linalg.norm(cross, axis=1) / np.maximum(longest, 1e-300)


def _vertex_faces(faces: np.ndarray, n_verts: int) -> list[np.ndarray]:
    """For every vertex the indices of the faces that use it (list of V arrays)."""
    flat = faces.ravel()
    order = np.argsort(flat, kind="stable")
    bounds = np.searchsorted(flat[order], np.arange(n_verts + 1))
    owner = order // 3
    return [owner[bounds[v]:bounds[v + 1]] for v in range(n_verts)]


def _try_collapse(verts, faces, vf, c, a, alive) -> list[int] | None:
    """Merge vertex ``c`` into its neighbour ``a`` in place; return the touched faces or None.

    Refused when the edge's link condition fails (the result would not be manifold) or a
    sound face around ``c`` would flip or become degenerate; faces that are already slivers
    may stay so (a later pass repairs them).
    """
    fc = [f for f in vf[c] if alive[f]]
    fa = [f for f in vf[a] if alive[f]]
    shared = [f for f in fc if a in faces[f]]
    if len(shared) != 2:
        return None
    nb_c = set(faces[fc].ravel()) - {c}
    nb_a = set(faces[fa].ravel()) - {a}
    opposite = {int(v) for f in shared for v in faces[f] if v not in (a, c)}
    if nb_c & nb_a != opposite:
        return None
    moved = [f for f in fc if f not in shared]
    new = faces[moved].copy()
    new[new == c] = a
    n_old, h_old = _face_normals_heights(verts, faces[moved])
    n_new, h_new = _face_normals_heights(verts, new)
    sound = h_old >= _MIN_FACE_HEIGHT
    flipped = np.einsum("ij,ij->i", n_old, n_new) <= 0.0
    if np.any(sound & (flipped | (h_new < _MIN_FACE_HEIGHT))):
        return None
    faces[moved] = new
    alive[shared] = False
    return fc + fa


def _try_flip(verts, faces, vf, f1, i, alive) -> list[int] | None:
    """Flip the edge (faces[f1][i], faces[f1][i+1]) of triangle ``f1`` in place; return touched faces or None.

    Refused unless the two new triangles keep the orientation and are both higher than the
    lower of the two old ones.
    """
    a, b, c = faces[f1][i], faces[f1][(i + 1) % 3], faces[f1][(i + 2) % 3]
    cand = [f for f in vf[a] if alive[f] and f != f1 and b in faces[f]]
    if len(cand) != 1:
        return None
    f2 = cand[0]
    d = [v for v in faces[f2] if v not in (a, b)][0]
    if any(d in faces[f] for f in vf[c] if alive[f]):
        return None  # edge (c, d) already exists
    old = faces[[f1, f2]]
    new = np.array([[a, d, c], [d, b, c]])
    n_old, h_old = _face_normals_heights(verts, old)
    n_new, h_new = _face_normals_heights(verts, new)
    if np.any(n_new @ n_old.sum(axis=0) <= 0.0) or h_new.min() <= h_old.min():
        return None
    faces[[f1, f2]] = new
    vf[d] = np.append(vf[d], f1)
    vf[a] = vf[a][vf[a] != f2]
    vf[b] = vf[b][vf[b] != f1]
    vf[c] = np.append(vf[c], f2)
    return [f1, f2]


def _repair_slivers(verts: np.ndarray, faces: np.ndarray, max_passes: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Remove near-degenerate triangles left by the booleans from a closed manifold mesh.

    A needle (two vertices almost coincident) is fixed by collapsing its short edge, a cap (a
    vertex almost on the opposite edge) by flipping that edge.  Operations in one pass never
    share a vertex neighbourhood, and are visited in a fixed order, so the result is
    deterministic and stays closed and manifold.  Returns compacted ``(vertices, faces)``.
    """
    faces = faces.copy()
    alive = np.ones(len(faces), dtype=bool)
    for _ in range(max_passes):
        _, heights = _face_normals_heights(verts, faces)
        bad = np.flatnonzero(alive & (heights < _MIN_FACE_HEIGHT))
        if len(bad) == 0:
            break
        bad = bad[np.argsort(heights[bad], kind="stable")]
        vf = _vertex_faces(faces, len(verts))  # may list dead faces; users filter by ``alive``
        locked = np.zeros(len(verts), dtype=bool)
        changed = 0
        for f in bad:
            if not alive[f] or locked[faces[f]].any():
                continue
            tri = verts[faces[f]]
            edge = np.linalg.norm(tri - np.roll(tri, -1, axis=0), axis=1)  # edge k: vertex k -> k+1
            by_length = np.argsort(edge, kind="stable")
            i_long = int(by_length[2])
            # Candidate repairs, most natural first: a needle collapses its short edge, a cap
            # flips its long edge; the other edges are fallbacks.
            collapses = [
                (faces[f][k], faces[f][(k + 1) % 3]) for k in by_length[:2] if edge[k] < _MAX_COLLAPSE
            ]
            needle = edge[by_length[0]] < 0.1 * edge[i_long] or edge[i_long] < _MAX_COLLAPSE
            touched = None if needle else _try_flip(verts, faces, vf, f, i_long, alive)
            for u, w in collapses:
                if touched is None:
                    touched = _try_collapse(verts, faces, vf, w, u, alive)
                if touched is None:
                    touched = _try_collapse(verts, faces, vf, u, w, alive)
            if touched is None and needle:
                touched = _try_flip(verts, faces, vf, f, i_long, alive)
            if touched is not None:
                locked[faces[touched].ravel()] = True
                changed += 1
        if changed == 0:
            break
    faces = faces[alive]
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return verts[used], remap[faces]


def _canonical_order(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort vertices lexicographically by (x, y, z) and faces by their vertex indices.

    Each face is rotated (winding preserved) to start at its smallest index, so the arrays
    depend only on the geometry, not on the order in which the booleans emitted it.
    """
    order = np.lexsort((verts[:, 2], verts[:, 1], verts[:, 0]))
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    f = rank[faces]
    shift = np.argmin(f, axis=1)
    f = np.take_along_axis(f, (shift[:, None] + np.arange(3)[None, :]) % 3, axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return verts[order], f


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


def _to_manifold(mesh: tuple[np.ndarray, np.ndarray]) -> manifold3d.Manifold:
    """Wrap a closed (vertices, faces) pair as a manifold3d solid (float64 precision)."""
    verts, faces = mesh
    solid = manifold3d.Manifold(
        manifold3d.Mesh64(
            vert_properties=np.ascontiguousarray(verts, dtype=np.float64),
            tri_verts=np.ascontiguousarray(faces, dtype=np.uint64),
        )
    )
    if solid.status() != manifold3d.Error.NoError:
        raise RuntimeError(f"manifold3d rejected a component mesh: {solid.status()}")
    return solid


def _check_geometry(p: VehicleParams, profile: np.ndarray) -> None:
    """Raise ``ValueError`` when the parameters cannot give a sensible, valid body."""
    problems = []
    if p.roof_length < 0.3:
        problems.append(f"roof length {p.roof_length:.3f} m < 0.3 m")
    if p.bonnet_height_front - p.nose_radius < p.front_underside_height + _CHIN_RADIUS + 0.1:
        problems.append("front end too low")
    if p.boot_height - p.boot_drop - p.tail_radius < p.rear_underside_height + _CHIN_RADIUS + 0.1:
        problems.append("rear end too low")
    if p.front_overhang < p.wheel_radius + p.arch_clearance + 0.05:
        problems.append("front overhang shorter than the wheel arch")
    if p.rear_overhang < p.wheel_radius + p.arch_clearance + 0.05:
        problems.append("rear overhang shorter than the wheel arch")
    arch = p.wheel_radius + p.arch_clearance
    for xa in _axles(p):
        xs = np.linspace(xa - arch, xa + arch, 33)
        z_top = np.interp(xs, profile[:, 0], profile[:, 1])
        z_arch = p.wheel_radius + np.sqrt(np.maximum(arch**2 - (xs - xa) ** 2, 0.0))
        if np.min(z_top - z_arch) < 0.08:
            problems.append(f"wheel arch at x={xa:.2f} leaves < 8 cm of body above it")
    if p.body_type == "pickup":
        if p.bed_floor_height > p.boot_height - 0.2:
            problems.append("bed floor too close to the bed rail")
        if p.bed_floor_height < p.rear_underside_height + 0.1:
            problems.append("bed floor too close to the underside")
        if _axles(p)[0] + arch + _BED_WALL > p.boot_length - _BED_WALL:
            problems.append("rear wheel house reaches the cab")
    if problems:
        raise ValueError(f"infeasible {p.body_type} parameters: " + "; ".join(problems))


def _pickup_bed_cutter(
    p: VehicleParams, profile: np.ndarray, x_shift: float, well_y_in: float
) -> manifold3d.Manifold:
    """Solid removed from a pickup body to open the cargo bed (output frame).

    A box spanning the bed between tailgate and cab, from the floor to above the roof,
    minus two wheel-house humps that keep ``_BED_WALL`` of material around the rear wells.
    """
    x_rear, _ = _axles(p)
    x0 = max(_BED_WALL, 0.6 * p.rear_corner_radius) + x_shift
    x1 = p.boot_length - _BED_WALL + x_shift
    _, _, half = _outline(p, profile, np.linspace(x0 - x_shift, x1 - x_shift, 64))
    y_half = float(half.min()) * float(_width_shape(p, np.array(p.boot_height))) - _BED_WALL
    box = _to_manifold(_box((x0, -y_half, p.bed_floor_height), (x1, y_half, p.height + 0.5)))
    hump_r = p.wheel_radius + p.arch_clearance + _BED_WALL
    axle_xz = (x_rear + x_shift, p.wheel_radius)
    humps = [
        _to_manifold(_cylinder_y(hump_r, sgn * (well_y_in - _BED_WALL), sgn * p.width, axle_xz, _TYRE_SEGMENTS))
        for sgn in (1.0, -1.0)
    ]
    return manifold3d.Manifold.batch_boolean([box, *humps], manifold3d.OpType.Subtract)


def _wheel_parts(
    p: VehicleParams, x_shift: float
) -> tuple[list[manifold3d.Manifold], list[manifold3d.Manifold], float]:
    """Wheel wells to subtract and tyres + axle stubs to add, in the output frame.

    Each tyre's outer face sits just inside the body side at axle height; its well is a
    cylinder of radius ``wheel_radius + arch_clearance`` from ``well_y_in`` (|y|) outwards.
    Returns ``(cutters, additions, well_y_in)``.
    """
    r, ww = p.wheel_radius, p.wheel_width
    y_out = 0.5 * p.width * float(_width_shape(p, np.array(r))) - _TYRE_SIDE_INSET
    y_centre = y_out - 0.5 * ww
    well_y_in = y_out - ww - _WELL_MARGIN
    arch_r = r + p.arch_clearance
    tyre_profile = _tyre_profile(r, ww)
    # The stub is coaxial with tyre and well: offset its vertices by half a tyre step so they
    # never land on the radial fan edges of those discs (which would make boolean slivers).
    stub_offset = math.pi / _TYRE_SEGMENTS
    cutters, additions = [], []
    for xa in _axles(p):
        xz = (xa + x_shift, r)
        for sgn in (1.0, -1.0):
            well = _cylinder_y(arch_r, sgn * well_y_in, sgn * (0.5 * p.width + 0.2), xz, _TYRE_SEGMENTS)
            tyre = _revolve_y(tyre_profile * np.array([1.0, sgn]), (xz[0], sgn * y_centre, r), _TYRE_SEGMENTS)
            stub = _cylinder_y(0.18 * r, sgn * y_centre, sgn * (well_y_in - 0.12), xz, _STUB_SEGMENTS, stub_offset)
            cutters.append(_to_manifold(well))
            additions += [_to_manifold(tyre), _to_manifold(stub)]
    return cutters, additions, well_y_in


def build_vehicle_mesh(params: VehicleParams) -> trimesh.Trimesh:
    """Build the closed triangle mesh of one vehicle.

    Output frame (metres): x forward with the front bumper at +x, y left, z up; tyre bottoms
    touch ``z = 0`` and the bounding-box centre has ``x = y = 0``.  The mesh is a single
    watertight, manifold, outward-oriented solid (body with wheel wells, tyres, axle stubs).
    Raises ``ValueError`` for parameter sets that cannot form a valid body.
    """
    p = params
    profile = _top_profile(p)
    _check_geometry(p, profile)
    x_shift = -0.5 * p.length

    xs = _stations(p, profile)
    z_bot, z_top, half = _outline(p, profile, xs)
    rings = _section_rings(p, z_bot, z_top, half)
    body_v, body_f = _loft(xs + x_shift, rings)
    body = _to_manifold((body_v, body_f))

    cutters, additions, well_y_in = _wheel_parts(p, x_shift)
    if p.body_type == "pickup":
        cutters.append(_pickup_bed_cutter(p, profile, x_shift, well_y_in))

    body = manifold3d.Manifold.batch_boolean([body, *cutters], manifold3d.OpType.Subtract)
    solid = manifold3d.Manifold.batch_boolean([body, *additions], manifold3d.OpType.Add)
    if solid.status() != manifold3d.Error.NoError:
        raise RuntimeError(f"manifold3d boolean failed: {solid.status()}")
    out = solid.to_mesh64()
    verts = np.asarray(out.vert_properties, dtype=np.float64)[:, :3].copy()
    faces = np.asarray(out.tri_verts, dtype=np.int64).copy()
    verts, faces = _repair_slivers(verts, faces)
    verts, faces = _canonical_order(verts, faces)
    centre = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
    verts[:, 0] -= centre[0]
    verts[:, 1] -= centre[1]
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    logger.debug("built %s: %d vertices, %d faces", p.body_type, len(verts), len(faces))
    return mesh
