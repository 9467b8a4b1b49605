"""``pcgen compare SIM REAL --out DIR``: how close simulated sweeps are to real ones, sweep by sweep.

The two folders are sweep folders (read through the verifying opener, :func:`data_manifests.opener.open_dataset`):
typically ``REAL`` is ``pcgen extract`` output and ``SIM`` its pose replay (``pcgen render --poses REAL``),
so both hold the same ``(instance_id, sweep_index)`` keys in the same canonical box frame. Over the
sweeps the two share:

- **point counts** and the count ratio ``sim / real`` (with ``|ln ratio|``);
- the **density-aware Chamfer distance** (DCD, Wu et al. 2021, "Density-aware Chamfer Distance as a
  Comprehensive Metric for Point Cloud Completion"), :func:`dcd`::

      DCD(S1, S2) = 1/2 [ 1/|S1| sum_{x in S1} (1 - exp(-alpha |x - y^|) / n_y^)
                        + 1/|S2| sum_{y in S2} (1 - exp(-alpha |y - x^|) / n_x^) ]

  where ``y^`` is the nearest neighbour of ``x`` in ``S2`` and ``n_y^`` how many points of ``S1``
  have that same nearest neighbour (and the other way round). It lies in [0, 1): 0 for two equal
  sets of distinct points, near 1 when the sets are far apart, and it grows when one set is denser
  than the other where they overlap (``n`` > 1), which plain Chamfer does not see. Distances are
  Euclidean in **metres** in the box frame (canonical units times each row's ``metres_per_unit``),
  and ``alpha`` is per metre: the default :data:`ALPHA_PER_M` = 10 puts ``exp(-1)`` at 10 cm, about
  the size of the frame disagreement of replayed KITTI sweeps (6 to 14 cm) and of the HDL-64E's
  beam spacing at 15 m (0.34 deg: 9 cm). The paper's alpha = 1000 goes with the *squared*
  distances of its reference code on shapes of unit size: ``exp(-1)`` at 0.032 units, 14 cm on a
  4.5 m car, the same order. :func:`dcd_reference` is the same formula by brute force (tested equal);
- both **one-sided mean nearest-neighbour distances** in metres: sim -> real (how far simulated
  points lie from real ones) and real -> sim (how much of the real sweep the simulation covers);
- the distributions of **range** (metres, from the row's ``sensor_origin``), **elevation**
  (``atan2(dz, hypot(dx, dy))`` from the sensor origin, degrees; the box frame is level) and
  **incidence** (where rows have it: rendered rows; real rows hold NaN);
- the **azimuth step** between neighbouring returns of a ring (median per ring, then over rings and
  sweeps: the sensor's column spacing as the data show it, :func:`azimuth_steps_deg`);
- **returns per ring**. Rows whose ``ring`` is -1 (real KITTI rows) get their ring estimated from the
  elevation against the ``--lidar`` beam table, :func:`estimate_rings`: the nearest beam
  inclination, after removing one elevation offset per sweep (the real sensor's beams lie a
  fraction of a beam spacing off the nominal table and its lasers are not all at the origin, so a
  sweep's elevations sit at a shifted copy of the table; the offset is the shift within half a
  beam spacing that brings the elevations closest to the table, ``ring_offset=False`` keeps 0).
  Rows with rings keep them; the estimator is also run on them, and its agreement with their true
  rings is reported (``ring_estimate_agreement``).

Writes ``DIR/sweeps.csv`` (one line per shared sweep), ``DIR/summary.json``, ``DIR/report.md`` and
``DIR/figures/*.png`` (a few sweeps chosen by real point count, sim and real overlaid in side and
top views; histograms of range, elevation, incidence and ring), all atomically. Sweeps of one folder
without a counterpart in the other are counted and named in the summary (``unmatched``).

No torch, no mvdeepsdf: nearest neighbours come from ``scipy.spatial.cKDTree``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from data_manifests.opener import open_dataset
from data_manifests.storage import Location, write_bytes_atomic
from pcgen.compare_config import ALPHA_PER_M, CompareConfig  # re-exported: numpy-free, for the command line

__all__ = [
    "ALPHA_PER_M", "CompareConfig", "CompareError", "SweepCloud", "dcd", "dcd_reference", "dcd_from_neighbours", "nn_distances",
    "elevation_deg", "estimate_rings", "read_sweeps", "compare_sweeps", "compare_folders",
    "SWEEPS_CSV", "SUMMARY_JSON", "REPORT_MD",
]

SWEEPS_CSV, SUMMARY_JSON, REPORT_MD, FIGURES = "sweeps.csv", "summary.json", "report.md", "figures"
RANGE_EDGES_M = np.arange(0.0, 80.0 + 1e-9, 1.0)
ELEVATION_EDGES_DEG = np.arange(-26.0, 4.0 + 1e-9, 0.25)
INCIDENCE_EDGES_DEG = np.arange(0.0, 90.0 + 1e-9, 2.0)
OFFSET_SAMPLE = 4000
"""The ring offset of a sweep is searched on at most about this many of its returns (every k-th)."""
READ_COLUMNS = ("instance_id", "sweep_index", "points", "ring", "incidence_deg", "sensor_origin", "metres_per_unit",
                "is_real", "frame_id")


class CompareError(ValueError):
    """Nothing to compare (no shared sweeps, an unusable sensor): the command's one-line error, exit 2."""


