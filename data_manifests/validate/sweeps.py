"""Sweep rows: finiteness, list lengths, point bounds, the synthetic pose protocol; per-instance sweep indices."""

from __future__ import annotations

import numpy as np

from ..arrow_arrays import to_numpy
from ..manifest import Manifest
from .arrays import _floats, _list_offsets_values, _segment_sum, _vec3
from .files import _check_keys
from .report import _Collector
from .rows import (
    _check_provenance, _expected_instances, _InstanceAcc, _listed_instances, _provenance_columns,
    _report_nonfinite_vec3, _report_outside, _RowCtx, _Shard, _Accs, _Sources,
)

POSE_TOLERANCE = 1e-4
"""Slack on the ``range`` / ``height`` / azimuth-side intervals (canonical units, degrees)."""
ORIGIN_TOLERANCE = 1e-3
"""Allowed ``|sensor_origin[:2] - range * (cos az, sin az)|`` (canonical units)."""
LIST_COLUMNS = ("points", "ring", "column", "return_range", "incidence_deg", "intensity")


def _check_shard_rows(shard: _Shard) -> bool:
    """Run the row checks on one shard; return whether its instance ids could be read."""
    good, c, rel, n, read = shard.good, shard.c, shard.rel, shard.n, shard.read
    exp = shard.manifest.expectations

    inst = sweep = None
    if "instance_id" in good:
        inst = _check_keys(read("instance_id"), shard.info, c)
    if "sweep_index" in good:
        sweep = np.asarray(to_numpy(read("sweep_index")), dtype=np.int64)
    ctx = _RowCtx(rel, inst, sweep, n)
    shard.stats["rows"] += n

    # -- scalar pose columns
    scal: dict[str, np.ndarray] = {}
    for name in ("azimuth_deg", "range", "height"):
        if name in good:
            scal[name] = _floats(read(name))
    origin = _vec3(read("sensor_origin")) if "sensor_origin" in good else None
    # Real rows are exempt from the synthetic pose protocol's checks (range, height, one side).
    real = (
        np.asarray(to_numpy(read("is_real")), dtype=bool)
        if "is_real" in good
        else np.zeros(n, dtype=bool)
    )

    c.ran("rows.finite")
    for name, values in scal.items():
        for i in np.flatnonzero(~np.isfinite(values)):
            c.error("rows.finite", rel, f"{ctx.label(i)}: {name} is {values[i]} (1 non-finite value)")
    if origin is not None:
        bad = (~np.isfinite(origin)).sum(axis=1)
        for i in np.flatnonzero(bad):
            c.error("rows.finite", rel, f"{ctx.label(i)}: sensor_origin has {int(bad[i])} non-finite value(s)")

    # -- per-point lists: lengths, finiteness, bounds
    num_points = None
    if "num_points" in good:
        num_points = np.asarray(to_numpy(read("num_points")), dtype=np.int64)
        shard.stats["points"] += int(num_points.sum())
    bound = exp.get("points_bound")
    for name in LIST_COLUMNS:
        if name not in good:
            continue
        arr = read(name)
        offsets, values = _list_offsets_values(arr)
        lengths = np.diff(offsets)
        if num_points is not None:
            c.ran("rows.list_length")
            for i in np.flatnonzero(lengths != num_points):
                c.error(
                    "rows.list_length",
                    rel,
                    f"{ctx.label(i)}: {name} has {int(lengths[i])} entries, num_points is {int(num_points[i])}",
                )
        if name == "points":
            coords = _report_nonfinite_vec3("points", values, offsets, ctx, c)  # (total_points, 3)
            if bound is not None:
                c.ran("rows.points_bound")
                b = float(bound)
                outside = (np.abs(coords) > b).any(axis=1)  # NaN compares False: reported as non-finite
                _report_outside("rows.points_bound", "point", coords, offsets, outside, b, ctx, c)
        elif name == "return_range":
            bad_vals = _segment_sum(~np.isfinite(_floats(values)), offsets)
            for i in np.flatnonzero(bad_vals):
                c.error(
                    "rows.finite", rel, f"{ctx.label(i)}: return_range has {int(bad_vals[i])} non-finite value(s)"
                )
        del arr, values

    # -- pose against expectations
    def interval_check(check: str, col: str, key: str) -> None:
        if col not in scal or key not in exp:
            return
        c.ran(check)
        lo, hi = (float(v) for v in exp[key])
        v = scal[col]
        for i in np.flatnonzero(~real & np.isfinite(v) & ((v < lo - POSE_TOLERANCE) | (v > hi + POSE_TOLERANCE))):
            c.error(check, rel, f"{ctx.label(i)}: {col} {v[i]:.6g} outside [{lo:g}, {hi:g}]")

    interval_check("rows.pose_range", "range", "range")
    interval_check("rows.pose_height", "height", "height")
    if origin is not None and "azimuth_deg" in scal and "range" in scal:
        c.ran("rows.sensor_origin")
        az = np.deg2rad(scal["azimuth_deg"])
        r = scal["range"]
        expect = np.stack([r * np.cos(az), r * np.sin(az)], axis=1)
        err = np.abs(origin[:, :2] - expect).max(axis=1)
        for i in np.flatnonzero(np.isfinite(err) & (err > ORIGIN_TOLERANCE)):
            c.error(
                "rows.sensor_origin",
                rel,
                f"{ctx.label(i)}: sensor_origin xy ({origin[i, 0]:.6g}, {origin[i, 1]:.6g}) != range*(cos az, sin az) "
                f"({expect[i, 0]:.6g}, {expect[i, 1]:.6g}); off by {err[i]:.3g}",
            )

    if inst is None:
        return False

    # -- per-instance accumulation and provenance
    uniq, inverse = np.unique(inst, return_inverse=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(inverse, minlength=len(uniq)))])
    prov = _provenance_columns(read, good)
    az = scal.get("azimuth_deg")
    for g, iid in enumerate(uniq):
        idx = order[bounds[g] : bounds[g + 1]]
        a = shard.acc.setdefault(str(iid), _InstanceAcc())
        if sweep is not None:
            a.sweeps.append(sweep[idx])
            a.files.append(rel)
        if az is not None:
            vals = az[idx][np.isfinite(az[idx]) & ~real[idx]]
            if vals.size:
                a.az_min = min(a.az_min, float(vals.min()))
                a.az_max = max(a.az_max, float(vals.max()))
        src = shard.sources.get(str(iid))
        if src is None:
            continue
        _check_provenance(read, good, rel, str(iid), idx, src, prov, c)
    return True


