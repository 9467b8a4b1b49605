"""The ``mvdeepsdf`` command line (training and reconstruction commands arrive with stage one)."""

from __future__ import annotations

from typing import Annotated

import typer

from data_manifests.exit_codes import check_output_folder, cli_group, exit_job

# Exit codes: the rule of data_manifests.exit_codes (0 all done, 1 some items failed and recorded,
# 2 nothing done / usage error); cli_group() turns usage errors and OS errors into one line, exit 2.
app = typer.Typer(help="MV-DeepSDF: implicit vehicle reconstruction from multi-sweep LiDAR (exit codes: 0 all done, "
                  "1 some items failed, 2 nothing done or a usage error).", no_args_is_help=True, add_completion=False,
                  cls=cli_group("mvdeepsdf"))

# Option defaults: the config dataclasses' (FitJobConfig, TrainMVConfig, MeshJobConfig, ...), written
# here as literals because importing those modules imports torch, which this module must not need
# (``mvdeepsdf info`` reports a missing torch, ``--help`` stays fast); tests/test_cli_defaults.py
# compares every option with its config field, so a default changed on one side only fails there.
DEFAULT_TRAIN_PRESET = "cpu"
"""``train-decoder`` without ``--preset`` (or ``--resume`` of a run with a config): a key of
:data:`mvdeepsdf.decoder.train.TRAIN_PRESETS`."""