@dataclass
class SweepCloud:
    """One sweep, in metres in the canonical box frame."""

    points: np.ndarray
    """(N, 3) float64, metres."""
    origin: np.ndarray
    """(3,) sensor origin, metres."""
    ring: np.ndarray
    """(N,) int: the row's rings (-1 where unknown)."""
    incidence_deg: np.ndarray
    """(N,) float (NaN where unknown)."""
    metres_per_unit: float
    frame_id: str | None = None
    is_real: bool = False
    estimated: dict = field(default_factory=dict)


# -- metrics -----------------------------------------------------------------------------------------------
def _tree(points: np.ndarray):
    from scipy.spatial import cKDTree

    return cKDTree(points)


def nn_distances(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of each point of ``a`` (N, 3) to its nearest point of ``b`` (M, 3), M > 0."""
    d, i = _tree(np.asarray(b, np.float64)).query(np.asarray(a, np.float64), k=1)
    return np.asarray(d, np.float64), np.asarray(i, np.int64)


def _dcd_side(d: np.ndarray, idx: np.ndarray, m: int, alpha: float) -> float:
    n_hat = np.bincount(idx, minlength=m)[idx]
    return float(np.mean(1.0 - np.exp(-alpha * d) / n_hat))


def dcd_from_neighbours(da: np.ndarray, ia: np.ndarray, db: np.ndarray, ib: np.ndarray, alpha: float) -> float:
    """:func:`dcd` from the nearest neighbours of both sides: ``(da, ia)`` of a in b, ``(db, ib)`` of b in a."""
    return 0.5 * (_dcd_side(da, ia, len(db), alpha) + _dcd_side(db, ib, len(da), alpha))


def dcd(a: np.ndarray, b: np.ndarray, alpha: float = ALPHA_PER_M) -> float:
    """Density-aware Chamfer distance of point sets ``a`` (N, 3) and ``b`` (M, 3) (module docstring).

    Units: ``alpha`` is per unit of the points (per metre for metres). An empty set against a non-empty
    one gives 1 (each side's supremum), two empty sets 0.
    """
    a, b = np.asarray(a, np.float64).reshape(-1, 3), np.asarray(b, np.float64).reshape(-1, 3)
    if len(a) == 0 or len(b) == 0:
        return 0.0 if len(a) == len(b) else 1.0
    return dcd_from_neighbours(*nn_distances(a, b), *nn_distances(b, a), alpha)


def dcd_reference(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], alpha: float = ALPHA_PER_M) -> float:
    """:func:`dcd` written out: every pair by hand, counts in a Counter (slow; for tests)."""
    a = [tuple(float(v) for v in p) for p in a]
    b = [tuple(float(v) for v in p) for p in b]
    if not a or not b:
        return 0.0 if len(a) == len(b) else 1.0

    def side(own: list, other: list) -> float:
        nearest = []
        for x in own:
            best, best_j = math.inf, -1
            for j, y in enumerate(other):
                d = math.dist(x, y)
                if d < best:
                    best, best_j = d, j
            nearest.append((best_j, best))
        n_hat = Counter(j for j, _ in nearest)  # how many points of `own` share that nearest neighbour
        return sum(1.0 - math.exp(-alpha * d) / n_hat[j] for j, d in nearest) / len(own)

    return 0.5 * (side(a, b) + side(b, a))


def elevation_deg(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N,) elevation of each point seen from ``origin``: atan2(dz, hypot(dx, dy)), degrees."""
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)[None]
    return np.degrees(np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1])))


