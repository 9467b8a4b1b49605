"""Rendering mesh files as a user runs it: ``pcgen render`` processes against bare Embree and a naive loop.

Data, made once and not timed: ``2N`` procedural vehicles exported to binary PLY by
:func:`pcgen.meshes.export.export_meshes` (what ``pcgen meshes export`` writes) into a temporary
folder (or ``--meshes-dir``, reused when it holds them), and folders of the first 1, N, M and 2N
of them (hard links).

Timed, each the best of ``--repeats`` (the machine is shared and noisy), wall clock with the CPU
time (user + system) beside it:

1. ``pcgen render`` of 1, N, 2N and M mesh files: whole processes (``python -m pcgen.cli render``
   in the checkout, as the installed script runs), bytecode cached as an installed package caches
   it (a temporary ``PYTHONPYCACHEPREFIX``, filled by one untimed run per checkout). The cost of
   one more instance is (t(2N) - t(N)) / N, reading included.
2. The floor, in this process: Embree's own scene build for each mesh (the render back end, one
   ray cast to make it build) plus the cast of exactly the culled rays the renderer casts.
3. A naive loop over the M files, a whole process too: load each file with trimesh, normalise it,
   build an Embree scene (``import open3d``, as a user writes it), cast every beam of each of the
   sweeps at the renderer's poses on one thread, as the renderer casts; nothing is written.
4. In this process, per instance: read + sha256, parse (the numpy PLY reader; trimesh, the
   general loader, beside it), checks + normalisation, the render (scene build, culled cast,
   post-processing), Arrow rows, and the instance's share of writing one zstd shard of them all.

Printed side by side: per instance / floor, render(M) / naive(M). With ``--root`` (repeatable)
the whole-process runs of 1 time other checkouts (e.g. ``git worktree add /tmp/base HEAD``) with
this interpreter, and with ``--workers 1,2`` each of them with each worker count (a column each),
interleaved so a change in the machine's load falls on all of them alike; the naive loop and 2-4
use this checkout. (The CPU time of a column with helpers counts the helpers too.)

Run: ``python benchmarks/bench_render.py [--instances 40] [--naive 60] [--repeats 3] [--lidar waymo]
[--sweeps 6] [--breakdown 12] [--backends open3d,embreex] [--root CHECKOUT ...] [--workers 1,2] [--meshes-dir DIR]``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


# -- data --------------------------------------------------------------------------------------------
def exported_meshes(folder: Path, count: int) -> list[Path]:
    """``count`` procedural vehicles as binary PLY in ``folder`` (exported unless already there)."""
    from pcgen.meshes import resolve_meshes
    from pcgen.meshes.export import export_meshes

    items = resolve_meshes(f"procedural:{count}")
    paths = [folder / f"{it.instance_id}.ply" for it in items]
    missing = [it for it, p in zip(items, paths) if not p.is_file()]
    if missing:
        written, failures = export_meshes(missing, folder, "ply")
        if failures:
            raise SystemExit(f"export failed: {failures[:3]}")
    return sorted(paths)


def linked_folder(files: list[Path], folder: Path) -> Path:
    """A folder holding ``files`` (hard links, copies where links fail)."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        target = folder / f.name
        if not target.exists():
            try:
                os.link(f, target)
            except OSError:
                shutil.copyfile(f, target)
    return folder


