"""Where the ``cpu`` pipeline preset's time goes: short slices of its stages at their real sizes, each
alternative measured side by side with today's setting.

On a run folder of the ``cpu`` preset holding its SDF samples, sweeps and a decoder (for example
``python -m pipelines run --preset cpu --out DIR --until sdf``, then a decoder of a few epochs: the
``--train`` option below trains one), it measures, interleaved and ``--repeats`` times (the minimum
is kept: the machine is shared, and other jobs only ever add time):

- ``decoder``: seconds per epoch of the cpu training preset (6 x 128, 36 shapes, 4 x 4096 samples a
  step) with 1 torch thread, 2 threads (also with ``OMP_WAIT_POLICY=PASSIVE``: waiting threads sleep
  instead of spinning), and 2 torchrun ranks of 1 thread (``--train-processes 2``);
- ``fit``: seconds per latent of the ``fast`` protocol on the sweeps of the first ``--fit-vehicles``
  test vehicles, in this process with 1 thread and batch 16 (today), 2 threads, batch 32 and 64, and
  in 2 worker processes of 1 thread (``torch_workers = 2``); and whether each gives the same bits as today;
- ``mesh``: seconds per 128^3 mesh (coarse-to-fine) of those latents with 1 and 2 threads and in 2
  worker processes of 1 thread (and whether those give the same files);
- ``evaluate``: seconds per mesh scored (30,000 points, synthetic protocol).

Then it multiplies each by the preset's counts (epochs, latents, meshes) into a per-stage estimate
of the whole run: an extrapolation, printed as such.

Run: ``python benchmarks/bench_cpu_pipeline.py --run DIR [--repeats 2] [--only decoder,fit,mesh,evaluate]``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from pipelines.presets import pipeline_preset

_TRAIN = """
import json, sys, torch
from mvdeepsdf.decoder.train import TrainDecoderConfig, train_decoder
torch.set_num_threads(int(sys.argv[1]))
train_decoder(sys.argv[3], sys.argv[4], TrainDecoderConfig.from_dict(json.loads(sys.argv[2])))
"""


def _load() -> str:
    return f"load {os.getloadavg()[0]:.1f}"


# -- decoder --------------------------------------------------------------------------------------
def decoder_epochs(run: Path, work: Path, epochs: int, repeats: int) -> dict[str, float]:
    """Mode -> the least seconds per epoch (the first epoch of each run left out: allocation, caches)."""
    from mvdeepsdf.decoder.train import train_preset
    from pipelines.torchrun import train_under_torchrun

    cfg = train_preset("cpu", splits=("train",), seed=0, device="cpu", tensorboard=False, epochs=epochs, checkpoint_every=0)
    best: dict[str, float] = {}
    for rep in range(repeats):
        for mode in ("1 thread", "2 threads", "2 threads, passive OpenMP", "2 ranks x 1 thread"):
            out = work / "decoder"
            shutil.rmtree(out, ignore_errors=True)
            if mode.startswith("2 ranks"):
                job = {"job": "decoder", "sdf": str(run / "sdf"), "run": str(out), "config": cfg.to_dict(), "resume": False}
                train_under_torchrun("bench", [job], 2, work / "torchrun", 1)
            else:  # passive: OpenMP threads sleep at once when they wait (libgomp reads this at start-up)
                env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"} if "passive" in mode else None
                subprocess.run([sys.executable, "-c", _TRAIN, mode[0], json.dumps(cfg.to_dict()), str(run / "sdf"), str(out)],
                               check=True, capture_output=True, env=env)
            with open(out / "metrics.csv", newline="") as f:
                seconds = [float(r["seconds"]) for r in csv.DictReader(f)][1:]
            best[mode] = min(best.get(mode, np.inf), min(seconds))
            print(f"  decoder, {mode}: {min(seconds):.3f} s/epoch (repeat {rep + 1}, {_load()})", flush=True)
    return best


# -- latent fitting -------------------------------------------------------------------------------
FIT_MODES = {  # name -> (threads, batch, worker processes)
    "1 thread, batch 16": (1, 16, 1), "2 threads, batch 16": (2, 16, 1), "1 thread, batch 32": (1, 32, 1),
    "1 thread, batch 64": (1, 64, 1), "2 processes x 1 thread, batch 16": (1, 16, 2),
}
"""The fitting settings compared; the first is the ``cpu`` preset's before ``torch_workers``."""