def _nearest_beam(elev: np.ndarray, table: np.ndarray) -> np.ndarray:
    order = np.argsort(table)
    s = table[order]
    j = np.clip(np.searchsorted(s, elev), 1, len(s) - 1)
    left_closer = np.abs(elev - s[j - 1]) <= np.abs(s[j] - elev)
    return order[np.where(left_closer, j - 1, j)]


def estimate_rings(elevations: np.ndarray, inclinations_deg: Sequence[float], offset: bool = True,
                   min_points: int = 20) -> tuple[np.ndarray, float]:
    """(ring of each elevation, offset in degrees): the nearest beam of the table to ``elevation - offset``.

    With ``offset``, the offset is searched over half a (median) beam spacing either side of 0 in steps
    of 1/100 spacing, minimising the mean squared distance of the shifted elevations to their nearest
    beam (ties: the smallest |offset|); sweeps of fewer than ``min_points`` points keep 0. A shift by a
    whole spacing cannot be told from none in a block of evenly spaced beams, hence the half spacing.
    """
    table = np.asarray(inclinations_deg, np.float64)
    elev = np.asarray(elevations, np.float64)
    if len(table) == 0:
        raise CompareError("the sensor has no beams")
    best = 0.0
    if offset and len(table) > 1 and len(elev) >= min_points:
        spacing = float(np.median(np.diff(np.sort(table))))
        grid = np.linspace(-0.5, 0.5, 101) * spacing
        grid = grid[np.argsort(np.abs(grid), kind="stable")]  # ties: the smallest |offset| first
        sample = elev[:: max(1, len(elev) // OFFSET_SAMPLE)]  # every k-th return: enough for one number
        shifted = (sample[None, :] - grid[:, None]).ravel()
        residual = (shifted - table[_nearest_beam(shifted, table)]).reshape(len(grid), -1)
        best = float(grid[int(np.argmin(np.mean(residual ** 2, axis=1)))])
    return _nearest_beam(elev - best, table).astype(np.int64), best


# -- reading -----------------------------------------------------------------------------------------------
def _values(col: pa.ChunkedArray | pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(flat values, offsets) of a list column."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    offsets = np.asarray(arr.offsets)
    flat = arr.values
    if pa.types.is_fixed_size_list(flat.type):
        flat = flat.flatten()
    return np.asarray(flat.to_numpy(zero_copy_only=False)), offsets


def read_sweeps(folder: Location) -> tuple[dict[tuple[str, int], SweepCloud], dict]:
    """Every sweep of a sweep folder (verifying opener) by ``(instance_id, sweep_index)``, in metres."""
    import pyarrow.compute as pc  # here: the pcgen command line imports this module at start-up

    dataset = open_dataset(folder, "sweeps")
    names = [c for c in READ_COLUMNS if c in dataset.kind.schema.names]
    table = dataset.read_table(names)
    ids = table.column("instance_id").to_pylist()
    idx = table.column("sweep_index").to_pylist()
    mpu = np.asarray(table.column("metres_per_unit").to_numpy(), np.float64)
    origins = np.asarray(pc.list_flatten(table.column("sensor_origin")).to_numpy(), np.float64).reshape(-1, 3)
    pts, p_off = _values(table.column("points"))
    pts = pts.astype(np.float64).reshape(-1, 3)
    ring, r_off = _values(table.column("ring"))
    inc, i_off = _values(table.column("incidence_deg"))
    frames = table.column("frame_id").to_pylist() if "frame_id" in names else [None] * len(ids)
    real = table.column("is_real").to_pylist()
    out: dict[tuple[str, int], SweepCloud] = {}
    for k, key in enumerate(zip(ids, idx)):
        s = mpu[k]
        out[(key[0], int(key[1]))] = SweepCloud(
            points=pts[p_off[k]:p_off[k + 1]] * s, origin=origins[k] * s,
            ring=ring[r_off[k]:r_off[k + 1]].astype(np.int64), incidence_deg=inc[i_off[k]:i_off[k + 1]].astype(np.float64),
            metres_per_unit=float(s), frame_id=frames[k], is_real=bool(real[k]))
    info = {"location": str(dataset.location), "config_hash": dataset.config_hash, "sweeps": len(out),
            "instances": len(set(ids))}
    return out, info


# -- comparing ---------------------------------------------------------------------------------------------
def _rings(cloud: SweepCloud, table: np.ndarray, offset: bool) -> tuple[np.ndarray, dict]:
    """The rings the per-ring counts use (the row's, or estimated where it has -1) and estimation notes."""
    elev = elevation_deg(cloud.points, cloud.origin)
    est, off = estimate_rings(elev, table, offset)
    known = len(cloud.ring) == len(cloud.points) and len(cloud.ring) > 0 and bool(np.all(cloud.ring >= 0))
    note = {"estimated": not known, "offset_deg": off}
    if known:
        note["agreement"] = float(np.mean(est == cloud.ring))
        return cloud.ring, note
    return est, note


def azimuth_steps_deg(points: np.ndarray, origin: np.ndarray, ring: np.ndarray, min_points: int = 5) -> list[float]:
    """Per ring with at least ``min_points`` returns: the median azimuth step between neighbouring returns
    (degrees, from ``origin``; repeated azimuths skipped). A sensor's column spacing where returns are dense."""
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)[None]
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    out = []
    for r in np.unique(ring):
        a = np.sort(az[ring == r])
        if len(a) >= min_points:
            steps = np.diff(a)
            steps = steps[steps > 1e-4]
            if len(steps):
                out.append(float(np.median(steps)))
    return out


def _hist(values: list[np.ndarray], edges: np.ndarray) -> list[int]:
    v = np.concatenate(values) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    return [int(c) for c in np.histogram(np.clip(v, edges[0], edges[-1]), bins=edges)[0]]


def _median(values: Sequence[float]) -> float | None:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], np.float64)
    if not len(v):
        return None
    m = float(np.median(v))
    return m if math.isfinite(m) else None