# -- whole processes ---------------------------------------------------------------------------------
def child_env(pycache: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPYCACHEPREFIX": pycache}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def timed_run(argv: list[str], cwd: Path, env: dict[str, str], out: Path | None = None) -> tuple[float, float]:
    """(wall, CPU) seconds of one fresh process; ``out`` is removed first (not timed)."""
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    run = subprocess.run([sys.executable, *argv], cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if run.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} (in {cwd}) failed with {run.returncode}:\n{run.stderr[-2000:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def render_argv(folder: Path, out: Path, lidar: str, sweeps: int, workers: int = 1) -> list[str]:
    return ["-m", "pcgen.cli", "render", "--meshes", str(folder), "--out", str(out), "--lidar", lidar,
            "--sweeps", str(sweeps), "--workers", str(workers)]


def naive_loop(folder: str, lidar_name: str, sweeps: int, seed: int = 0) -> int:
    """The naive loop (module docstring, 3); returns the number of hits."""
    import open3d as o3d
    import trimesh

    from pcgen.beams import beam_directions
    from pcgen.lidar import load_preset
    from pcgen.meshes.normalize import normalize_mesh
    from pcgen.poses import PoseConfig, sample_poses
    from pcgen.seeding import instance_rng

    lidar = load_preset(lidar_name)
    config = PoseConfig(sweeps=sweeps)
    rings, columns = np.arange(lidar.beams), np.arange(lidar.columns)
    hits = 0
    for path in sorted(Path(folder).glob("*.ply")):
        loaded = trimesh.load(path, process=False)
        mesh = normalize_mesh(np.asarray(loaded.vertices), np.asarray(loaded.faces))
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        poses = sample_poses(config, seed, path.stem, mesh.ground_z)
        phases = instance_rng(seed, path.stem, "phase").uniform(0.0, 360.0, len(poses))
        for pose, phase in zip(poses, phases):
            d = beam_directions(lidar, float(phase), rings, columns)
            rays = np.empty((len(d), 6), dtype=np.float32)
            rays[:, :3] = pose.origin
            rays[:, 3:] = d
            t = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)["t_hit"].numpy()
            hits += int(np.isfinite(t).sum())
    return hits


# -- in this process ---------------------------------------------------------------------------------
def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


class _Recorder:
    """A caster that keeps the rays it is given (and casts them with the real one)."""

    name = "recorder"

    def __init__(self, caster) -> None:
        self.caster, self.rays = caster, None

    def cast(self, origins: np.ndarray, directions: np.ndarray):
        self.rays = (np.array(origins), np.array(directions))
        return self.caster.cast(origins, directions)


def culled_rays(loaded, config, caster) -> tuple[np.ndarray, np.ndarray]:
    """(R, 3) origins and directions of the (sub-)rays the renderer casts for one instance, as
    :func:`pcgen.render.render_mesh` makes them."""
    from pcgen.poses import sample_poses
    from pcgen.scan import scan_sweeps
    from pcgen.seeding import instance_rng

    mesh, iid = loaded.mesh, loaded.item.instance_id
    poses = sample_poses(config.poses, config.seed, iid, mesh.ground_z)
    phases = instance_rng(config.seed, iid, "phase").uniform(0.0, 360.0, len(poses))
    recorder = _Recorder(caster)
    scan_sweeps(recorder, config.effective_lidar, [p.origin for p in poses], [float(x) for x in phases],
                mesh.metres_per_unit, [None] * len(poses), mesh.bounds)
    return recorder.rays


def breakdown(files: list[Path], lidar_name: str, sweeps: int, backend: str, repeats: int) -> dict[str, float]:
    """Per-instance seconds of each stage (module docstring, 4) and of the floor (2), means over ``files``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from data_manifests import SWEEPS
    from data_manifests.shards import parquet_encoding
    from pcgen.lidar import load_preset
    from pcgen.meshes import resolve_meshes
    from pcgen.meshes.ply import read_ply
    from pcgen.meshes.sources import _read_with_trimesh, load_mesh
    from pcgen.poses import PoseConfig
    from pcgen.raycast import make_caster
    from pcgen.render import RenderConfig, render_mesh, sweeps_to_table

    config = RenderConfig(lidar=load_preset(lidar_name), poses=PoseConfig(sweeps=sweeps), backend=backend)
    one_o, one_d = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    sums: dict[str, float] = {}
    tables, rays = [], 0
    for path in files:
        item = resolve_meshes(str(path))[0]
        data = path.read_bytes()
        loaded = load_mesh(item)
        mesh = loaded.mesh
        caster = make_caster(mesh.vertices, mesh.faces, backend)
        o, d = culled_rays(loaded, config, caster)
        sweeps = render_mesh(loaded, config)
        stages = {
            "read": _best(lambda: hashlib.sha256(path.read_bytes()).hexdigest(), repeats),
            "parse": _best(lambda: read_ply(data), repeats),
            "parse_trimesh": _best(lambda: _read_with_trimesh(path), 1),
            "load": _best(lambda: load_mesh(item), repeats),
            "render": _best(lambda: render_mesh(loaded, config), repeats),
            "rows": _best(lambda: sweeps_to_table(loaded, sweeps, config, "all"), repeats),
            "build": _best(lambda: make_caster(mesh.vertices, mesh.faces, backend).cast(one_o, one_d), repeats),
            "cast": _best(lambda: caster.cast(o, d), repeats),
        }
        for key, value in stages.items():
            sums[key] = sums.get(key, 0.0) + value
        rays += len(d)
        tables.append(sweeps_to_table(loaded, sweeps, config, "all"))
    shard = pa.concat_tables(tables).combine_chunks()
    sums["write"] = _best(lambda: pq.write_table(shard, io.BytesIO(), compression="zstd", row_group_size=128,
                                                 **parquet_encoding(SWEEPS.schema)), repeats)
    out = {key: value / len(files) for key, value in sums.items()}
    out["rays"] = rays / len(files)
    out["points"] = sum(t.num_rows and sum(t.column("num_points").to_pylist()) for t in tables) / len(files)
    out["total"] = out["load"] + out["render"] + out["rows"] + out["write"]
    return out


# -- report ------------------------------------------------------------------------------------------
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, as ``lscpu`` shows it), else the machine type."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=40, help="N: the per-instance cost is (t(2N) - t(N)) / N")
    parser.add_argument("--naive", type=int, default=60, help="M: mesh files of the render-against-naive-loop run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per measurement; the best is reported")
    parser.add_argument("--lidar", default="waymo")
    parser.add_argument("--sweeps", type=int, default=6)
    parser.add_argument("--breakdown", type=int, default=12, help="files of the in-process breakdown (4)")
    parser.add_argument("--backends", default="open3d", help="back ends of the in-process breakdown, comma-separated "
                        "(e.g. open3d,embreex); the first gives the floor")
    parser.add_argument("--root", type=Path, action="append",
                        help="checkout whose `pcgen render` is timed (default: this one); repeat to compare checkouts")
    parser.add_argument("--meshes-dir", type=Path, help="keep the exported meshes here (reused when present)")
    parser.add_argument("--workers", default="1", help="`pcgen render --workers` of the whole processes, comma-separated "
                        "(e.g. 1,2): a column per checkout and worker count")
    parser.add_argument("--naive-child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.naive_child:
        print(naive_loop(args.naive_child, args.lidar, args.sweeps))
        return

    roots = [r.resolve() for r in args.root or [ROOT]]
    n, m = args.instances, args.naive
    with tempfile.TemporaryDirectory(prefix="bench_render_") as tmp_name:
        tmp = Path(tmp_name)
        mesh_dir = args.meshes_dir or tmp / "meshes"
        mesh_dir.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        files = exported_meshes(mesh_dir, max(2 * n, m))
        export_s = time.perf_counter() - t
        sets = {k: linked_folder(files[:k], tmp / f"set{k}") for k in sorted({1, n, 2 * n, m})}
        env = child_env(str(tmp / "pycache"))
        print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs, "
              f"Python {platform.python_version()}, load average {os.getloadavg()[0]:.1f} at start")
        sizes = [f.stat().st_size for f in files]
        print(f"meshes: {len(files)} procedural vehicles exported to binary PLY ({np.mean(sizes) / 1e3:.0f} kB each; "
              f"export {export_s:.1f} s, not timed); --lidar {args.lidar}, {args.sweeps} sweeps; best of {args.repeats}")
        workers = [int(w) for w in args.workers.split(",")]
        columns = [(root, w) for root in roots for w in workers]  # a column per checkout and worker count
        for i, (root, w) in enumerate(columns):
            print(f"  [{i}] {root}, --workers {w}")

        # 1 and 3: whole processes, the checkouts interleaved.
        runs = [(f"pcgen render, {k} mesh{'es' if k > 1 else ''}", k) for k in (1, n, 2 * n, m)]
        best = {(label, i): (float("inf"), float("inf")) for label, _ in runs for i in range(len(columns))}
        naive_best = (float("inf"), float("inf"))
        naive_argv = [str(Path(__file__).resolve()), "--naive-child", str(sets[m]), "--lidar", args.lidar,
                      "--sweeps", str(args.sweeps)]
        for root, w in columns:  # warm-up: bytecode (the helpers' modules too) and page caches
            timed_run(render_argv(sets[n], tmp / "out", args.lidar, args.sweeps, w), root, env, tmp / "out")
        for _ in range(args.repeats):
            for label, k in runs:
                for i, (root, w) in enumerate(columns):
                    wall, cpu = timed_run(render_argv(sets[k], tmp / "out", args.lidar, args.sweeps, w), root, env, tmp / "out")
                    old = best[(label, i)]
                    best[(label, i)] = (min(old[0], wall), min(old[1], cpu))
            wall, cpu = timed_run(naive_argv, ROOT, env)
            naive_best = (min(naive_best[0], wall), min(naive_best[1], cpu))

        # 2 and 4: in this process.
        backends = args.backends.split(",")
        all_parts = {b: breakdown(files[: args.breakdown], args.lidar, args.sweeps, b, args.repeats) for b in backends}
        floor = all_parts[backends[0]]["build"] + all_parts[backends[0]]["cast"]

        def cell(i: int, label: str) -> str:
            wall, cpu = best[(label, i)]
            return f"{wall:7.2f} ({cpu:6.2f})"

        print("\nwhole processes: wall s (CPU s)" + "".join(f"{f'[{i}]':>18}" for i in range(len(columns))))
        for label, _ in runs:
            print(f"  {label:<32}" + "".join(f"{cell(i, label):>18}" for i in range(len(columns))))
        print(f"  {f'naive loop, {m} meshes':<32}{naive_best[0]:7.2f} ({naive_best[1]:6.2f})  (this checkout)")
        per = [(best[(runs[2][0], i)][0] - best[(runs[1][0], i)][0]) / n for i in range(len(columns))]
        per_cpu = [(best[(runs[2][0], i)][1] - best[(runs[1][0], i)][1]) / n for i in range(len(columns))]
        print(f"  {f'one more instance ({2 * n} - {n}) / {n}':<32}"
              + "".join(f"{f'{p * 1e3:6.1f} ms ({c * 1e3:5.1f})':>18}" for p, c in zip(per, per_cpu)))
        print(f"  {'per instance / Embree floor':<32}" + "".join(f"{p / floor:18.2f}" for p in per))
        print(f"  {f'render / naive loop, {m} meshes':<32}"
              + "".join(f"{best[(runs[3][0], i)][0] / naive_best[0]:18.2f}" for i in range(len(columns))))

        for backend, parts in all_parts.items():
            own = parts["build"] + parts["cast"]
            print(f"\nin this process, --backend {backend}, per instance (mean of {min(args.breakdown, len(files))} files, "
                  f"best of {args.repeats}), ms:")
            print(f"  read + sha256 {parts['read'] * 1e3:6.2f}   parse {parts['parse'] * 1e3:6.2f} (trimesh "
                  f"{parts['parse_trimesh'] * 1e3:.1f})   load (read, parse, checks, normalise) {parts['load'] * 1e3:6.2f}")
            print(f"  render {parts['render'] * 1e3:6.2f} (build {parts['build'] * 1e3:.2f} + culled cast "
                  f"{parts['cast'] * 1e3:.2f} + post-processing)   rows {parts['rows'] * 1e3:5.2f}   write {parts['write'] * 1e3:5.2f}")
            print(f"  total {parts['total'] * 1e3:6.2f} = {parts['total'] / own:.2f} x its floor "
                  f"(build + culled cast {own * 1e3:.2f}); {parts['rays']:.0f} rays, {parts['points']:.0f} points per instance")


if __name__ == "__main__":
    main()