def _finish_instances(manifest: Manifest, sources: _Sources, failed: set[str], acc: _Accs, unchecked: set[str], c: _Collector) -> None:
    exp = manifest.expectations
    c.ran("rows.duplicate", "rows.unknown_instance", "rows.failed_instance")
    for iid, a in _listed_instances(acc, sources, failed, c):
        if a.sweeps:
            idx = np.concatenate(a.sweeps)
            vals, counts = np.unique(idx, return_counts=True)
            for v in vals[counts > 1]:
                files = sorted({f for f, s in zip(a.files, a.sweeps) if (s == v).any()})
                c.error(
                    "rows.duplicate",
                    None,
                    f"instance {iid!r} sweep {int(v)} appears {int(counts[vals == v][0])} times (in {files})",
                )
    if exp.get("one_side"):
        c.ran("rows.one_side")
        t = POSE_TOLERANCE
        for iid, a in acc.items():
            if a.az_min > a.az_max:
                continue  # no finite azimuth
            pos = a.az_min >= -t and a.az_max <= 180 + t
            neg = a.az_min >= -180 - t and a.az_max <= t
            if not (pos or neg):
                c.error(
                    "rows.one_side",
                    None,
                    f"instance {iid!r}: azimuths span [{a.az_min:.4g}, {a.az_max:.4g}] deg, "
                    "not all in [0, 180] nor all in [-180, 0]",
                )
    c.ran("rows.sweeps")
    n_exp = exp.get("sweeps_per_instance")
    for iid in _expected_instances(manifest, sources, acc):
        if iid in failed or iid in unchecked:
            continue
        a = acc.get(iid)
        if a is None or not a.sweeps:
            c.error("rows.sweeps", None, f"instance {iid!r} has no sweeps" + (f" (expected {n_exp})" if n_exp else ""))
            continue
        present = np.unique(np.concatenate(a.sweeps))
        n = int(n_exp) if n_exp is not None else int(present.max()) + 1
        missing = np.setdiff1d(np.arange(n), present)
        extra = present[(present < 0) | (present >= n)]
        for m in missing:
            c.error("rows.sweeps", None, f"instance {iid!r}: sweep {int(m)} is missing (expected sweeps 0..{n - 1})")
        for e in extra:
            c.error("rows.sweeps", None, f"instance {iid!r}: unexpected sweep index {int(e)} (expected 0..{n - 1})")