def _mean(values: Sequence[float]) -> float | None:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    return float(v.mean()) if len(v) else None


def _key_name(key: tuple[str, int]) -> str:
    return f"{key[0]}/{key[1]}"


def compare_sweeps(sim: dict[tuple[str, int], SweepCloud], real: dict[tuple[str, int], SweepCloud],
                   inclinations_deg: Sequence[float], alpha_per_m: float = ALPHA_PER_M,
                   ring_offset: bool = True) -> tuple[list[dict], dict, dict]:
    """(rows of ``sweeps.csv``, summary, data for the figures) of the sweeps both dicts hold.

    Raises :class:`CompareError` when they share no sweep."""
    shared = sorted(set(sim) & set(real))
    sim_only, real_only = sorted(set(sim) - set(real)), sorted(set(real) - set(sim))
    if not shared:
        raise CompareError(f"no shared sweeps: SIM has {len(sim)} and REAL {len(real)} sweeps, none with the same "
                           "(instance_id, sweep_index) in both")
    table = np.asarray(inclinations_deg, np.float64)
    beams = len(table)
    rows: list[dict] = []
    per_ring = {"sim": np.zeros(beams, np.int64), "real": np.zeros(beams, np.int64)}
    values: dict[str, dict[str, list[np.ndarray]]] = {s: {"range_m": [], "elevation_deg": [], "incidence_deg": []}
                                                      for s in ("sim", "real")}
    notes: dict[str, list[dict]] = {"sim": [], "real": []}
    steps: dict[str, list[float]] = {"sim": [], "real": []}
    for key in shared:
        clouds = {"sim": sim[key], "real": real[key]}
        for side, c in clouds.items():
            d = c.points - c.origin[None]
            values[side]["range_m"].append(np.linalg.norm(d, axis=1))
            values[side]["elevation_deg"].append(elevation_deg(c.points, c.origin))
            values[side]["incidence_deg"].append(c.incidence_deg)
            if len(c.points):
                ring, note = _rings(c, table, ring_offset)
                ok = (ring >= 0) & (ring < beams)
                per_ring[side] += np.bincount(ring[ok], minlength=beams)[:beams]
                steps[side] += azimuth_steps_deg(c.points, c.origin, ring)
                notes[side].append(note)
                c.estimated = note
        s, r = clouds["sim"], clouds["real"]
        ns, nr = len(s.points), len(r.points)
        ratio = ns / nr if nr else math.inf
        log_ratio = math.log(ratio) if 0 < ratio < math.inf else (math.inf if ns else -math.inf)
        if ns and nr:
            d_sr, i_sr = nn_distances(s.points, r.points)
            d_rs, i_rs = nn_distances(r.points, s.points)
            sr, rs = float(d_sr.mean()), float(d_rs.mean())
            distance = dcd_from_neighbours(d_sr, i_sr, d_rs, i_rs, alpha_per_m)
        else:
            sr = rs = math.nan
            distance = dcd(s.points, r.points, alpha_per_m)
        rows.append({
            "instance_id": key[0], "sweep_index": key[1], "frame_id": r.frame_id if r.frame_id is not None else (s.frame_id or ""),
            "points_sim": ns, "points_real": nr, "count_ratio": ratio, "log_count_ratio": log_ratio,
            "dcd": distance, "nn_sim_to_real_m": sr, "nn_real_to_sim_m": rs,
            "sensor_distance_m": float(np.hypot(*r.origin[:2])),
            "ring_offset_sim_deg": s.estimated.get("offset_deg", math.nan) if ns else math.nan,
            "ring_offset_real_deg": r.estimated.get("offset_deg", math.nan) if nr else math.nan,
        })

    def stats(sel: list[dict]) -> dict:
        return {
            "sweeps": len(sel),
            "points_sim": int(sum(x["points_sim"] for x in sel)),
            "points_real": int(sum(x["points_real"] for x in sel)),
            "median_count_ratio": _median([x["count_ratio"] for x in sel]),
            "median_abs_log_count_ratio": _median([abs(x["log_count_ratio"]) for x in sel]),
            "dcd_mean": _mean([x["dcd"] for x in sel]),
            "dcd_median": _median([x["dcd"] for x in sel]),
            "nn_sim_to_real_m_mean": _mean([x["nn_sim_to_real_m"] for x in sel]),
            "nn_real_to_sim_m_mean": _mean([x["nn_real_to_sim_m"] for x in sel]),
            "nn_sim_to_real_m_median": _median([x["nn_sim_to_real_m"] for x in sel]),
            "nn_real_to_sim_m_median": _median([x["nn_real_to_sim_m"] for x in sel]),
        }

    by_instance: dict[str, list[dict]] = {}
    for row in rows:
        by_instance.setdefault(row["instance_id"], []).append(row)
    agreement = [n["agreement"] for n in notes["sim"] + notes["real"] if "agreement" in n]
    summary = {
        **stats(rows),
        "alpha_per_m": alpha_per_m,
        "dcd_formula": "1/2 [mean_x (1 - exp(-alpha |x - y^|) / n_y^) + mean_y (1 - exp(-alpha |y - x^|) / n_x^)], "
                       "Euclidean distances in metres in the box frame (Wu et al. 2021)",
        "unmatched": {"count": len(sim_only) + len(real_only), "sim_only": [_key_name(k) for k in sim_only],
                      "real_only": [_key_name(k) for k in real_only]},
        "per_instance": {iid: stats(sel) for iid, sel in sorted(by_instance.items())},
        "per_ring": {"sim": per_ring["sim"].tolist(), "real": per_ring["real"].tolist(),
                     "inclination_deg": table.tolist()},
        "rings": {side: {"estimated_sweeps": sum(1 for n in notes[side] if n["estimated"]),
                         "median_abs_offset_deg": _median([abs(n["offset_deg"]) for n in notes[side] if n["estimated"]])}
                  for side in ("sim", "real")},
        "ring_estimate_agreement": _mean(agreement),
        "azimuth_step_deg": {side: _median(steps[side]) for side in ("sim", "real")},
        "histograms": {
            "range_m": {"edges": RANGE_EDGES_M.tolist(), **{s: _hist(values[s]["range_m"], RANGE_EDGES_M) for s in values}},
            "elevation_deg": {"edges": ELEVATION_EDGES_DEG.tolist(),
                              **{s: _hist(values[s]["elevation_deg"], ELEVATION_EDGES_DEG) for s in values}},
            "incidence_deg": {"edges": INCIDENCE_EDGES_DEG.tolist(),
                              **{s: _hist(values[s]["incidence_deg"], INCIDENCE_EDGES_DEG) for s in values}},
        },
    }
    return rows, summary, {"shared": shared}


