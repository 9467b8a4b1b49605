"""SDF sample rows (one per mesh): sample counts, finiteness, bounds, sign method; one row per listed instance."""

from __future__ import annotations

import numpy as np

from ..arrow_arrays import to_numpy
from ..manifest import Manifest
from .arrays import _list_offsets_values, _segment_sum
from .files import _check_keys
from .report import _Collector
from .rows import (
    _check_provenance, _expected_instances, _InstanceAcc, _listed_instances, _provenance_columns,
    _report_nonfinite_vec3, _report_outside, _RowCtx, _Shard, _Accs, _Sources,
)

BOUND_TOLERANCE = 1e-6
"""Slack on the ``xyz`` and ``sdf`` bounds of SDF samples (canonical units)."""


def _check_sdf_rows(shard: _Shard) -> bool:
    """Row checks of one SDF shard (one row per mesh); return whether its instance ids could be read."""
    good, c, rel, n, read = shard.good, shard.c, shard.rel, shard.n, shard.read
    exp = shard.manifest.expectations
    shard.stats["rows"] += n

    inst = _check_keys(read("instance_id"), shard.info, c) if "instance_id" in good else None
    ctx = _RowCtx(rel, inst, None, n)
    num = None
    if "num_samples" in good:
        num = np.asarray(to_numpy(read("num_samples")), dtype=np.int64)
        shard.stats["samples"] += int(num.sum())
        want = exp.get("samples_per_instance")
        if want is not None:
            c.ran("rows.samples")
            for i in np.flatnonzero(num != int(want)):
                c.error("rows.samples", rel, f"{ctx.label(i)}: num_samples is {int(num[i])}, expected {int(want)}")
    if "sign_method" in good and "sign_method" in exp:
        c.ran("rows.sign_method")
        methods = np.asarray(to_numpy(read("sign_method")), dtype=object)
        for i in np.flatnonzero(methods != exp["sign_method"]):
            c.error("rows.sign_method", rel, f"{ctx.label(i)}: sign_method {methods[i]!r} != {exp['sign_method']!r}")

    lengths: dict[str, np.ndarray] = {}
    c.ran("rows.finite")
    xyz_bound = exp.get("xyz_bound")
    if "xyz" in good:
        offsets, values = _list_offsets_values(read("xyz"))
        lengths["xyz"] = np.diff(offsets)
        coords = _report_nonfinite_vec3("xyz", values, offsets, ctx, c)  # (total, 3)
        if xyz_bound is not None:
            c.ran("rows.xyz_bound")
            b = float(xyz_bound)
            outside = (np.abs(coords) > b + BOUND_TOLERANCE).any(axis=1)
            _report_outside("rows.xyz_bound", "sample", coords, offsets, outside, b, ctx, c)
        del coords, values
    if "sdf" in good:
        offsets, values = _list_offsets_values(read("sdf"))
        lengths["sdf"] = np.diff(offsets)
        sdf = np.asarray(to_numpy(values), dtype=np.float32)
        finite = np.isfinite(sdf)
        bad = _segment_sum(~finite, offsets)
        for i in np.flatnonzero(bad):
            first = int(np.flatnonzero(~finite[offsets[i] : offsets[i + 1]])[0])
            c.error("rows.finite", rel, f"{ctx.label(i)}: sdf has {int(bad[i])} non-finite value(s), first at sample {first}")
        bound = exp.get("sdf_bound")
        if bound is not None:
            c.ran("rows.sdf_bound")
            over = finite & (np.abs(sdf) > float(bound) + BOUND_TOLERANCE)
            for i in np.flatnonzero(_segment_sum(over, offsets)):
                seg = np.where(finite[offsets[i] : offsets[i + 1]], np.abs(sdf[offsets[i] : offsets[i + 1]]), 0.0)
                c.error("rows.sdf_bound", rel, f"{ctx.label(i)}: |sdf| up to {seg.max():.6g} > bound {float(bound):g}")
        frac_range = exp.get("inside_fraction")
        if frac_range is not None:
            c.ran("rows.inside_fraction")
            lo, hi = (float(v) for v in frac_range)
            inside = _segment_sum(finite & (sdf < 0), offsets)
            count = np.maximum(np.diff(offsets), 1)
            frac = inside / count
            for i in np.flatnonzero((frac < lo) | (frac > hi)):
                c.warning(
                    "rows.inside_fraction",
                    rel,
                    f"{ctx.label(i)}: {frac[i]:.3f} of the samples are inside (sdf < 0), expected [{lo:g}, {hi:g}]; "
                    "is the sign broken for this mesh?",
                )
        del sdf, values
    if num is not None and lengths:
        c.ran("rows.list_length")
        for name, ln in lengths.items():
            for i in np.flatnonzero(ln != num):
                c.error("rows.list_length", rel, f"{ctx.label(i)}: {name} has {int(ln[i])} entries, num_samples is {int(num[i])}")
    elif "xyz" in lengths and "sdf" in lengths:
        c.ran("rows.list_length")
        for i in np.flatnonzero(lengths["xyz"] != lengths["sdf"]):
            c.error("rows.list_length", rel, f"{ctx.label(i)}: xyz has {int(lengths['xyz'][i])} entries, sdf {int(lengths['sdf'][i])}")

    if inst is None:
        return False
    prov = _provenance_columns(read, good)
    for i, iid in enumerate(inst):
        a = shard.acc.setdefault(str(iid), _InstanceAcc())
        a.rows += 1
        a.files.append(rel)
        src = shard.sources.get(str(iid))
        if src is not None:
            _check_provenance(read, good, rel, str(iid), np.array([i]), src, prov, c)
    return True


def _finish_sdf_instances(manifest: Manifest, sources: _Sources, failed: set[str], acc: _Accs, unchecked: set[str], c: _Collector) -> None:
    c.ran("rows.duplicate", "rows.unknown_instance", "rows.failed_instance", "rows.missing")
    for iid, a in _listed_instances(acc, sources, failed, c):
        if a.rows > 1:
            c.error("rows.duplicate", None, f"instance {iid!r} has {a.rows} rows, expected one (in {sorted(set(a.files))})")
    for iid in _expected_instances(manifest, sources, acc):
        if iid not in failed and iid not in unchecked and iid not in acc:
            c.error("rows.missing", None, f"instance {iid!r} is listed in sources but has no row")
