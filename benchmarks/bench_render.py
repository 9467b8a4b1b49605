"""Render throughput on the procedural set, measured side by side in one run.

For each LiDAR preset and ray-casting back end it reports, per 6-sweep instance (K = 1):
- the renderer's time: scene build + culled casting + post-processing + Arrow rows + its share of
  writing a zstd shard of all instances (as the job writes);
- bare Embree: the scene build alone, and the cast of exactly the same culled rays on it;
- a naive full-sweep cast (every beam of the revolution) on the same scene;
and the ratios between them. Mesh generation is timed separately (it is data preparation).

Run: ``python benchmarks/bench_render.py [--instances 12] [--repeats 3]``; pin one core with
``taskset -c 0`` for single-core numbers.
"""

from __future__ import annotations

import argparse
import io
import platform
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_manifests import SWEEPS
from data_manifests.shards import parquet_encoding
from pcgen.beams import beam_directions, visible_window
from pcgen.lidar import load_preset
from pcgen.meshes import load_mesh, resolve_meshes
from pcgen.poses import PoseConfig, sample_poses
from pcgen.raycast import make_caster
from pcgen.render import RenderConfig, render_mesh, sweeps_to_table
from pcgen.seeding import instance_rng


def _rays(mesh, config: RenderConfig, iid: str, full: bool):
    lidar = config.effective_lidar
    poses = sample_poses(config.poses, config.seed, iid, mesh.ground_z)
    phases = instance_rng(config.seed, iid, "phase").uniform(0.0, 360.0, len(poses))
    o_all, d_all = [], []
    for pose, phase in zip(poses, phases):
        if full:
            rings, cols = np.arange(lidar.beams), np.arange(lidar.columns)
        else:
            rings, cols = visible_window(lidar, pose.origin, float(phase), mesh.bounds)
        d = beam_directions(lidar, float(phase), rings, cols)
        o_all.append(np.broadcast_to(pose.origin, d.shape))
        d_all.append(d)
    return np.concatenate(o_all).astype(np.float32), np.concatenate(d_all).astype(np.float32)


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    t = time.perf_counter()
    meshes = [load_mesh(it) for it in resolve_meshes(f"procedural:{args.instances}")]
    gen_s = (time.perf_counter() - t) / len(meshes)
    tris = np.mean([len(m.mesh.faces) for m in meshes])
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(f"procedural set: {len(meshes)} vehicles, mean {tris:.0f} triangles, generation {gen_s * 1e3:.1f} ms each (not in the numbers below)\n")
    header = (
        f"{'lidar':6} {'backend':8} {'ms/inst':>8} {'(write)':>7} {'rays/inst':>9} {'pts/inst':>8} {'Mrays/s':>7} "
        f"{'build':>6} {'cast':>6} {'render/(build+cast)':>19} {'render-build/cast':>17} {'full ms':>8} {'full/render':>11}"
    )
    print(header)
    print("-" * len(header))
    for lidar_name in ("waymo", "kitti"):
        for backend in ("open3d", "embreex"):
            cfg = RenderConfig(lidar=load_preset(lidar_name), poses=PoseConfig(sweeps=6), backend=backend)
            render_s = build_s = bare_s = full_s = 0.0
            rays = points = 0
            tables = []
            for lm in meshes:
                iid = lm.item.instance_id
                render_s += _best(lambda: sweeps_to_table(lm, render_mesh(lm, cfg), cfg, "all"), args.repeats)
                build_s += _best(
                    lambda: make_caster(lm.mesh.vertices, lm.mesh.faces, backend).cast(np.zeros((1, 3)), np.array([[1.0, 0, 0]])),
                    args.repeats,
                )
                caster = make_caster(lm.mesh.vertices, lm.mesh.faces, backend)
                o, d = _rays(lm.mesh, cfg, iid, full=False)
                bare_s += _best(lambda: caster.cast(o, d), args.repeats)
                fo, fd = _rays(lm.mesh, cfg, iid, full=True)
                full_s += _best(lambda: caster.cast(fo, fd), 1)
                rays += len(d)
                table = sweeps_to_table(lm, render_mesh(lm, cfg), cfg, "all")
                points += int(np.sum(table.column("num_points").to_numpy()))
                tables.append(table)
            # Writing as the job does: all instances into one zstd shard with the shard encodings.
            shard = pa.concat_tables(tables).combine_chunks()
            write_s = _best(
                lambda: pq.write_table(shard, io.BytesIO(), compression="zstd", row_group_size=128, **parquet_encoding(SWEEPS.schema)),
                args.repeats,
            )
            n = len(meshes)
            total = render_s + write_s
            print(
                f"{lidar_name:6} {backend:8} {total / n * 1e3:8.2f} {write_s / n * 1e3:7.2f} {rays / n:9.0f} {points / n:8.0f} "
                f"{rays / total / 1e6:7.2f} {build_s / n * 1e3:6.2f} {bare_s / n * 1e3:6.2f} {total / (build_s + bare_s):19.2f} "
                f"{(total - build_s) / bare_s:17.2f} {full_s / n * 1e3:8.1f} {full_s / total:11.1f}"
            )
    print(
        "\nms/inst: one 6-sweep instance, everything but mesh generation: scene build, culled casting, FPA/noise/drop, "
        "Arrow rows, and its share of\nwriting the shard (write). build: Embree scene build alone; cast: the same culled "
        "rays cast on a prebuilt scene; full: a naive cast of\nevery beam of the 6 revolutions on a prebuilt scene. "
        "Times are the best of --repeats runs."
    )


if __name__ == "__main__":
    main()