def fit_latents(run: Path, work: Path, vehicles: int, repeats: int, only: list[str] | None = None,
                ) -> tuple[dict[str, float], dict[str, bool], Path]:
    """Mode -> the least seconds per latent, mode -> same bits as today's; and today's latents folder."""
    from data_manifests import ExecutorConfig
    from mvdeepsdf.data.latents import read_latents
    from mvdeepsdf.data.subsets import subset_sweeps
    from mvdeepsdf.data.sweeps import SweepReader
    from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig, run_fit_job

    split = json.loads((run / "split" / "split.json").read_text())["splits"]
    test = sorted(i for i, s in split.items() if s == "test")[:vehicles]
    sweeps = work / "fit_sweeps"
    shutil.rmtree(sweeps, ignore_errors=True)
    counts = SweepReader(run / "sweeps" / "waymo").scan().sweeps_per_instance
    subset_sweeps(run / "sweeps" / "waymo", sweeps, keep={i: range(counts[i]) for i in test})
    modes = {k: v for i, (k, v) in enumerate(FIT_MODES.items()) if only is None or i == 0 or k in only}
    best: dict[str, float] = {}
    latents: dict[str, np.ndarray] = {}
    before = torch.get_num_threads()
    try:
        for rep in range(repeats):
            for name, (threads, batch, workers) in modes.items():
                torch.set_num_threads(threads)
                out = work / "fit" / name.replace(" ", "_").replace(",", "")
                shutil.rmtree(out, ignore_errors=True)
                t = time.perf_counter()
                s = run_fit_job(FitJobConfig(sweeps=sweeps, decoder=run / "decoder", out=out, protocol=PROTOCOLS["fast"],
                                             batch=batch, device="cpu", seed=0, executor=ExecutorConfig(workers=workers)))
                per = (time.perf_counter() - t) / s.fitted
                best[name] = min(best.get(name, np.inf), per)
                latents[name] = read_latents(out).latents
                print(f"  fit, {name}: {per:.3f} s/latent, {s.fitted} latents, {s.mean_iterations:.0f} iterations "
                      f"(repeat {rep + 1}, {_load()})", flush=True)
    finally:
        torch.set_num_threads(before)
    base = latents["1 thread, batch 16"]
    same = {name: bool(np.array_equal(z, base)) for name, z in latents.items()}
    for name, z in latents.items():
        if not same[name]:
            print(f"  fit, {name}: latents differ from today's by up to {np.abs(z - base).max():.2e}")
    return best, same, work / "fit" / "1_thread_batch_16"