# -- writing -----------------------------------------------------------------------------------------------
def _member(out: Location, name: str) -> str:
    return str(out).rstrip("/") + "/" + name


def _fmt(v: Any) -> Any:
    return f"{v:.6g}" if isinstance(v, float) else v


def _csv_bytes(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(v) for k, v in row.items()})
    return buf.getvalue().encode()


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def figure_keys(rows: list[dict], n: int) -> list[tuple[str, int]]:
    """``n`` sweeps spread over the real point counts (quantiles (k + 1) / n, the densest last; ties by key)."""
    if n <= 0 or not rows:
        return []
    order = sorted(rows, key=lambda x: (x["points_real"], x["instance_id"], x["sweep_index"]))
    picks = sorted({min(len(order) - 1, int(round((k + 1) / n * (len(order) - 1)))) for k in range(n)})
    return [(order[i]["instance_id"], order[i]["sweep_index"]) for i in picks]


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _overlay_png(key: tuple[str, int], s: SweepCloud, r: SweepCloud, row: dict) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 7.5), dpi=100)
    both = np.concatenate([s.points, r.points]) if len(s.points) + len(r.points) else np.zeros((1, 3))
    lo, hi = both.min(axis=0) - 0.2, both.max(axis=0) + 0.2
    for ax, (i, j), label in zip(axes, [(0, 2), (0, 1)], ["side view (x forward, z up), m", "top view (x forward, y left), m"]):
        if len(s.points):
            ax.scatter(s.points[:, i], s.points[:, j], s=1.0, color="tab:blue", alpha=0.5, label=f"sim ({len(s.points)})")
        if len(r.points):
            ax.scatter(r.points[:, i], r.points[:, j], s=2.0, color="tab:red", alpha=0.8, label=f"real ({len(r.points)})")
        ax.set_xlim(lo[i], hi[i])
        ax.set_ylim(lo[j], hi[j])
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, markerscale=5)
    fig.suptitle(f"{key[0]} sweep {key[1]}: DCD {row['dcd']:.3f}, sim/real {row['count_ratio']:.2f}, "
                 f"sensor {row['sensor_distance_m']:.1f} m", fontsize=10)
    fig.tight_layout()
    return _png(fig)