@app.command()
def info(
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Print the torch build and the compute device mvdeepsdf would use."""
    if device not in ("auto", "cpu", "cuda") and not device.startswith("cuda:"):
        typer.echo(f"error: --device {device!r}: choose auto, cpu or cuda", err=True)
        raise typer.Exit(2)
    try:
        import torch
    except ImportError:
        typer.echo("error: mvdeepsdf needs torch: pip install 'mvdeepsdf-toolkit[train]' (see the README)", err=True)
        raise typer.Exit(2)
    chosen = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    if chosen == "cuda" and not torch.cuda.is_available():
        typer.echo("error: --device cuda but no CUDA device is available", err=True)
        raise typer.Exit(2)
    typer.echo(f"torch {torch.__version__}; device {chosen}; threads {torch.get_num_threads()}")


@app.command()
def mesh(
    latents: Annotated[str, typer.Option(help="Latents shard (.parquet) or latents folder (manifest.json + shards); a path or s3:// URL.")],
    decoder: Annotated[str, typer.Option(help="Decoder run folder or s3:// prefix (holds decoder.pt).")],
    out: Annotated[str, typer.Option(help="Output folder or s3:// prefix: one mesh per row, plus meshing.json (keeps the complete meshes of an earlier run with the same inputs).")],
    resolution: Annotated[int, typer.Option(min=2, help="Grid points per axis over [-bound, bound]^3.")] = 256,
    file_format: Annotated[str, typer.Option("--format", help="Mesh file format: ply or obj.")] = "ply",
    dense: Annotated[bool, typer.Option("--dense", help="Evaluate the whole grid (slow reference) instead of coarse-to-fine.")] = False,
    instance: Annotated[list[str] | None, typer.Option(help="Mesh only this instance id (repeatable).")] = None,
    kind: Annotated[list[str] | None, typer.Option(help="Mesh only rows of this latent kind (repeatable).")] = None,
    bound: Annotated[float, typer.Option(help="Half-size of the grid cube, canonical units.")] = 1.05,
    coarse_factor: Annotated[int, typer.Option(min=1, help="Coarse lattice spacing in grid steps (coarse-to-fine).")] = 4,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Mesh latent codes with a trained decoder: <instance_id>.ply (or <instance_id>_sweep<k>.ply) per row (resumes).

    Exit code 0: every row meshed; 1: some rows gave no surface (listed in meshing.json); 2: no mesh written."""
    check_output_folder(out)
    import contextlib
    import logging
    import sys

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from data_manifests import StorageError
    from mvdeepsdf.meshing.job import MeshJobConfig, MeshJobError, mesh_latents
    from mvdeepsdf.meshing.extract import MeshingConfig
    from mvdeepsdf.runtime.runs import RunError

    try:
        config = MeshJobConfig(
            meshing=MeshingConfig(resolution=resolution, bound=bound, coarse_factor=coarse_factor),
            file_format=file_format.lower(),
            dense=dense,
            instances=tuple(instance or ()),
            kinds=tuple(kind or ()),
            device=device,
        )
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    with contextlib.ExitStack() as stack:
        bar = None

        def progress(done: int, total: int, name: str) -> None:
            nonlocal bar
            if bar is None:
                bar = stack.enter_context(typer.progressbar(length=total, label="meshing", show_pos=True, file=sys.stderr))
            bar.update(1)

        try:
            records = mesh_latents(latents, decoder, out, config, progress=progress)
        except (MeshJobError, RunError, StorageError, ValueError) as exc:  # ValueError: a locked folder, a bad input
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
    empty = [r for r in records if r.file is None]
    made = [r for r in records if not r.kept]
    kept = len(records) - len(made)
    evals = sum(r.evaluations for r in made)
    typer.echo(f"wrote {sum(r.file is not None for r in made)} meshes to {out} ({evals} decoder evaluations)"
               + (f"; kept {kept} from an earlier run" if kept else ""))
    for r in empty:
        typer.echo(f"no surface for {r.instance_id} (sweep {r.sweep_index}): {r.message}", err=True)
    exit_job(len(records) - len(empty), len(empty), "row", out, "meshing.json")


@app.command("fit-latents")
def fit_latents_cmd(
    sweeps: Annotated[str, typer.Option(help="Sweep data set folder or s3://bucket/prefix (written by `pcgen render`).")],
    decoder: Annotated[str, typer.Option(help="Decoder run folder or s3:// prefix (holds decoder.pt).")],
    out: Annotated[str, typer.Option(help="Output folder (or s3://bucket/prefix) for latents-*.parquet and manifest.json.")],
    protocol: Annotated[str, typer.Option(help="Fitting protocol: fast (default, tuned) or paper (800 iterations, 8000 samples).")] = "fast",
    stacked: Annotated[bool, typer.Option("--stacked", help="One latent per vehicle from all its sweeps stacked (DeepSDF+MS).")] = False,
    batch: Annotated[int, typer.Option(min=1, help="Latents optimised together in one forward/backward pass.")] = 16,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    seed: Annotated[int, typer.Option(help="Global seed (each latent depends on it and its instance and sweep only).")] = 0,
    init_latents: Annotated[str | None, typer.Option(help="Latents folder or s3:// prefix of the decoder's training codes (default: DECODER/latents when present).")] = None,
    no_free_space: Annotated[bool, typer.Option("--no-free-space", help="No free-space samples on the sensor-to-hit segments (the paper's samples only).")] = False,
    max_rows: Annotated[int, typer.Option(min=1, help="Roll over to a new shard after this many latents.")] = 4096,
    split: Annotated[list[str] | None, typer.Option(help="Fit only the vehicles of this split (repeatable; default: every vehicle).")] = None,
    threads: Annotated[int, typer.Option(min=0, help="torch CPU threads (0: torch's default); 1 is often fastest on a busy machine.")] = 0,
    executor: Annotated[str, typer.Option("--executor", help="Where batches are fitted: local (this process) or ray (CPU tasks on a Ray cluster).")] = "local",
    ray_address: Annotated[str | None, typer.Option("--ray-address", help="Address of a running Ray cluster (auto, HOST:6379, ray://HOST:10001); default: start Ray here with --workers CPUs.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="local: processes fitting the batches on the CPU, one torch thread each (1: this process); --executor ray without --ray-address: CPUs of the Ray runtime started here.")] = 1,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Delete the output folder first.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Fit one DeepSDF latent per sweep (the paper's equation 1), or per vehicle with --stacked (resumes).

    Exit code 0: every sweep fitted; 1: some skipped (empty sweeps, listed in manifest.json); 2: nothing fitted."""
    check_output_folder(out, overwrite_option=True)
    import logging

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    from rich.table import Table

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from data_manifests import ExecutorConfig, ExecutorError, StorageError, check_executor
    from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig, FitJobError, LatentsError, SampleConfig, run_fit_job
    from mvdeepsdf.runtime.runs import RunError
    from mvdeepsdf.data.sweeps import SweepDataError

    console = Console(stderr=True)
    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    if protocol not in PROTOCOLS:
        typer.echo(f"error: --protocol {protocol!r}: choose one of {', '.join(PROTOCOLS)}", err=True)
        raise typer.Exit(2)
    try:
        samples = SampleConfig(free_space_per_point=0) if no_free_space else SampleConfig()
        run_on = ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address)
        check_executor(run_on)
        config = FitJobConfig(
            sweeps=sweeps, decoder=decoder, out=out, protocol=PROTOCOLS[protocol], samples=samples,
            stacked=stacked, batch=batch, device=device, seed=seed,
            init_latents=init_latents, max_rows=max_rows, splits=tuple(split or ()), overwrite=overwrite,
            executor=run_on,
        )
    except (ValueError, ExecutorError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    columns = [TextColumn("[bold]fit-latents"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task("fit", total=None)

        def on_progress(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        try:
            summary = run_fit_job(config, on_progress=on_progress)
        except (FitJobError, LatentsError, RunError, SweepDataError, ValueError, ExecutorError, StorageError) as exc:
            progress.stop()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
    if summary.already_complete:
        console.print(f"{out}: already complete (same config); nothing to do", soft_wrap=True)
    table = Table(title=f"mvdeepsdf fit-latents -> {out}", show_header=False)
    for key, value in [
        ("protocol", protocol + (" (stacked)" if stacked else "")),
        ("device", summary.device),
        ("start", summary.init),
        ("latents", summary.latents),
        ("vehicles", summary.instances),
        ("resumed from earlier run", summary.resumed_latents),
        ("fitted now", summary.fitted),
        ("latents / s", f"{summary.latents_per_second:.2f}"),
        ("mean iterations", f"{summary.mean_iterations:.1f}"),
        ("mean final loss", f"{summary.mean_final_loss:.5f}"),
        ("failures (empty sweeps)", len(summary.failures)),
        ("seconds", f"{summary.seconds:.2f}"),
    ]:
        table.add_row(key, str(value))
    console.print(table)
    for f in summary.failures[:20]:
        console.print(f"[yellow]skipped[/] {f['instance_id']}: {f['reason']}", soft_wrap=True)
    exit_job(summary.latents, len(summary.failures), "sweep", out, "manifest.json")


@app.command("train-decoder")
def train_decoder_cmd(
    sdf: Annotated[str, typer.Option(help="SDF data set folder or s3:// prefix (manifest.json of kind sdf + shards, from `pcgen sdf`).")],
    out: Annotated[str, typer.Option(help="Run folder or s3:// prefix: config.json, checkpoint.pt, metrics.csv, decoder.pt, latents/.")],
    preset: Annotated[str | None, typer.Option(help=f"Training preset: paper, cpu or tiny (default {DEFAULT_TRAIN_PRESET}; with --resume: the run's config).")] = None,
    epochs: Annotated[int | None, typer.Option(min=1, help="Epochs (passes over all shapes).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/checkpoint.pt (same result as an uninterrupted run).")] = False,
    device: Annotated[str | None, typer.Option(help="auto, cpu or cuda.")] = None,
    samples_per_shape: Annotated[int | None, typer.Option(min=1, help="SDF samples per shape per epoch.")] = None,
    batch_shapes: Annotated[int | None, typer.Option(min=1, help="Shapes per optimiser step.")] = None,
    checkpoint_every: Annotated[int | None, typer.Option(min=0, help="Epochs between checkpoints (0: only at the end).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the initialisation and the sampling.")] = None,
    split: Annotated[list[str] | None, typer.Option(help="Train on SDF rows of this split only (repeatable; default: all rows).")] = None,
    threads: Annotated[int | None, typer.Option(min=0, help="torch CPU threads (default: torch's; 1 is faster on a busy shared machine).")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Train the DeepSDF decoder and one latent per training shape (stage one; under torchrun: data-parallel).

    Exit code 0: trained; 2: nothing trained (a usage error, bad input, a training error)."""
    check_output_folder(out)
    import dataclasses
    import json
    import logging

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from data_manifests.storage import StorageError, join, open_storage

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from mvdeepsdf.runtime import distributed
    from mvdeepsdf.runtime.runs import RunError
    from mvdeepsdf.decoder.sdf_samples import SdfDataError
    from mvdeepsdf.decoder.train import CONFIG_FILE, TRAIN_PRESETS, TrainDecoderConfig, train_decoder

    console = Console(stderr=True)
    if threads is not None:
        import torch

        torch.set_num_threads(max(1, threads))
    try:
        if preset is not None and preset not in TRAIN_PRESETS:
            raise ValueError(f"--preset {preset!r}: choose one of {', '.join(TRAIN_PRESETS)}")
        run = open_storage(out)
        if resume and preset is None and run.is_file(CONFIG_FILE):
            base = TrainDecoderConfig.from_dict(json.loads(run.read_text(CONFIG_FILE)))
        else:
            base = TRAIN_PRESETS[preset or DEFAULT_TRAIN_PRESET]
        overrides = {
            "epochs": epochs, "device": device, "samples_per_shape": samples_per_shape, "shapes_per_batch": batch_shapes,
            "checkpoint_every": checkpoint_every, "seed": seed, "splits": tuple(split) if split else None,
        }
        config = dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})
    except (ValueError, TypeError, json.JSONDecodeError, StorageError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    columns = [TextColumn("[bold]train-decoder"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console, disable=not distributed.is_main()) as progress:
        task = progress.add_task("epochs", total=config.epochs, loss="-")

        def on_epoch(stats) -> None:
            progress.update(task, completed=stats.epoch, loss=f"{stats.loss:.5f}")

        try:
            result = train_decoder(sdf, out, config, resume=resume, on_epoch=on_epoch)
        except (SdfDataError, RunError, ValueError, FloatingPointError, StorageError) as exc:
            progress.stop()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
        finally:
            distributed.cleanup()
    if distributed.is_main():
        console.print(
            f"decoder {result.decoder_id}: {result.epochs} epochs on {len(result.instance_ids)} shapes, final loss "
            f"{result.final_loss:.5f}, {result.seconds:.1f} s -> {join(out, 'decoder.pt')}, latents in {result.latents_dir}"
        )


@app.command("train")
def train_cmd(
    shards: Annotated[str, typer.Option("--shards", help="Sweep folder or s3:// prefix (from `pcgen render`).")],
    latents: Annotated[str, typer.Option("--latents", help="Per-sweep latents folder or s3:// prefix (from `mvdeepsdf fit-latents`).")],
    decoder: Annotated[str, typer.Option("--decoder", help="Decoder run folder or s3:// prefix; its latents/ are the targets.")],
    out: Annotated[str, typer.Option("--out", help="Run folder or s3:// prefix: config.json, checkpoint.pt, metrics.csv, model.pt.")],
    epochs: Annotated[int, typer.Option(min=1, help="Epochs (the paper: 20).")] = 20,
    lr: Annotated[float, typer.Option(help="Adam learning rate (the paper: 1e-5).")] = 1e-5,
    batch_vehicles: Annotated[int, typer.Option(min=1, help="Vehicles per step (the paper: 1).")] = 1,
    variant: Annotated[str, typer.Option(help="full, encoder_only, multiplicative or max_pool (the paper's ablations).")] = "full",
    feature_size: Annotated[int, typer.Option(min=1, help="PCN global feature size (the paper: 1024).")] = 1024,
    head_init: Annotated[str, typer.Option(help="Final map's initialisation: default (the paper's) or mean_latent (start at the mean-latent baseline).")] = "default",
    points: Annotated[int, typer.Option(min=1, help="FPS points per sweep (the paper: 256).")] = 256,
    max_sweeps: Annotated[int | None, typer.Option(min=1, help="Use at most this many sweeps per vehicle.")] = None,
    split: Annotated[str, typer.Option(help="Sweep split to train on ('' for all).")] = "train",
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/checkpoint.pt.")] = False,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of the initialisation and the data order.")] = 0,
) -> None:
    """Train the MV-DeepSDF set network on sweeps + per-sweep latents -> ground-truth latents (stage two; under torchrun: data-parallel).

    Exit code 0: trained; 2: nothing trained (a usage error, bad input, a training error)."""
    check_output_folder(out)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from data_manifests.storage import StorageError, join
    from mvdeepsdf.runtime import distributed
    from mvdeepsdf.data.latents import read_latents
    from mvdeepsdf.setnet.network import MVNetConfig
    from mvdeepsdf.runtime.runs import RunError
    from mvdeepsdf.data.sweeps import SweepDataError
    from mvdeepsdf.setnet.train import TrainMVConfig, train_mv

    console = Console(stderr=True)
    targets = join(decoder, "latents")
    try:
        dim = read_latents(latents).latents.shape[1]
        config = TrainMVConfig(
            net=MVNetConfig(latent_size=dim, feature_size=feature_size, variant=variant, head_init=head_init), epochs=epochs, lr=lr,
            batch_vehicles=batch_vehicles, points_per_sweep=points, max_sweeps=max_sweeps, train_split=split or None, seed=seed,
        )
    except Exception as exc:  # bad folder or option: one clear line
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    columns = [TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("train {task.fields[tl]} val {task.fields[vl]}"), TimeElapsedColumn()]
    with Progress(*columns, console=console, disable=not distributed.is_main()) as progress:
        task = progress.add_task("epochs", total=epochs, tl="-", vl="-")

        def on_epoch(e) -> None:
            progress.update(task, completed=e.epoch, tl=f"{e.train_loss:.3g}", vl=f"{e.val_loss:.3g}")

        try:
            history = train_mv(shards, latents, targets, out, config, device=device, resume=resume, on_epoch=on_epoch)
        except (RunError, SweepDataError, ValueError, StorageError) as exc:
            progress.stop()
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
        finally:
            distributed.cleanup()
    last = history[-1] if history else None
    if last is not None and distributed.is_main():
        console.print(f"MV-DeepSDF ({variant}): {last.epoch} epochs, train MSE {last.train_loss:.4g}, val MSE {last.val_loss:.4g} -> {join(out, 'model.pt')}")


@app.command("reconstruct")
def reconstruct_cmd(
    sweeps: Annotated[str, typer.Option(help="Sweep folder or s3:// prefix (from `pcgen render`) of the vehicles to reconstruct.")],
    decoder: Annotated[str, typer.Option(help="Decoder run folder or s3:// prefix (holds decoder.pt) the MV runs were trained against.")],
    out: Annotated[str, typer.Option(help="Output folder or s3:// prefix: OUT/<method>/{latents,meshes}/, OUT/reconstruct.json.")],
    model: Annotated[list[str] | None, typer.Option(help="MV-DeepSDF run folder or s3:// prefix (model.pt), as RUN or NAME=RUN (repeatable; the first bare RUN is named 'mvdeepsdf').")] = None,
    latents: Annotated[str | None, typer.Option(help="Per-sweep latents folder or s3:// prefix (from `fit-latents`); default: fit them into OUT/sweep_latents (fast protocol).")] = None,
    stacked_latents: Annotated[str | None, typer.Option(help="Stacked latents folder or s3:// prefix (from `fit-latents --stacked`) for the deepsdf_stacked baseline.")] = None,
    baseline: Annotated[list[str] | None, typer.Option(help="Baselines to produce (repeatable): deepsdf_best_single, deepsdf_stacked, mean_latent; default all (stacked needs --stacked-latents).")] = None,
    no_baselines: Annotated[bool, typer.Option("--no-baselines", help="Only the MV-DeepSDF runs.")] = False,
    resolution: Annotated[int, typer.Option(min=2, help="Marching-cubes grid points per axis over [-bound, bound]^3.")] = 128,
    file_format: Annotated[str, typer.Option("--format", help="Mesh file format: ply or obj.")] = "ply",
    split: Annotated[str | None, typer.Option(help="Reconstruct only vehicles of this sweep split (default: all).")] = None,
    instance: Annotated[list[str] | None, typer.Option(help="Reconstruct only this instance id (repeatable).")] = None,
    max_sweeps: Annotated[int | None, typer.Option(min=1, help="Use at most this many sweeps per vehicle (default: the MV run's setting, else all).")] = None,
    points: Annotated[int | None, typer.Option(min=1, help="FPS points per sweep (default: the MV run's setting, else 256).")] = None,
    batch: Annotated[int, typer.Option(min=1, help="Vehicles per MV-DeepSDF pass and latents per fitting batch.")] = 16,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of the latent fitting (when --latents is not given).")] = 0,
    threads: Annotated[int, typer.Option(min=0, help="torch CPU threads (0: torch's default).")] = 0,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Reconstruct each vehicle with MV-DeepSDF and the baselines: one latent and one mesh per vehicle and method.

    Exit code 0: every mesh written; 1: some latents gave no surface (listed in each method's meshing.json);
    2: no mesh written."""
    check_output_folder(out)
    import logging

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from data_manifests import StorageError
    from mvdeepsdf.fitting import FitJobError
    from mvdeepsdf.evaluation.reconstruction import BASELINES, ReconstructConfig, ReconstructError, model_specs, reconstruct
    from mvdeepsdf.runtime.runs import RunError
    from mvdeepsdf.data.sweeps import SweepDataError

    if threads > 0:
        import torch

        torch.set_num_threads(threads)
    try:
        config = ReconstructConfig(
            sweeps=sweeps, decoder=decoder, out=out, models=model_specs(model or []),
            latents=latents, stacked_latents=stacked_latents,
            baselines=() if no_baselines else tuple(baseline or BASELINES), resolution=resolution,
            file_format=file_format.lower(), split=split, instances=tuple(instance or ()), max_sweeps=max_sweeps,
            points_per_sweep=points, batch=batch, device=device, seed=seed,
        )
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)

    def progress(stage: str, done: int, total: int) -> None:
        if done == total:
            typer.echo(f"{stage}: {done} / {total}", err=True)

    try:
        result = reconstruct(config, progress=progress)
    except (ReconstructError, RunError, SweepDataError, FitJobError, ValueError, StorageError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    typer.echo(f"reconstructed {len(result.instances)} vehicles in {result.seconds:.1f} s -> {out}")
    for m in result.methods:
        kind = "per sweep" if m.per_sweep else "per vehicle"
        typer.echo(f"  {m.name}: {len(m.records) - m.empty} meshes ({kind}) in {m.meshes}" + (f", {m.empty} without a surface" if m.empty else ""))
    empty = sum(m.empty for m in result.methods)
    exit_job(sum(len(m.records) for m in result.methods) - empty, empty, "mesh", out, "the methods' meshing.json")


@app.command("evaluate")
def evaluate_cmd(
    out: Annotated[str, typer.Option(help="Output folder or s3:// prefix: results.csv, results.md, per_vehicle.csv, evaluation.json, figures/.")],
    methods: Annotated[list[str] | None, typer.Option("--methods", "--method", help="NAME=DIR: a method's meshes folder or s3:// prefix (repeatable; rows in this order).")] = None,
    run: Annotated[str | None, typer.Option(help="A `mvdeepsdf reconstruct` output folder or s3:// prefix: evaluate all its methods (before any --methods).")] = None,
    protocol: Annotated[str, typer.Option(help="synthetic (Chamfer to ground-truth meshes) or wild (ACD and recall to the stacked sweeps).")] = "synthetic",
    gt_meshes: Annotated[str | None, typer.Option(help="Folder or s3:// prefix of normalised ground-truth meshes <instance_id>.ply (`pcgen meshes export`); synthetic.")] = None,
    sweeps: Annotated[str | None, typer.Option(help="Sweep folder or s3:// prefix: the ground truth of the wild protocol; drawn in the figures.")] = None,
    points: Annotated[int, typer.Option(min=1, help="Points sampled on each mesh (the paper: 30000).")] = 30000,
    recall_threshold: Annotated[float, typer.Option(help="Wild: recall threshold t on the squared distance, squared canonical units (the paper: 0.1).")] = 0.1,
    recall_distance: Annotated[bool, typer.Option("--recall-distance", help="Wild: t bounds the distance, not the squared distance (the reading the paper's numbers support; see docs/evaluation.md).")] = False,
    figures: Annotated[int, typer.Option(min=0, help="Figures for the first N vehicles (0: none).")] = 8,
    instance: Annotated[list[str] | None, typer.Option(help="Evaluate only this instance id (repeatable).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the surface sampling.")] = 0,
    unit_sphere: Annotated[bool, typer.Option("--unit-sphere", help="Score in DeepSDF's unit-sphere units (the paper's): each vehicle scaled by 1 / (1.03 max|v|) of its ground-truth mesh; needs --gt-meshes.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Score reconstructions (docs/method.md section 6): CD (synthetic) or ACD + recall (wild), mean and median x 1e3.

    Exit code 0: scored; 2: nothing scored (a usage error, bad input)."""
    check_output_folder(out)
    import logging

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from data_manifests import StorageError
    from mvdeepsdf.evaluation.scoring import EvalConfig, EvaluateError, evaluate, results_markdown
    from mvdeepsdf.evaluation.reconstruction import ReconstructError, parse_named, read_reconstruction
    from mvdeepsdf.data.sweeps import SweepDataError

    try:
        pairs = read_reconstruction(run) if run is not None else []
        for value in methods or []:
            if "=" not in value:
                raise EvaluateError(f"--methods {value!r}: expected NAME=DIR")
            pairs.append(parse_named(value, ""))
        if not pairs:
            raise EvaluateError("nothing to evaluate: give --run DIR and/or --methods NAME=DIR")
        config = EvalConfig(protocol=protocol, points=points, recall_threshold=recall_threshold, recall_squared=not recall_distance, figures=figures,
                            instances=tuple(instance or ()), seed=seed, unit_sphere=unit_sphere)
        result = evaluate(pairs, out, config, gt_meshes=gt_meshes, sweeps=sweeps)
    except (EvaluateError, ReconstructError, SweepDataError, ValueError, StorageError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    typer.echo(results_markdown(result, config))
    typer.echo(f"wrote {out}/results.csv, results.md, per_vehicle.csv" + (", figures/" if "figures" in result.files else ""))


@app.callback()
def _root() -> None:
    """MV-DeepSDF commands."""


def main() -> None:
    app()


if __name__ == "__main__":
    main()
