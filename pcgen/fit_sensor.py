"""``pcgen fit-sensor REAL --meshes SOURCE --lidar kitti --out fitted.toml``: fit the parametric drop and the
range noise of a sensor so that pose-replayed sweeps match real ones.

What is fitted: the ``[drop]`` section of the sensor (``base_rate``, ``grazing_start_deg``,
``grazing_rate``, ``far_rate``: :class:`pcgen.lidar.DropModel`) and ``range_noise_m``. Before that,
unless ``fit_columns`` is off, the number of ``columns`` is *measured*: the median azimuth step
between neighbouring returns of one ring of the real sweeps (:func:`pcgen.compare.azimuth_steps_deg`),
``columns = 360 / step`` rounded to a multiple of :data:`COLUMN_ROUNDING` (KITTI's HDL-64E at 10 Hz:
0.18 deg, 2000 columns, where the ``kitti`` preset says 4000; a drop model asked to absorb a
factor 2 of density would be fitted to the wrong thing). Everything else (beams, max range, FPA) is
the ``--lidar`` sensor's.

How: the vehicles of ``REAL`` are split by the sha256 of their instance id (sorted by it, the first
``fit_fraction`` of them, at least one, are the *fit* set, the rest *held out*, unless ``fit_vehicles``
names the fit set; both lists are in the report). Every sweep is replayed as ``pcgen render --poses REAL --meshes SOURCE`` replays it
(:mod:`pcgen.replay`: the sensor at the row's ``sensor_origin``, the row's ``metres_per_unit``, the row's
azimuth phase or the one drawn from ``(seed, instance id)``, culled to the mesh's box), cast once
without noise and drop; range noise and drop are then applied exactly as the renderer applies them
(:func:`pcgen.scan.scan_sweeps`: the per-sweep stream ``noise/<sweep_index>`` gives one normal and
one uniform number per return, the normal moves the return along its beam by ``range_noise_m``,
the uniform keeps it when below the keep probability), and the returns hidden by the real
occluders of ``REAL`` are removed as the replay removes them (``occlusion`` ``auto``, the default,
when the folder has occluder files: :mod:`pcgen.occlusion`; the nearest occluder in each return's
beam footprint is found once, the range test is redone per candidate on the noisy range), so every
candidate is the replay that sensor would write, at the cost of a few array operations. The objective over the fit sweeps is::

    J = median_s |ln((n_sim + 1) / (n_real + 1))| + W_DCD * mean_s DCD_s + W_ROUGH * |ln(rough_sim / rough_real)|

with DCD the density-aware Chamfer distance of :mod:`pcgen.compare` (metres, alpha per metre) and
``rough`` the median absolute second difference of the range along a ring (consecutive returns one
column apart, pooled over the sweeps, :func:`ring_roughness_m`): on smooth surfaces it is the
range noise (times about 1.65 for Gaussian noise), which counts and DCD barely see. The search is
coordinate descent over fixed grids (:data:`GRIDS`), starting from the ``--lidar`` values, over
``grazing_start_deg``, ``grazing_rate``, ``far_rate`` and ``range_noise_m`` in turn, each set to its
best grid value (ties keep the current value, else the smallest), until a pass changes nothing or
``passes`` are done. The base rate is *profiled*: for every candidate it is the grid value that best
matches the counts (the count term alone; exact and cheap, one sort per sweep), since base and far
drop trade against each other along a ridge that plain coordinate descent climbs slowly.
Deterministic (the streams come from ``seed``).

Then, unless ``learned_drop`` is ``off``, a learned per-ray drop (:mod:`pcgen.lidar.learned_drop`, a logistic
model on five features of each return) is fitted on the fit sweeps with the parametric drop off and the fitted
noise: labels "the real sweep has a return in this replayed return's beam footprint" for the returns that are
not occluded, one model per footprint of :data:`LABEL_TOLERANCES`, each bias profiled to the counts
(:data:`BIAS_OFFSETS`), the footprint with the lower objective kept (:func:`_fit_learned`). With ``auto`` it is
written only when its objective on the *held-out* vehicles is lower than the parametric fit's (``on``: always);
the report's ``learned_drop`` says what was tried, written, and why.

Writes the sensor as an ordinary TOML file (``--lidar fitted.toml`` reads it; every field
commented) and a JSON report (``report``, default beside it with suffix ``.json``): the split, the
start and fitted values, the measured column step, every pass, and before / after on the fit and the
held-out vehicles (median count ratio, median |ln ratio|, mean DCD, roughness; ``after`` is the written
sensor, ``parametric`` the parametric stage), and ``learned_drop``. Vehicles without a
mesh or whose sweeps all miss it are left out and listed (``failures``).

No torch, no mvdeepsdf (nearest neighbours: ``scipy.spatial.cKDTree`` through :mod:`pcgen.compare`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data_manifests.storage import Location, write_bytes_atomic
from pcgen.compare import azimuth_steps_deg, dcd_from_neighbours, elevation_deg, estimate_rings, read_sweeps
from pcgen.fit_sensor_config import FitSensorConfig  # re-exported: numpy-free, for the command line
from pcgen.lidar import DropModel, LidarConfig, SensorConfigError, resolve_lidar
from pcgen.lidar.learned_drop import FEATURES, fit_logistic, ray_features
from pcgen.occlusion import OcclusionConfig, footprint_ranges, occluded_mask

__all__ = ["FitSensorConfig", "FitError", "GRIDS", "PARAMETERS", "COLUMN_ROUNDING", "split_instances",
           "ring_roughness_m", "sensor_toml", "fit_sensor"]

PARAMETERS = ("base_rate", "grazing_start_deg", "grazing_rate", "far_rate", "range_noise_m")
"""The fitted parameters."""
SEARCHED = PARAMETERS[1:]
"""The parameters of the coordinate descent, in its order; ``base_rate`` is profiled: for every candidate,
the base rate of its grid that best matches the counts (:func:`_profile_base`)."""
GRIDS: dict[str, tuple[float, ...]] = {
    "base_rate": tuple(round(0.02 * k, 2) for k in range(41)),            # 0 .. 0.8
    "grazing_start_deg": tuple(float(v) for v in range(40, 90, 5)),       # 40 .. 85
    "grazing_rate": tuple(round(0.1 * k, 1) for k in range(11)),          # 0 .. 1
    "far_rate": tuple(round(0.1 * k, 1) for k in range(11)),              # 0 .. 1
    "range_noise_m": (0.0, 0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.06, 0.08),
}
"""The values each parameter may take (the search's resolution)."""
COLUMN_ROUNDING = 10
"""Measured columns are rounded to a multiple of this."""
W_DCD = 1.0
W_ROUGH = 0.5
DCD_SWEEPS = 64
"""The objective's DCD term is the mean over at most this many fit sweeps (evenly spread); reports use all."""
LABEL_TOLERANCES = (0.5, 1.0)
"""Footprint half-sizes (column steps and beam spacings) tried for the learned drop's labels: a replayed
return is labelled *kept* when the real sweep has a return in that footprint around its beam."""
BIAS_OFFSETS = tuple(round(0.05 * k, 2) for k in range(-60, 61))
"""Offsets (-3 .. 3) added to the logistic model's bias to match the fit sweeps' counts (profiled like the base rate)."""
LEARNED_DROP_MODES = ("auto", "on", "off")


class FitError(ValueError):
    """Nothing to fit (no usable vehicle, a bad sensor or fraction): one line, exit 2."""


# -- the split -------------------------------------------------------------------------------------------
def _hash(iid: str) -> str:
    return hashlib.sha256(iid.encode()).hexdigest()


def split_instances(ids: list[str], fraction: float, chosen: tuple[str, ...] = ()) -> tuple[list[str], list[str]]:
    """(fit, held out), each sorted: the ``chosen`` ids and the rest when ``chosen`` is given, else the ids
    sorted by sha256, the first ``max(1, round(fraction * n))`` fit.

    Raises :class:`FitError` when a chosen id is not among ``ids``."""
    if chosen:
        unknown = sorted(set(chosen) - set(ids))
        if unknown:
            raise FitError(f"--fit-vehicles: no vehicle {', '.join(unknown)} in the folder; its vehicles: "
                           + ", ".join(sorted(set(ids))))
        return sorted(set(chosen)), sorted(set(ids) - set(chosen))
    ranked = sorted(set(ids), key=lambda i: (_hash(i), i))
    k = min(len(ranked), max(1, int(round(fraction * len(ranked)))))
    return sorted(ranked[:k]), sorted(ranked[k:])


# -- statistics ------------------------------------------------------------------------------------------
def _sorted_second_differences(ring: np.ndarray, az: np.ndarray, x: np.ndarray, step_deg: float) -> np.ndarray:
    """|x[i-1] - 2 x[i] + x[i+1]| over consecutive returns of one ring, the arrays sorted by (ring, azimuth),
    where both azimuth gaps are positive and below 1.5 ``step_deg``."""
    if len(x) < 3:
        return np.zeros(0)
    gap, same = np.diff(az), np.diff(ring) == 0
    good = same & (gap > 1e-6) & (gap < 1.5 * step_deg)
    ok = good[:-1] & good[1:]
    return np.abs(x[:-2] - 2.0 * x[1:-1] + x[2:])[ok]


def _azimuth_deg(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    d = points - origin[None]
    return np.degrees(np.arctan2(d[:, 1], d[:, 0]))


def _ring_second_differences(points: np.ndarray, origin: np.ndarray, ring: np.ndarray, step_deg: float) -> np.ndarray:
    """|second difference of range| (metres) over consecutive returns of a ring whose azimuth gaps are both
    below 1.5 steps."""
    az = _azimuth_deg(points, origin)
    order = np.lexsort((az, ring))
    rng = np.linalg.norm(points - origin[None], axis=1)
    return _sorted_second_differences(ring[order], az[order], rng[order], step_deg)


def ring_roughness_m(clouds: list[tuple[np.ndarray, np.ndarray, np.ndarray]], step_deg: float) -> float:
    """Median |second difference of the range| along rings, metres, pooled over ``clouds`` of
    (points (N, 3) m, origin (3,) m, ring (N,)); NaN without any triple."""
    values = [_ring_second_differences(p, o, r, step_deg) for p, o, r in clouds if len(p) >= 3]
    v = np.concatenate(values) if values else np.zeros(0)
    return float(np.median(v)) if len(v) else math.nan


# -- replay once, then noise and drop per candidate ------------------------------------------------------
@dataclass
class _Sweep:
    key: tuple[str, int]
    mpu: float
    origin_u: np.ndarray
    """(3,) sensor origin, canonical units."""
    unit: np.ndarray
    """(N, 3) unit vectors from the origin to the noise-free returns."""
    range_u: np.ndarray
    """(N,) noise-free ranges, canonical units."""
    incidence: np.ndarray
    ring: np.ndarray
    normal: np.ndarray
    """(N,) the stream's standard normal numbers (range noise)."""
    uniform: np.ndarray
    """(N,) the stream's uniform numbers (drop)."""
    order: np.ndarray
    """Indices of the returns sorted by (ring, azimuth)."""
    az: np.ndarray
    """(N,) azimuth of each return from the origin, degrees (range noise does not change it)."""
    real_points: np.ndarray
    """(M, 3) metres."""
    real_origin: np.ndarray
    real_tree: Any
    occluder_range: np.ndarray
    """(N,) canonical range of the nearest real occluder in each return's beam footprint (``inf``: none, or
    occlusion off; :func:`pcgen.occlusion.footprint_ranges`)."""
    occlusion: OcclusionConfig
    column: np.ndarray
    """(N,) azimuth column of each return."""
    z_bounds: tuple[float, float]
    """The mesh box's lowest and highest z, canonical units (the learned drop's height feature)."""
    labels: dict[float, np.ndarray]
    """Per tolerance of :data:`LABEL_TOLERANCES` (when the learned drop is fitted): (N,) bool, the real sweep has a
    return in that footprint."""


def _cast(items, lidar: LidarConfig, seed: int, real: dict, failures: list[dict],
          occlusion: OcclusionConfig = OcclusionConfig(mode="off"), label_tolerances: tuple[float, ...] = ()) -> dict[str, list[_Sweep]]:
    """Noise-free replay of every item's sweeps with their streams (one list of sweeps per instance), with
    the nearest occluder of each return's footprint when ``occlusion`` is active and the learned drop's
    labels for each footprint of ``label_tolerances``."""
    from pcgen.meshes.sources import MeshError, load_mesh
    from pcgen.raycast import make_caster
    from pcgen.scan import scan_sweeps
    from pcgen.seeding import instance_rng
    from scipy.spatial import cKDTree

    clean = lidar.without_noise()
    out: dict[str, list[_Sweep]] = {}
    for item in items:
        iid = item.instance_id
        if item.problem is not None or item.mesh is None:
            failures.append({"instance_id": iid, "reason": item.problem or "no mesh"})
            continue
        scales = sorted({p.metres_per_unit for p in item.poses})
        if len(scales) != 1 or not scales[0] > 0:
            failures.append({"instance_id": iid, "reason": f"its rows give metres_per_unit {scales}; need one positive value"})
            continue
        try:
            loaded = load_mesh(item.mesh)
        except MeshError as exc:
            failures.append({"instance_id": iid, "reason": str(exc)})
            continue
        mpu = scales[0]
        mesh = dataclasses.replace(loaded.mesh, metres_per_unit=mpu)
        drawn = instance_rng(seed, iid, "phase").uniform(0.0, 360.0, len(item.poses))
        phases = [p.phase_deg if p.phase_deg is not None else float(d) for p, d in zip(item.poses, drawn)]
        origins = [np.asarray(p.origin, np.float64) for p in item.poses]
        caster = make_caster(mesh.vertices, mesh.faces, "open3d")
        z_bounds = (float(mesh.bounds[0][2]), float(mesh.bounds[1][2]))
        scans = scan_sweeps(caster, clean, origins, phases, mpu, [None] * len(origins), mesh.bounds)
        if not any(len(s) for s in scans):
            failures.append({"instance_id": iid, "reason": f"all {len(scans)} replayed sweeps have 0 points"})
            continue
        sweeps = []
        for p, origin, scan, phase in zip(item.poses, origins, scans, phases):
            key = (iid, p.sweep_index)
            if key not in real:
                continue
            rng = instance_rng(seed, iid, f"noise/{p.sweep_index}")
            n = len(scan)
            normal, uniform = rng.standard_normal(n), rng.random(n)  # the order scan._finish draws them
            pts = scan.points.astype(np.float64)
            rng_u = np.linalg.norm(pts - origin[None], axis=1)
            unit = (pts - origin[None]) / np.maximum(rng_u, 1e-12)[:, None]
            r = real[key]
            ring = scan.ring.astype(np.int64)
            az = _azimuth_deg(pts, origin)
            occ = np.full(n, np.inf)
            if occlusion.active and item.occluders is not None:
                occ = footprint_ranges(clean, phase, origin, scan.ring, scan.column,
                                       item.occluders.of_sweep(p.sweep_index), occlusion)
            labels = {t: np.isfinite(footprint_ranges(clean, phase, origin, scan.ring, scan.column, r.points / mpu,
                                                      OcclusionConfig(azimuth_tolerance_steps=t, elevation_tolerance_spacings=t)))
                      for t in label_tolerances}
            sweeps.append(_Sweep(key, mpu, origin, unit, rng_u, scan.incidence_deg.astype(np.float64), ring,
                                 normal, uniform, np.lexsort((az, ring)), az, r.points, r.origin,
                                 cKDTree(r.points) if len(r.points) else None, occ, occlusion,
                                 scan.column.astype(np.int64), z_bounds, labels))
        out[iid] = sweeps
    return out


def _hidden(s: _Sweep, rng_u: np.ndarray) -> np.ndarray:
    """(N,) bool: the returns of ``s`` at (noisy) ranges ``rng_u`` that its real occluders hide (the replay's test)."""
    return occluded_mask(s.occluder_range, rng_u.astype(np.float32), s.mpu, s.occlusion)


def _noisy_range(s: _Sweep, lidar: LidarConfig) -> np.ndarray:
    """(N,) the returns' ranges after ``lidar``'s range noise, canonical units (the renderer's arithmetic)."""
    if lidar.range_noise_m > 0:
        return np.maximum(s.range_u + s.normal * (lidar.range_noise_m / s.mpu), 0.0)
    return s.range_u


def _features(s: _Sweep, lidar: LidarConfig, rng_u: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """(N, 5) the learned drop's features of the returns at ranges ``rng_u`` (:func:`pcgen.lidar.learned_drop.ray_features`)."""
    z = s.origin_u[2] + s.unit[:, 2] * rng_u
    return ray_features(s.ring, s.column, lidar.columns, lidar.inclinations_deg, rng_u * s.mpu,
                        np.cos(np.radians(s.incidence)), z, s.z_bounds, ~hidden)


def _keep_probability(s: _Sweep, lidar: LidarConfig, rng_u: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """(N,) keep probability of each return under ``lidar``'s drop (parametric times learned), as the renderer."""
    p = lidar.drop.keep_probability(s.incidence, rng_u * s.mpu, lidar.max_range_m)
    if lidar.drop.learned is not None:
        p = p * lidar.drop.learned.keep_probability(_features(s, lidar, rng_u, hidden))
    return p


def _simulate(s: _Sweep, lidar: LidarConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept mask, ranges in canonical units, points in metres of the kept returns) of one sweep under
    ``lidar``'s noise and drop (the renderer's arithmetic)."""
    rng_u = _noisy_range(s, lidar)
    hidden = _hidden(s, rng_u)
    keep = np.ones(len(rng_u), bool)
    if not lidar.drop.is_off:
        keep = s.uniform < _keep_probability(s, lidar, rng_u, hidden)
    keep &= ~hidden
    pts = (s.origin_u[None] + s.unit[keep] * rng_u[keep][:, None]) * s.mpu
    return keep, rng_u, pts


def _profile_base(sweeps: list[_Sweep], lidar: LidarConfig) -> float:
    """The base rate of :data:`GRIDS` that minimises the count term, the other parameters as in ``lidar``.

    A return is kept when ``u < (1 - base) p`` (``p`` the keep probability without base drop), i.e. when
    ``u / p < 1 - base``: the counts of every grid value come from one sort per sweep. Ties: the smallest rate.
    """
    grid = np.asarray(GRIDS["base_rate"], np.float64)
    other = dataclasses.replace(lidar, drop=dataclasses.replace(lidar.drop, base_rate=0.0))
    terms = []
    for s in sweeps:
        rng_u = _noisy_range(s, lidar)
        hidden = _hidden(s, rng_u)
        p = _keep_probability(s, other, rng_u, hidden)
        with np.errstate(divide="ignore"):
            q = np.sort(np.where((p > 0) & ~hidden, s.uniform / np.maximum(p, 1e-300), np.inf))
        counts = np.searchsorted(q, 1.0 - grid, side="left")
        terms.append(np.abs(np.log((counts + 1.0) / (len(s.real_points) + 1.0))))
    score = np.median(np.stack(terms), axis=0)
    return float(grid[int(np.flatnonzero(score <= score.min() + 1e-12)[0])])


def _dcd_subset(n: int) -> set[int]:
    """Indices of the sweeps the objective's DCD term uses: at most :data:`DCD_SWEEPS`, evenly spread."""
    if n <= DCD_SWEEPS:
        return set(range(n))
    return {int(k) for k in np.linspace(0, n - 1, DCD_SWEEPS).round()}


def _measure(sweeps: list[_Sweep], lidar: LidarConfig, alpha: float, real_rough: float, step_deg: float,
             dcd_on: set[int] | None = None) -> dict:
    """Counts, DCD (over ``dcd_on``, default all sweeps), roughness and the objective of ``sweeps`` under ``lidar``."""
    from scipy.spatial import cKDTree

    ratios, logs, smooth, dcds, second = [], [], [], [], []
    for k, s in enumerate(sweeps):
        keep, rng_u, pts = _simulate(s, lidar)
        ns, nr = len(pts), len(s.real_points)
        ratios.append(ns / nr if nr else math.inf)
        logs.append(abs(math.log(ns / nr)) if ns and nr else math.inf)
        smooth.append(abs(math.log((ns + 1) / (nr + 1))))
        if dcd_on is None or k in dcd_on:
            if ns and nr:
                d_sr, i_sr = s.real_tree.query(pts, k=1)
                d_rs, i_rs = cKDTree(pts).query(s.real_points, k=1)
                dcds.append(dcd_from_neighbours(np.asarray(d_sr), np.asarray(i_sr), np.asarray(d_rs), np.asarray(i_rs), alpha))
            else:
                dcds.append(0.0 if ns == nr else 1.0)
        o = s.order[keep[s.order]]
        second.append(_sorted_second_differences(s.ring[o], s.az[o], rng_u[o] * s.mpu, step_deg))
    v = np.concatenate(second) if second else np.zeros(0)
    rough = float(np.median(v)) if len(v) else math.nan
    rough_term = abs(math.log(rough / real_rough)) if rough > 0 and real_rough > 0 else 0.0
    out = {
        "sweeps": len(sweeps),
        "median_count_ratio": float(np.median(ratios)) if ratios else None,
        "median_abs_log_count_ratio": float(np.median(logs)) if logs else None,
        "dcd_mean": float(np.mean(dcds)) if dcds else None,
        "roughness_sim_m": rough if math.isfinite(rough) else None,
        "roughness_real_m": real_rough if math.isfinite(real_rough) else None,
    }
    out["objective"] = (float(np.median(smooth)) + W_DCD * (out["dcd_mean"] or 0.0) + W_ROUGH * rough_term) if smooth else None
    return out


def _with(lidar: LidarConfig, name: str, value: float) -> LidarConfig:
    if name == "range_noise_m":
        return dataclasses.replace(lidar, range_noise_m=float(value))
    return dataclasses.replace(lidar, drop=dataclasses.replace(lidar.drop, **{name: float(value)}))


def _value(lidar: LidarConfig, name: str) -> float:
    return float(lidar.range_noise_m if name == "range_noise_m" else getattr(lidar.drop, name))


def _params(lidar: LidarConfig) -> dict[str, float]:
    return {p: _value(lidar, p) for p in PARAMETERS}


# -- the learned drop ------------------------------------------------------------------------------------
def _logit(u: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(u) - np.log1p(-u)


def _profile_bias(sweeps: list[_Sweep], lidar: LidarConfig) -> float:
    """The offset of :data:`BIAS_OFFSETS` that, added to the bias of ``lidar``'s learned drop (its parametric
    drop off), best matches the counts of ``sweeps`` (the count term alone; ties: the smallest offset in size).

    A return is kept when ``u < sigmoid(z + offset)``, i.e. when ``logit(u) - z < offset``: one sort per sweep."""
    model = lidar.drop.learned
    offsets = np.asarray(BIAS_OFFSETS, np.float64)
    terms = []
    for s in sweeps:
        rng_u = _noisy_range(s, lidar)
        hidden = _hidden(s, rng_u)
        z = model.bias + _features(s, lidar, rng_u, hidden) @ model.weights
        q = np.sort((_logit(s.uniform) - z)[~hidden])
        counts = np.searchsorted(q, offsets, side="left")
        terms.append(np.abs(np.log((counts + 1.0) / (len(s.real_points) + 1.0))))
    score = np.median(np.stack(terms), axis=0)
    best = np.flatnonzero(score <= score.min() + 1e-12)
    return float(offsets[best[np.argmin(np.abs(offsets[best]))]])


def _fit_learned(sweeps: list[_Sweep], lidar: LidarConfig, evaluate) -> tuple[LidarConfig, dict]:
    """The learned drop fitted on ``sweeps``: ``lidar`` (the parametric fit) with its parametric drop off and a
    :class:`~pcgen.lidar.learned_drop.LearnedDrop` instead, and what was tried.

    For each label footprint of :data:`LABEL_TOLERANCES`: logistic regression of "the real sweep has a return in
    this replayed return's footprint" on the features of the replayed returns that are not occluded (at the
    fitted range noise), then the bias profiled to the counts (:func:`_profile_bias`); the footprint with the
    lower objective (``evaluate``) is kept."""
    base = dataclasses.replace(lidar, drop=DropModel())
    tried: dict[str, dict] = {}
    best = None
    for t in LABEL_TOLERANCES:
        xs, ys = [], []
        for s in sweeps:
            rng_u = _noisy_range(s, base)
            hidden = _hidden(s, rng_u)
            xs.append(_features(s, base, rng_u, hidden)[~hidden])
            ys.append(s.labels[t][~hidden])
        y = np.concatenate(ys)
        model = fit_logistic(np.concatenate(xs), y)
        offset = _profile_bias(sweeps, dataclasses.replace(base, drop=DropModel(learned=model)))
        candidate = dataclasses.replace(base, drop=DropModel(learned=dataclasses.replace(model, bias=model.bias + offset)))
        objective = evaluate(candidate)["objective"]
        tried[f"{t:g}"] = {"returns": int(len(y)), "labelled_kept": float(y.mean()) if len(y) else None,
                           "bias_offset": offset, "objective": objective,
                           "model": dataclasses.asdict(candidate.drop.learned)}
        if best is None or objective < best[0] - 1e-12:
            best = (objective, t, candidate)
    return best[2], {"label_tolerances": tried, "chosen_tolerance": best[1]}


# -- the TOML --------------------------------------------------------------------------------------------
def _toml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string is a TOML basic string


def sensor_toml(lidar: LidarConfig, notes: dict) -> str:
    """The sensor as a commented TOML file that :func:`pcgen.lidar.load_sensor_file` reads back to ``lidar``."""
    incl = list(lidar.inclinations_deg)
    rows = [", ".join(repr(float(v)) for v in incl[i:i + 8]) for i in range(0, len(incl), 8)]
    d = lidar.drop
    lines = [
        f"# Fitted by `pcgen fit-sensor` ({notes['when']}) from the {notes['start']} sensor on {notes['real']}",
        f"# with meshes {notes['meshes']}; fit vehicles: {notes['fit_count']}, held out: {notes['held_out_count']}",
        f"# (report: {notes['report']}). Beams, max range and FPA are the {notes['start']} sensor's.",
        f"name = {_toml_str(lidar.name)}",
        f"description = {_toml_str(lidar.description)}",
        f"kind = {_toml_str(lidar.kind)}",
        f"columns = {lidar.columns}                 # azimuth steps per revolution; {notes['columns_note']}",
        f"max_range_m = {lidar.max_range_m!r}            # returns beyond this are not recorded (from {notes['start']})",
        f"range_noise_m = {lidar.range_noise_m!r}          # Gaussian range noise sigma, metres (fitted: ring roughness)",
        f"beam_divergence_mrad = {lidar.beam_divergence_mrad!r}   # full cone angle of one beam (from {notes['start']})",
        f"fpa_subrays = {lidar.fpa_subrays}               # First Peak Averaging sub-rays per beam (from {notes['start']})",
        f"fpa_gap_m = {lidar.fpa_gap_m!r}               # sub-ray hits within this gap of the nearest form the first peak",
        f"# beam inclinations, degrees, ring 0 first (from {notes['start']})",
        "inclinations_deg = [",
        *[f"    {r}," for r in rows],
        "]",
        "",
        ("[drop]                         # parametric ray drop, fitted by coordinate descent (pcgen/fit_sensor.py)"
         if d.learned is None else
         "[drop]                         # parametric ray drop: off, the learned model below replaces it"),
        f"base_rate = {d.base_rate!r}               # probability that any return is dropped",
        f"grazing_start_deg = {d.grazing_start_deg!r}      # grazing drop grows quadratically from this incidence ...",
        f"grazing_rate = {d.grazing_rate!r}            # ... to this drop probability at 90 deg incidence",
        f"far_rate = {d.far_rate!r}                # drop probability at max_range_m (quadratic in range)",
    ]
    if d.learned is not None:
        m = d.learned
        lines += [
            "",
            "[drop.learned]                 # learned per-ray drop (pcgen/lidar/learned_drop.py), fitted by logistic regression:",
            "                               # keep = sigmoid(bias + sum of weight * feature), times the [drop] rates above",
            f"bias = {m.bias!r}",
            f"log_range_m = {m.log_range_m!r}          # weight of ln(range in metres)",
            f"cos_incidence = {m.cos_incidence!r}        # weight of |cos| of the incidence angle",
            f"inclination_deg = {m.inclination_deg!r}      # weight of the beam's inclination, degrees",
            f"height_fraction = {m.height_fraction!r}      # weight of the height in the mesh box (0 bottom, 1 roof)",
            f"neighbour_fraction = {m.neighbour_fraction!r}   # weight of the share of the 24 neighbouring beams that return",
        ]
    return "\n".join(lines) + "\n"


# -- the fit ---------------------------------------------------------------------------------------------
def _real_step(real_sweeps: dict, table: np.ndarray, keys) -> float | None:
    steps = []
    for key in keys:
        c = real_sweeps[key]
        if len(c.points) < 5:
            continue
        ring = c.ring if len(c.ring) and np.all(c.ring >= 0) else estimate_rings(elevation_deg(c.points, c.origin), table)[0]
        steps += azimuth_steps_deg(c.points, c.origin, ring)
    return float(np.median(steps)) if steps else None


def _real_rough(real_sweeps: dict, table: np.ndarray, keys, step_deg: float) -> float:
    clouds = []
    for key in keys:
        c = real_sweeps[key]
        if len(c.points) < 3:
            continue
        ring = c.ring if len(c.ring) and np.all(c.ring >= 0) else estimate_rings(elevation_deg(c.points, c.origin), table)[0]
        clouds.append((c.points, c.origin, ring))
    return ring_roughness_m(clouds, step_deg)


def fit_sensor(real: Location, meshes: str, out: str | Path, config: FitSensorConfig = FitSensorConfig(),
               report: str | Path | None = None, on_progress=None) -> dict:
    """Fit the sensor (module docstring), write ``out`` (TOML) and ``report`` (JSON); returns the report.

    Raises :class:`FitError` (nothing to fit), :class:`~data_manifests.opener.DatasetError` (bad folder),
    :class:`~pcgen.meshes.sources.MeshError` (mesh source unusable)."""
    from pcgen.replay import plan_replay

    start_time = time.perf_counter()
    if not 0.0 < config.fit_fraction <= 1.0:
        raise FitError(f"--fit-fraction {config.fit_fraction}: give a share in (0, 1]")
    if config.learned_drop not in LEARNED_DROP_MODES:
        raise FitError(f"--learned-drop {config.learned_drop!r}: choose {', '.join(LEARNED_DROP_MODES)}")
    try:
        start = resolve_lidar(config.lidar)
    except SensorConfigError as exc:
        raise FitError(str(exc)) from exc
    out = Path(out)
    report_path = Path(report) if report is not None else out.with_suffix(".json")
    try:
        occlusion = OcclusionConfig(mode=config.occlusion)
    except ValueError as exc:
        raise FitError(str(exc)) from exc
    real_sweeps, real_info = read_sweeps(real)
    plan = plan_replay(real, meshes, occluders=occlusion.mode != "off")
    occlusion = occlusion.resolved(sum(it.occluders is not None for it in plan.items))
    fit_ids, held_ids = split_instances([it.instance_id for it in plan.items], config.fit_fraction, config.fit_vehicles)
    table = np.asarray(start.inclinations_deg, np.float64)
    keys = {g: sorted(k for k in real_sweeps if k[0] in set(ids)) for g, ids in (("fit", fit_ids), ("held_out", held_ids))}

    sensor = start
    step_real = _real_step(real_sweeps, table, keys["fit"])
    columns_note = f"from {start.name}"
    if config.fit_columns and step_real:
        columns = max(COLUMN_ROUNDING, int(round(360.0 / step_real / COLUMN_ROUNDING)) * COLUMN_ROUNDING)
        columns_note = (f"measured: median azimuth step of the real fit sweeps {step_real:.4f} deg "
                        f"(360 / step rounded to {COLUMN_ROUNDING}s; {start.name}: {start.columns})")
        sensor = dataclasses.replace(sensor, columns=columns)
    step_fit = sensor.azimuth_step_deg
    failures: list[dict] = []
    by_id = {it.instance_id: it for it in plan.items}
    cast = _cast([by_id[i] for i in fit_ids + held_ids], sensor, config.seed, real_sweeps, failures, occlusion,
                 LABEL_TOLERANCES if config.learned_drop != "off" else ())
    groups = {g: [s for i in ids for s in cast.get(i, [])] for g, ids in (("fit", fit_ids), ("held_out", held_ids))}
    if not groups["fit"]:
        raise FitError(f"{real}: no fit vehicle could be replayed ({len(failures)} failures"
                       + (f": {failures[0]['instance_id']}: {failures[0]['reason']}" if failures else "") + ")")
    rough_real = {g: _real_rough(real_sweeps, table, [s.key for s in groups[g]], step_real or step_fit) for g in groups}  # the real step: its own neighbours

    cache: dict[tuple, dict] = {}
    dcd_subset = _dcd_subset(len(groups["fit"]))

    def profiled(lidar: LidarConfig) -> LidarConfig:
        return _with(lidar, "base_rate", _profile_base(groups["fit"], lidar))

    def evaluate(lidar: LidarConfig) -> dict:
        key = (*_params(lidar).values(), lidar.drop.learned)
        if key not in cache:
            cache[key] = _measure(groups["fit"], lidar, config.alpha_per_m, rough_real["fit"], step_fit, dcd_subset)
        return cache[key]

    passes = []
    objective_start = evaluate(sensor)["objective"]
    current = profiled(sensor)
    for n in range(config.passes):
        changed = []
        for name in SEARCHED:
            now = _value(current, name)
            grid = sorted(set(GRIDS[name]) | {now})
            candidates = {v: profiled(_with(current, name, v)) for v in grid}
            scored = [(evaluate(c)["objective"], v) for v, c in candidates.items()]
            best_obj = min(o for o, _ in scored)
            here = next(o for o, v in scored if v == now)
            new = now if here <= best_obj + 1e-12 else min(v for o, v in scored if o <= best_obj + 1e-12)
            before_base = current.drop.base_rate
            current = candidates[new]
            if new != now or current.drop.base_rate != before_base:
                changed.append({"parameter": name, "from": now, "to": new, "base_rate": current.drop.base_rate,
                                "objective": evaluate(current)["objective"]})
            if on_progress is not None:
                on_progress(n, name, _params(current), evaluate(current)["objective"])
        passes.append({"pass": n + 1, "changes": changed, "objective": evaluate(current)["objective"],
                       "parameters": _params(current)})
        if not changed:
            break
    fitted = dataclasses.replace(current, name=out.stem, description=(
        f"{start.name} fitted to {Path(str(real)).name} by pcgen fit-sensor: {sensor.columns} columns, "
        f"drop {current.drop.base_rate:g}/{current.drop.grazing_rate:g} from {current.drop.grazing_start_deg:g} deg/"
        f"{current.drop.far_rate:g}, noise {current.range_noise_m:g} m"))

    def compare_all(lidar: LidarConfig) -> dict:
        res = {}
        for g in groups:
            if groups[g]:
                res[g] = _measure(groups[g], lidar, config.alpha_per_m, rough_real[g], step_fit)
            else:
                res[g] = None
        return res

    # "before" is the start sensor as it is (its own columns): replayed again when the columns changed
    if sensor.columns != start.columns:
        before_cast = _cast([by_id[i] for i in fit_ids + held_ids], start, config.seed, real_sweeps, [], occlusion)
        before_groups = {g: [s for i in ids for s in before_cast.get(i, [])] for g, ids in (("fit", fit_ids), ("held_out", held_ids))}
        before = {g: (_measure(before_groups[g], start, config.alpha_per_m, rough_real[g], start.azimuth_step_deg)
                      if before_groups[g] else None) for g in groups}
        columns_only = compare_all(sensor)
    else:
        before, columns_only = compare_all(start), None
    after = compare_all(fitted)
    parametric = after
    learned_info: dict[str, Any] = {"mode": config.learned_drop}
    written = fitted
    if config.learned_drop != "off":
        candidate, info = _fit_learned(groups["fit"], fitted, evaluate)
        candidate = dataclasses.replace(candidate, name=out.stem, description=(
            f"{start.name} fitted to {Path(str(real)).name} by pcgen fit-sensor: {sensor.columns} columns, "
            f"learned drop (logistic on {len(FEATURES)} features), noise {fitted.range_noise_m:g} m"))
        learned_after = compare_all(candidate)
        held_p = (parametric.get("held_out") or {}).get("objective")
        held_l = (learned_after.get("held_out") or {}).get("objective")
        if config.learned_drop == "on":
            adopted, reason = True, "--learned-drop on"
        elif held_p is None or held_l is None:
            adopted, reason = False, "no held-out vehicle to judge it on: the parametric fit is written"
        else:
            adopted = held_l < held_p
            reason = (f"held-out objective {held_l:.4f} (learned) vs {held_p:.4f} (parametric): "
                      + ("the learned drop is written" if adopted else "the parametric fit is written"))
        learned_info.update(info, fit=learned_after["fit"], held_out=learned_after["held_out"], adopted=adopted,
                            reason=reason, model=dataclasses.asdict(candidate.drop.learned))
        if adopted:
            written, after = candidate, learned_after

    report_obj = {
        "real": real_info,
        "meshes": meshes,
        "start_sensor": start.name,
        "start": {"columns": start.columns, **_params(start)},
        "fitted": {"columns": written.columns, **_params(written),
                   "learned": dataclasses.asdict(written.drop.learned) if written.drop.learned is not None else None},
        "config": dataclasses.asdict(config),
        "split": {"rule": ("the vehicles of --fit-vehicles fit, the rest held out" if config.fit_vehicles else
                           f"vehicles sorted by sha256(instance_id); the first max(1, round({config.fit_fraction} * n)) fit, "
                           "the rest held out"), "fit": fit_ids, "held_out": held_ids},
        "columns": {"measured_step_deg": step_real, "fitted": config.fit_columns},
        "occlusion": occlusion.to_dict(),
        "objective": {"formula": "median |ln((n_sim + 1) / (n_real + 1))| + W_DCD * mean DCD + W_ROUGH * |ln(rough_sim / rough_real)|",
                      "W_DCD": W_DCD, "W_ROUGH": W_ROUGH, "dcd_sweeps": len(dcd_subset), "alpha_per_m": config.alpha_per_m, "grids": {k: list(v) for k, v in GRIDS.items()}},
        "objective_start": objective_start,
        "passes": passes,
        "evaluations": len(cache),
        "before": before,
        "columns_only": columns_only,
        "after": after,
        "parametric": parametric,
        "learned_drop": learned_info,
        "failures": failures,
        "sensor_file": str(out),
        "seconds": None,
    }
    notes = {"when": time.strftime("%Y-%m-%d"), "start": start.name, "real": real_info["location"], "meshes": meshes,
             "fit_count": len(fit_ids), "held_out_count": len(held_ids), "report": report_path.name,
             "columns_note": columns_note}
    text = sensor_toml(written, notes)
    write_bytes_atomic(out, text.encode())
    report_obj["seconds"] = round(time.perf_counter() - start_time, 2)
    write_bytes_atomic(report_path, (json.dumps(report_obj, indent=1, allow_nan=False, default=str) + "\n").encode())
    return report_obj