def _histogram_png(summary: dict) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = summary["histograms"]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), dpi=100)
    for ax, name, label in zip(axes.flat[:3], ("range_m", "elevation_deg", "incidence_deg"),
                               ("range from the sensor (m)", "elevation from the sensor (deg)", "incidence (deg)")):
        edges = np.asarray(h[name]["edges"])
        for side, colour in (("sim", "tab:blue"), ("real", "tab:red")):
            counts = np.asarray(h[name][side])
            if counts.sum():
                ax.stairs(counts, edges, color=colour, label=f"{side} ({int(counts.sum())})")
        ax.set_xlabel(label)
        ax.set_ylabel("returns")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    ax = axes.flat[3]
    ring = summary["per_ring"]
    x = np.arange(len(ring["sim"]))
    ax.bar(x - 0.2, ring["sim"], width=0.4, color="tab:blue", label="sim")
    ax.bar(x + 0.2, ring["real"], width=0.4, color="tab:red", label="real (ring estimated)" if summary["rings"]["real"]["estimated_sweeps"] else "real")
    ax.set_xlabel("ring (0 = top beam)")
    ax.set_ylabel("returns")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"{summary['sweeps']} shared sweeps: median sim/real {summary['median_count_ratio']:.2f}", fontsize=10)
    fig.tight_layout()
    return _png(fig)