# -- meshing and scoring --------------------------------------------------------------------------
def mesh_and_score(run: Path, latents: Path, work: Path, count: int, resolution: int, points: int,
                   repeats: int) -> dict[str, float]:
    """Mode -> the least seconds per mesh (meshing at 1 and 2 threads, then scoring one mesh)."""
    from mvdeepsdf.evaluation.metrics import chamfer_distance, sample_surface
    from mvdeepsdf.evaluation.scoring import load_mesh
    from mvdeepsdf.meshing.extract import MeshingConfig
    from mvdeepsdf.meshing.job import MeshJobConfig, mesh_latents, open_mesh_workers, read_latent_rows

    rows = read_latent_rows(latents)[:count]
    ids = sorted({r.instance_id for r in rows})
    best: dict[str, float] = {}
    before = torch.get_num_threads()
    try:
        for rep in range(repeats):
            for threads, workers in ((1, 1), (2, 1), (1, 2)):
                torch.set_num_threads(threads)
                out = work / f"meshes_{threads}_{workers}"
                shutil.rmtree(out, ignore_errors=True)
                job = MeshJobConfig(meshing=MeshingConfig(resolution=resolution), instances=tuple(ids), device="cpu")
                with contextlib.ExitStack() as stack:
                    pool = open_mesh_workers(workers)
                    pool = None if pool is None else stack.enter_context(pool)
                    if pool is not None:  # the processes spawned and warm (the pipeline spawns once per stage)
                        t = time.perf_counter()
                        mesh_latents(latents, run / "decoder", work / "warm", job, executor=pool)
                        spawn = time.perf_counter() - t
                        shutil.rmtree(work / "warm")
                    t = time.perf_counter()
                    records = mesh_latents(latents, run / "decoder", out, job, executor=pool)
                    per = (time.perf_counter() - t) / len(records)
                if pool is not None:
                    best["spawning 2 worker processes"] = min(best.get("spawning 2 worker processes", np.inf), spawn - per * len(records))
                    print(f"  spawning {workers} processes and a first job: {spawn:.1f} s", flush=True)
                name = (f"mesh {resolution}^3, {threads} thread{'s' if threads > 1 else ''}" if workers == 1
                        else f"mesh {resolution}^3, {workers} processes x 1 thread")
                best[name] = min(best.get(name, np.inf), per)
                same = all((out / r.file).read_bytes() == (work / "meshes_1_1" / r.file).read_bytes() for r in records if r.file)
                print(f"  {name}: {per:.3f} s/mesh over {len(records)} meshes, the files of 1 thread: {'yes' if same else 'no'} "
                      f"(repeat {rep + 1}, {_load()})", flush=True)
            torch.set_num_threads(1)
            files = sorted(p for p in (work / "meshes_1_1").glob("*.ply"))
            t = time.perf_counter()
            truth = sorted((run / "meshes").glob("*.ply"))  # the test vehicles' (any will do for a timing)
            for i, path in enumerate(files):
                own = run / "meshes" / f"{path.stem.split('_sweep')[0]}.ply"
                gt = sample_surface(*load_mesh(own if own.is_file() else truth[i % len(truth)]), n=points, seed=0)
                chamfer_distance(gt, sample_surface(*load_mesh(path), n=points, seed=1))
            per = (time.perf_counter() - t) / len(files)
            best["score one mesh"] = min(best.get("score one mesh", np.inf), per)
            print(f"  score one mesh ({points} points): {per:.3f} s (repeat {rep + 1}, {_load()})", flush=True)
    finally:
        torch.set_num_threads(before)
    return best


