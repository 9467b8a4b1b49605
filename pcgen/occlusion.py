"""Occlusion of replayed returns by the real scene: the occluders file and the beam-footprint test.

``pcgen extract`` writes, per vehicle, the real points that can hide it (:mod:`pcgen.extract.occluders`
selects them): ``occluders/<instance_id>.npz`` with ``points`` (M, 3) float32 in the canonical box
frame (box frame / (length / 2), the frame and scale of the sweep's own points) and ``sweep_index``
(M,) int32, the sweep (row) each point belongs to. Pose replay (:mod:`pcgen.replay`) and
``pcgen fit-sensor`` then remove a simulated return when a real point of the same sweep lies in that
return's **beam footprint** at a range shorter than the simulated hit minus ``margin_m``: the real
sensor's ray in that direction stopped clearly before the vehicle's surface, so the simulated one would
have too.

The footprint of the return of beam (ring ``i``, column ``j``), seen from the sweep's sensor origin in
the canonical frame (sensor level, spinning about +z, azimuth ``phase + j * 360 / columns``,
inclination ``inclinations_deg[i]``, as :mod:`pcgen.beams`): the directions whose azimuth is within
``azimuth_tolerance_steps`` column steps of the column's and whose elevation lies within
``elevation_tolerance_spacings`` times the gap to the neighbouring beam below / above (the one
neighbour's gap for the bottom and top beams). At the defaults (half a step, half a spacing) the
footprints tile the sky without gap or overlap (each direction belongs to its nearest beam): a real
return stands for the cell of directions around it at the real grid's density, so an occluder the
real scan sees as a solid patch masks a solid patch of simulated beams and nothing beside it, when the
replay sensor's grid is the real one (``pcgen fit-sensor`` measures the columns: KITTI's HDL-64E
makes 2000, 0.18 deg; a finer replay grid, e.g. the ``kitti`` preset's 4000 columns, leaves a share
of its beams between the real points uncovered, about every second one).

The test is geometric and per return: it uses the return's beam (ring, column) and its recorded range
(after range noise); the replay hands it to the scan (:data:`pcgen.scan.Hider`), which applies it after
the noise and before the drop. The renderer draws the noise and drop numbers of every geometric return
before anything is removed, so the returns that are not occluded keep their noise and drop draws: with
a parametric drop the occluded replay is exactly the unoccluded one (its bytes with ``--occlusion off``)
minus the occluded returns, whatever the worker count; a learned drop also counts the occluded beams
as missing neighbours (:mod:`pcgen.lidar.learned_drop`). Deciding on the
noisy range rather than the noise-free hit changes the outcome only for an occluder within a few
noise sigmas (centimetres) of ``margin_m`` in front of the surface.

:func:`footprint_ranges` is the vectorised test (binning: each real point is compared with the few
beams around its nearest one and the nearest range is kept per beam); :func:`footprint_ranges_reference`
loops over returns and points; they agree (tests/test_occlusion.py).
"""

from __future__ import annotations

import hashlib
import io
import math
import zipfile
from dataclasses import dataclass

import numpy as np

from pcgen.lidar import LidarConfig
from pcgen.occlusion_config import OCCLUSION_MODES, OcclusionConfig  # re-exported: numpy-free, for the command line

__all__ = [
    "OCCLUDERS_DIR",
    "OCCLUSION_MODES",
    "OcclusionConfig",
    "Occluders",
    "OccludersError",
    "occluders_bytes",
    "read_occluders",
    "elevation_bounds_deg",
    "footprint_ranges",
    "footprint_ranges_reference",
    "occluded_mask",
]

OCCLUDERS_DIR = "occluders"
"""Folder (inside an extraction's output) of the per-vehicle occluder files."""
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
"""The fixed member time of an occluders file (the same bytes for the same points)."""


class OccludersError(ValueError):
    """An occluders file cannot be used; the message names the file and what is wrong."""


