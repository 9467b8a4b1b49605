"""SDF sample throughput on the procedural set: seconds per mesh, split by stage.

For each instance (default: one of each body type) and ``--samples`` query points (default 250k,
the default of ``pcgen sdf``) it times, on the same points:
- sampling: area-weighted surface points + Gaussian noise + uniform cube (numpy);
- unsigned distance: libigl's AABB tree (exact float64, the default) and open3d (float32);
- sign: the orientation repair (clean + BFS + visibility vote) and libigl's fast winding number
  (together: the default ``winding`` method), and open3d's ray parity (``parity``) for comparison;
and the total of the default configuration (sampling + igl distance + winding sign). Mesh
generation is timed separately (data preparation). It also counts sign disagreements between
``winding`` and ``parity`` (the procedural meshes are watertight, so there should be none away
from the surface).

Run: ``python benchmarks/bench_sdf.py [--instances 6] [--samples 250000] [--repeats 1]``;
pin one core with ``taskset -c 0`` for single-core numbers.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from pcgen.meshes import load_mesh, resolve_meshes
from pcgen.sdf import OrientConfig, SamplingConfig, inside_mask, orient_outward, sample_points, unsigned_distance, winding_numbers
from pcgen.seeding import instance_rng


def _best(fn, repeats: int):
    best, out = np.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=6)
    ap.add_argument("--samples", type=int, default=250_000)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    sampling = SamplingConfig(num_samples=args.samples)
    orient = OrientConfig()
    rows = []
    for item in resolve_meshes(f"procedural:{args.instances}"):
        t_mesh, loaded = _best(lambda: load_mesh(item), 1)
        m = loaded.mesh
        t_samp, pts = _best(lambda: sample_points(m.vertices, m.faces, sampling, instance_rng(0, item.instance_id, "sdf")), args.repeats)
        q = pts.xyz.astype(np.float64)
        t_igl, d = _best(lambda: unsigned_distance(m.vertices, m.faces, q, "igl"), args.repeats)
        t_o3d, d32 = _best(lambda: unsigned_distance(m.vertices, m.faces, q, "open3d"), args.repeats)
        t_orient, oriented = _best(lambda: orient_outward(m.vertices, m.faces, orient), args.repeats)
        t_wind, w = _best(lambda: winding_numbers(oriented.vertices, oriented.faces, q), args.repeats)
        t_par, par = _best(lambda: inside_mask(m.vertices, m.faces, q, "parity"), args.repeats)
        disagree = int(np.count_nonzero(((w > 0.5) != par) & (d > 1e-6)))
        rows.append(
            (item.instance_id, len(m.faces), t_mesh, t_samp, t_igl, t_o3d, t_orient, t_wind, t_par,
             t_samp + t_igl + t_orient + t_wind, float(np.abs(d - d32).max()), disagree, float(np.mean(w > 0.5)))
        )
    head = ("instance", "faces", "mesh", "sampling", "dist igl", "dist o3d", "orient", "winding", "parity",
            "total", "|igl-o3d|", "sign diff", "inside")
    print(f"SDF samples, {args.samples} per mesh; best of {args.repeats}; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores; seconds per mesh")
    print(" | ".join(f"{h:>10}" for h in head))
    for r in rows:
        print(" | ".join([f"{r[0]:>10}", f"{r[1]:>10d}"] + [f"{x:>10.3f}" for x in r[2:10]] + [f"{r[10]:>10.1e}", f"{r[11]:>10d}", f"{r[12]:>10.3f}"]))
    mean = np.mean([r[2:10] for r in rows], axis=0)
    print(" | ".join([f"{'mean':>10}", f"{int(np.mean([r[1] for r in rows])):>10d}"] + [f"{x:>10.3f}" for x in mean]))
    print("total = sampling + dist igl + orient + winding (the default `pcgen sdf`); "
          f"sign diff = winding vs parity disagreements farther than 1e-6 from the surface (all meshes: {sum(r[11] for r in rows)})")


if __name__ == "__main__":
    main()