# -- the whole preset -----------------------------------------------------------------------------
def preset_counts(run: Path) -> dict[str, int]:
    """What the cpu preset does at full size on the split of ``run``: epochs, latents fitted, meshes made."""
    from data_manifests import load_dataset_definition
    from mvdeepsdf.decoder.train import TRAIN_PRESETS

    c = pipeline_preset("cpu")
    sweeps = load_dataset_definition(c.dataset).sweeps_per_instance
    split = json.loads((run / "split" / "split.json").read_text())["counts"]
    n, test = sum(split.values()), split["test"]
    models = 1 + int(c.vdc) + len(c.ablations)
    most = max(c.study_sweep_counts)
    best_single_study = test * sum(c.study_sweep_counts)
    return {
        "decoder epochs": c.decoder_epochs or TRAIN_PRESETS[c.decoder_preset].epochs,
        "latents": n * sweeps * (1 + int(c.vdc)) + test,
        "reconstruct meshes": test * (models + 2) + test * sweeps,
        "studies latents": test * most + test * sweeps * len(c.study_points),
        "studies meshes": (2 * test * len(c.study_sweep_counts) + best_single_study
                           + len(c.study_points) * (2 * test + test * sweeps)),
        "studies meshes, best single sweeps meshed once": (2 * test * len(c.study_sweep_counts) + test * most
                                                           + len(c.study_points) * (2 * test + test * sweeps)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="A cpu-preset run folder with sdf/, sweeps/, meshes/, split/ (and decoder/).")
    ap.add_argument("--train", type=int, default=0, help="First train a decoder of this many epochs into RUN/decoder (when it has none).")
    ap.add_argument("--epochs", type=int, default=4, help="Decoder epochs per timed run.")
    ap.add_argument("--fit-vehicles", type=int, default=4, help="Test vehicles whose sweeps are fitted (6 latents each).")
    ap.add_argument("--fit-modes", help="';'-separated fitting settings besides today's (default: all of "
                    + "; ".join(list(FIT_MODES)[1:]) + ").")
    ap.add_argument("--meshes", type=int, default=6, help="Latents meshed per timed run.")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--only", default="decoder,fit,mesh", help="Sections to run: decoder, fit, mesh (mesh includes scoring).")
    args = ap.parse_args()
    sections = set(args.only.split(","))
    c = pipeline_preset("cpu")
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {_load()}")
    if args.train and not (args.run / "decoder" / "decoder.pt").is_file():
        from pipelines.run import run_pipeline

        run_pipeline(pipeline_preset("cpu", decoder_epochs=args.train), args.run, until="decoder")
    work = Path(tempfile.mkdtemp(prefix="bench_cpu_pipeline_"))
    counts = preset_counts(args.run)
    print("the cpu preset at full size:", ", ".join(f"{k} {v}" for k, v in counts.items()))
    per: dict[str, float] = {}
    try:
        if "decoder" in sections:
            print("decoder epochs (the cpu training preset):")
            per.update({f"decoder, {k}": v for k, v in decoder_epochs(args.run, work, args.epochs, args.repeats).items()})
        latents = None
        if "fit" in sections:
            print(f"latent fitting ({args.fit_vehicles} test vehicles, fast protocol):")
            only = None if args.fit_modes is None else [m.strip() for m in args.fit_modes.split(";")]
            best, same, latents = fit_latents(args.run, work, args.fit_vehicles, args.repeats, only)
            per.update({f"fit, {k}": v for k, v in best.items()})
            print("  same bits as 1 thread, batch 16:", ", ".join(f"{k}: {'yes' if v else 'no'}" for k, v in same.items()))
        if "mesh" in sections:
            if latents is None:  # the run's per-sweep latents, else the decoder's training codes
                latents = args.run / "latents" / "sweep"
                latents = latents if latents.is_dir() else args.run / "decoder" / "latents"
            print(f"meshing ({args.meshes} latents) and scoring:")
            per.update(mesh_and_score(args.run, latents, work, args.meshes, c.mesh_resolution, c.chamfer_points, args.repeats))
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print("\nleast seconds per unit, and the ratio to today's setting (measured side by side):")
    groups = {"decoder, ": "decoder, 1 thread", "fit, ": "fit, 1 thread, batch 16", "mesh ": f"mesh {c.mesh_resolution}^3, 1 thread"}
    for k, v in per.items():
        base = next((b for g, b in groups.items() if k.startswith(g)), None)
        ratio = f"  x{per[base] / v:.2f}" if base in per and base != k else ""
        print(f"  {k}: {v:.3f}{ratio}")
    print("\nextrapolated to the full preset (minutes; an extrapolation of the slices above, not a measured run):")
    for k, v in per.items():
        if k.startswith("decoder"):
            print(f"  decoder ({counts['decoder epochs']} epochs), {k[9:]}: {v * counts['decoder epochs'] / 60:.1f}")
        elif k.startswith("fit"):
            print(f"  latents ({counts['latents']}) + studies latents ({counts['studies latents']}), {k[5:]}: "
                  f"{v * counts['latents'] / 60:.1f} + {v * counts['studies latents'] / 60:.1f}")
        elif k.startswith("mesh"):
            print(f"  meshes, {k[5:]}: reconstruct ({counts['reconstruct meshes']}) {v * counts['reconstruct meshes'] / 60:.1f}, "
                  f"studies ({counts['studies meshes']}) {v * counts['studies meshes'] / 60:.1f}, with the best single sweeps "
                  f"meshed once ({counts['studies meshes, best single sweeps meshed once']}) "
                  f"{v * counts['studies meshes, best single sweeps meshed once'] / 60:.1f}")
        elif k == "score one mesh":
            scored = 2 * counts["reconstruct meshes"] + counts["studies meshes"]
            print(f"  scoring ({scored} meshes: the evaluate stage scores each twice, synthetic and wild): {v * scored / 60:.1f}")


if __name__ == "__main__":
    main()