# -- the occluders file ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Occluders:
    """The real points that can hide one vehicle, every sweep together."""

    points: np.ndarray
    """(M, 3) float32, canonical box frame (the frame and scale of the vehicle's sweep points)."""
    sweep_index: np.ndarray
    """(M,) int32: the sweep (row ``sweep_index``) each point was seen in."""

    def of_sweep(self, sweep_index: int) -> np.ndarray:
        """(K, 3) float32 the points of one sweep."""
        return self.points[self.sweep_index == sweep_index]


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def occluders_bytes(points: np.ndarray, sweep_index: np.ndarray) -> bytes:
    """The ``.npz`` bytes of an occluders file (``np.load`` reads it): ``points`` (M, 3) float32 and
    ``sweep_index`` (M,) int32, stored uncompressed with a fixed member time, so the bytes (and the
    sha256 the manifest lists) depend on the points alone."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    idx = np.ascontiguousarray(np.asarray(sweep_index, dtype=np.int32).reshape(-1))
    if len(pts) != len(idx):
        raise ValueError(f"{len(pts)} occluder points but {len(idx)} sweep indices")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        for name, array in (("points.npy", pts), ("sweep_index.npy", idx)):
            z.writestr(zipfile.ZipInfo(name, date_time=_ZIP_TIME), _npy(array))
    return buf.getvalue()


def read_occluders(data: bytes, where: str, sha256: str | None = None) -> Occluders:
    """An occluders file's bytes, checked against the manifest's ``sha256`` when given.

    Raises:
        OccludersError: the checksum does not match or the file is not an occluders file (names ``where``).
    """
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise OccludersError(f"{where}: sha256 does not match the manifest (rewritten or damaged)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            points, index = z["points"], z["sweep_index"]
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise OccludersError(f"{where}: not an occluders file (.npz with points and sweep_index): {exc}") from None
    if points.ndim != 2 or points.shape[1] != 3 or index.shape != (len(points),):
        raise OccludersError(f"{where}: points {points.shape} and sweep_index {index.shape}: expected (M, 3) and (M,)")
    if not np.isfinite(points).all():
        raise OccludersError(f"{where}: non-finite occluder points")
    return Occluders(points.astype(np.float32), index.astype(np.int32))


# -- the footprint test ---------------------------------------------------------------------------------
def elevation_bounds_deg(inclinations_deg, spacings: float) -> tuple[np.ndarray, np.ndarray]:
    """(lo (B,), hi (B,)) elevations in degrees of each ring's footprint: its inclination minus / plus
    ``spacings`` times the gap to the next beam below / above (top and bottom beams: their one gap)."""
    incl = np.asarray(inclinations_deg, dtype=np.float64)
    if len(incl) == 1:
        return incl - 0.5, incl + 0.5  # no neighbour: half a degree, a made-up but stated spacing
    order = np.argsort(incl, kind="stable")
    s = incl[order]
    gaps = np.diff(s)
    below = np.concatenate([[gaps[0]], gaps])
    above = np.concatenate([gaps, [gaps[-1]]])
    lo, hi = np.empty_like(incl), np.empty_like(incl)
    lo[order] = s - spacings * below
    hi[order] = s + spacings * above
    return lo, hi


def _wrap_deg(a):
    """Angles (degrees) wrapped to [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def _directions(points: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth (deg), elevation (deg) and range (canonical units) of (M, 3) points seen from ``origin`` (3,)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)[None]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    h = np.sqrt(dx * dx + dy * dy)
    return np.degrees(np.arctan2(dy, dx)), np.degrees(np.arctan2(dz, h)), np.sqrt(dx * dx + dy * dy + dz * dz)


def footprint_ranges(lidar: LidarConfig, phase_deg: float, origin: np.ndarray, ring: np.ndarray, column: np.ndarray,
                     occluders: np.ndarray, config: OcclusionConfig) -> np.ndarray:
    """(N,) float64: for each return (beams ``ring`` (N,), ``column`` (N,) of a sweep with column 0 at
    ``phase_deg``, sensor at ``origin`` (3,), canonical frame) the range from the origin (canonical
    units) of the nearest point of ``occluders`` (M, 3) in its beam footprint; ``inf`` where none.

    Binning: a point's footprints can only be those of the beams around its nearest one (tolerances
    of at most one step / spacing): columns ``floor(u) - 1 .. floor(u) + 2`` for ``u`` its column
    coordinate, the rings two below to one above its place in the sorted inclinations; each candidate is
    tested exactly, and the smallest range is kept per beam.
    """
    n = len(ring)
    out = np.full(n, np.inf)
    if n == 0 or len(occluders) == 0:
        return out
    az, el, rng = _directions(occluders, origin)
    columns, step = lidar.columns, 360.0 / lidar.columns
    incl = np.asarray(lidar.inclinations_deg, dtype=np.float64)
    lo, hi = elevation_bounds_deg(incl, config.elevation_tolerance_spacings)
    order = np.argsort(incl, kind="stable")
    place = np.searchsorted(incl[order], el)
    tol = config.azimuth_tolerance_steps * step
    base = np.floor((az - phase_deg) / step).astype(np.int64)
    best = np.full(lidar.beams * columns, np.inf)
    for dr in (-2, -1, 0, 1):
        pos = place + dr
        ok_r = (pos >= 0) & (pos < len(incl))
        r_idx = order[np.clip(pos, 0, len(incl) - 1)]
        ok_r &= (el >= lo[r_idx]) & (el <= hi[r_idx])
        if not ok_r.any():
            continue
        for dc in (-1, 0, 1, 2):
            j = base + dc
            ok = ok_r & (np.abs(_wrap_deg(az - (phase_deg + (j % columns) * step))) <= tol)
            if ok.any():
                np.minimum.at(best, r_idx[ok] * columns + (j[ok] % columns), rng[ok])
    return best[np.asarray(ring, np.int64) * columns + np.asarray(column, np.int64)]


def footprint_ranges_reference(lidar: LidarConfig, phase_deg: float, origin: np.ndarray, ring: np.ndarray,
                               column: np.ndarray, occluders: np.ndarray, config: OcclusionConfig) -> np.ndarray:
    """:func:`footprint_ranges` written out: for every return, every occluder point (slow; for tests)."""
    incl = [float(v) for v in lidar.inclinations_deg]
    step = 360.0 / lidar.columns
    ox, oy, oz = (float(v) for v in origin)
    out = np.full(len(ring), np.inf)
    for n, (i, j) in enumerate(zip(ring, column)):
        e = incl[int(i)]
        below = [v for v in incl if v < e]
        above = [v for v in incl if v > e]
        gap_below = e - max(below) if below else min(above) - e
        gap_above = min(above) - e if above else e - max(below)
        e_lo = e - config.elevation_tolerance_spacings * gap_below
        e_hi = e + config.elevation_tolerance_spacings * gap_above
        a = phase_deg + int(j) * step
        for x, y, z in np.asarray(occluders, dtype=np.float64):
            dx, dy, dz = x - ox, y - oy, z - oz
            q_az = math.degrees(math.atan2(dy, dx))
            q_el = math.degrees(math.atan2(dz, math.sqrt(dx * dx + dy * dy)))
            d_az = (q_az - a + 180.0) % 360.0 - 180.0
            if abs(d_az) <= config.azimuth_tolerance_steps * step and e_lo <= q_el <= e_hi:
                out[n] = min(out[n], math.sqrt(dx * dx + dy * dy + dz * dz))
    return out


def occluded_mask(occluder_range: np.ndarray, return_range: np.ndarray, metres_per_unit: float,
                  config: OcclusionConfig) -> np.ndarray:
    """(N,) bool: the returns whose footprint holds a real point nearer than their range (canonical units,
    (N,)) by more than ``margin_m``; ``occluder_range`` from :func:`footprint_ranges`."""
    return np.asarray(occluder_range) < np.asarray(return_range, dtype=np.float64) - config.margin_m / metres_per_unit