def _n(v: Any, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def _report(summary: dict, figures: list[str]) -> str:
    s = summary
    lines = [
        "# pcgen compare", "",
        f"- SIM: `{s['sim']['location']}` ({s['sim']['sweeps']} sweeps), REAL: `{s['real']['location']}` ({s['real']['sweeps']} sweeps)",
        f"- shared sweeps: **{s['sweeps']}**; unmatched: {s['unmatched']['count']} "
        f"({len(s['unmatched']['sim_only'])} only in SIM, {len(s['unmatched']['real_only'])} only in REAL)",
        f"- sensor (ring estimation): `{s['lidar']}`; DCD alpha {s['alpha_per_m']:g} per metre", "",
        "| measure | value |", "| --- | ---: |",
        f"| points sim / real | {s['points_sim']} / {s['points_real']} |",
        f"| median count ratio sim/real | {_n(s['median_count_ratio'], 2)} |",
        f"| median abs log count ratio | {_n(s['median_abs_log_count_ratio'])} |",
        f"| DCD mean / median | {_n(s['dcd_mean'])} / {_n(s['dcd_median'])} |",
        f"| mean NN distance sim -> real (m) | {_n(s['nn_sim_to_real_m_mean'])} |",
        f"| mean NN distance real -> sim (m) | {_n(s['nn_real_to_sim_m_mean'])} |",
        f"| ring estimate agreement on rows with rings | {_n(s['ring_estimate_agreement'])} |",
        f"| median azimuth step within a ring sim / real (deg) | {_n(s['azimuth_step_deg']['sim'], 4)} / "
        f"{_n(s['azimuth_step_deg']['real'], 4)} |", "",
        "## Per vehicle", "",
        "| instance | sweeps | points sim / real | median ratio | DCD mean | NN sim->real (m) | NN real->sim (m) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for iid, v in s["per_instance"].items():
        lines.append(f"| {iid} | {v['sweeps']} | {v['points_sim']} / {v['points_real']} | {_n(v['median_count_ratio'], 2)} | "
                     f"{_n(v['dcd_mean'])} | {_n(v['nn_sim_to_real_m_mean'])} | {_n(v['nn_real_to_sim_m_mean'])} |")
    ring = s["per_ring"]
    lines += ["", "## Returns per ring (rings with returns)", "", "| ring | inclination (deg) | sim | real | sim/real |",
              "| ---: | ---: | ---: | ---: | ---: |"]
    for k, (a, b) in enumerate(zip(ring["sim"], ring["real"])):
        if a or b:
            lines.append(f"| {k} | {ring['inclination_deg'][k]:.2f} | {a} | {b} | {_n(a / b if b else None, 2)} |")
    if s["unmatched"]["count"]:
        names = s["unmatched"]["sim_only"] + s["unmatched"]["real_only"]
        lines += ["", f"Unmatched sweeps (first 20 of {len(names)}): " + ", ".join(f"`{n}`" for n in names[:20])]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def compare_folders(sim: Location, real: Location, out: Location, config: CompareConfig = CompareConfig()) -> dict:
    """Compare the sweep folders ``sim`` and ``real`` and write ``out`` (module docstring); returns the summary.

    Raises :class:`CompareError` (no shared sweeps, a bad sensor), :class:`~data_manifests.opener.DatasetError`
    (a folder that fails the opener's checks)."""
    from pcgen.lidar import SensorConfigError, resolve_lidar

    start = time.perf_counter()
    try:
        sensor = resolve_lidar(config.lidar)
    except SensorConfigError as exc:
        raise CompareError(str(exc)) from exc
    sim_sweeps, sim_info = read_sweeps(sim)
    real_sweeps, real_info = read_sweeps(real)
    rows, summary, _ = compare_sweeps(sim_sweeps, real_sweeps, sensor.inclinations_deg, config.alpha_per_m, config.ring_offset)
    summary = {"sim": sim_info, "real": real_info, "lidar": sensor.name, "config": asdict(config), **summary}
    figures = []
    if config.figures:
        for key in figure_keys(rows, config.figure_sweeps):
            name = f"{FIGURES}/sweep_{key[0]}_{key[1]:03d}.png"
            row = next(x for x in rows if (x["instance_id"], x["sweep_index"]) == key)
            write_bytes_atomic(_member(out, name), _overlay_png(key, sim_sweeps[key], real_sweeps[key], row))
            figures.append(name)
        write_bytes_atomic(_member(out, f"{FIGURES}/histograms.png"), _histogram_png(summary))
        figures.append(f"{FIGURES}/histograms.png")
    summary["figures"] = figures
    summary["seconds"] = round(time.perf_counter() - start, 3)
    write_bytes_atomic(_member(out, SWEEPS_CSV), _csv_bytes(rows))
    write_bytes_atomic(_member(out, REPORT_MD), _report(summary, figures).encode())
    write_bytes_atomic(_member(out, SUMMARY_JSON), (json.dumps(_json_safe(summary), indent=1) + "\n").encode())
    return summary
