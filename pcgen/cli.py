"""The ``pcgen`` command line: thin functions that build configs and call the library."""

from __future__ import annotations

import functools
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from data_manifests.config_defaults import comma_list, config_default
from data_manifests.executor import ExecutorConfig
from data_manifests.exit_codes import check_output_file, check_output_folder, cli_group, exit_job
from pcgen.compare_config import CompareConfig
from pcgen.extract.config import DEFAULT_SPLIT, TRACK_FORMATS, ExtractConfig
from pcgen.fit_sensor_config import FitSensorConfig
from pcgen.job_defaults import EXTRACT_JOB, RENDER_JOB, SDF_JOB
from pcgen.mesh_units import DEFAULT_UNITS, REAL_LENGTH_M
from pcgen.occlusion_config import OcclusionConfig
from pcgen.poses import PoseConfig
from pcgen.raycast.backends import RENDER_BACKENDS
from pcgen.render_config import RenderConfig
from pcgen.sdf.config import SdfConfig

if TYPE_CHECKING:
    from rich.console import Console

# Option defaults come from the configs and job defaults they fill (config_default), so each is
# stated once; tests/test_cli_defaults.py checks every option against its field. Those configs live
# in modules without numpy or pyarrow (pcgen/*_config.py, pcgen/job_defaults.py, pcgen/mesh_units.py,
# pcgen/extract/config.py, pcgen/sdf/config.py, pcgen/raycast/backends.py), re-exported where they are
# used, so `pcgen --help` and every command's --help load neither (tests/test_lazy_imports.py). The
# commands import the job functions and rich's tables and progress bars when they run (looked up
# then, e.g. replaced in tests).

# Exit codes: the rule of data_manifests.exit_codes (0 all done, 1 some items failed and recorded,
# 2 nothing done / usage error); cli_group() turns usage errors and OS errors into one line, exit 2.
app = typer.Typer(help="PCGen-style virtual LiDAR over normalised vehicle meshes (exit codes: 0 all done, "
                  "1 some items failed, 2 nothing done or a usage error).", no_args_is_help=True, add_completion=False,
                  cls=cli_group("pcgen"))
meshes_app = typer.Typer(help="Mesh sources: list, export and match to real boxes.", no_args_is_help=True)
app.add_typer(meshes_app, name="meshes")


@functools.cache
def _console() -> Console:
    """The console of the progress bars and reports, on stderr (rich loads with the first report)."""
    from rich.console import Console

    return Console(stderr=True)


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)  # plain text: never wrapped, easy to grep
    raise typer.Exit(code)


def _axes(forward: Optional[str], up: Optional[str]):
    from pcgen.meshes.normalize import AxisConvention

    if forward is None and up is None:
        return None
    try:
        return AxisConvention(forward=forward or "+x", up=up or "+z")
    except ValueError as exc:
        _fail(str(exc))


def _dataset_splits(dataset: Optional[str], items) -> Optional[dict[str, str]]:
    """Split of every item from a dataset definition (None without ``--dataset``)."""
    if dataset is None:
        return None
    from data_manifests import assign_split, load_dataset_definition

    try:
        definition = load_dataset_definition(dataset)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        _fail(str(exc))
    return {it.instance_id: assign_split(it.instance_id, definition) for it in items}


def _executor(kind: str, workers: int, ray_address: Optional[str]):
    """The :class:`~data_manifests.ExecutorConfig` of ``--executor/--workers/--ray-address``; exits 2 when
    it cannot run here (e.g. ``ray`` without Ray installed, saying how to install it)."""
    from data_manifests import ExecutorConfig, ExecutorError, check_executor

    try:
        config = ExecutorConfig(kind=kind, workers=workers, ray_address=ray_address)
        check_executor(config)
    except (ValueError, ExecutorError) as exc:
        _fail(str(exc))
    return config


def _print_summary(command: str, out: str, summary, rows: list[tuple[str, object]], verb: str = "failed") -> None:
    """The end-of-job report of a per-instance job: already-complete note, key/value table, first failures."""
    from rich.markup import escape
    from rich.table import Table

    console = _console()
    if summary.already_complete:
        console.print(f"{out}: already complete (same config); nothing to do")
    table = Table(title=f"pcgen {command} -> {out}", show_header=False)
    for key, value in rows:
        table.add_row(key, str(value))
    console.print(table)
    for f in summary.failures[:20]:
        console.print(f"[yellow]{verb}[/] {escape(f['instance_id'])}: {escape(f['reason'])}", highlight=False)
    if len(summary.failures) > 20:
        console.print(f"... and {len(summary.failures) - 20} more in {out.rstrip('/')}/manifest.json")


def _run_with_progress(label: str, total: int, run):
    """Run a per-instance job ``run(on_progress)`` under a progress bar; a JobError (or an executor or
    storage error, or a ValueError: a bad value, a locked output folder) exits 2 with its message."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from data_manifests import ExecutorError, StorageError
    from pcgen.job import JobError

    columns = [TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[iid]}"), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=_console(), transient=False) as progress:
        task = progress.add_task(label, total=total, iid="")
        try:
            return run(lambda done, _total, iid: progress.update(task, completed=done, iid=iid))
        except (JobError, ExecutorError, StorageError, ValueError) as exc:
            progress.stop()
            _fail(str(exc))


def _start_job(out: str, verbose: bool) -> None:
    """Exit 2 on an ``--out`` that cannot be a job's output folder; log at INFO with ``--verbose``."""
    check_output_folder(out, overwrite_option=True)
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def _run_job(label: str, job, inputs, total: int, config, out: str, *, executor: str, workers: int,
             ray_address: Optional[str], max_rows: int, shard_instances: Optional[int], overwrite: bool, **options):
    """Run the per-instance ``job(inputs, config, out, ...)`` on the ``--executor`` under a progress bar
    (see :func:`_run_with_progress`); ``options`` are the job's own keyword arguments."""
    run_on = _executor(executor, workers, ray_address)
    return _run_with_progress(
        label, total,
        lambda on_progress: job(
            inputs, config, out, executor=run_on, max_rows=max_rows, overwrite=overwrite,
            shard_instances=shard_instances, on_progress=on_progress, **options
        ),
    )


ExecutorOpt = Annotated[str, typer.Option("--executor", help="Where instances are processed: local (this machine) or ray (a Ray cluster).")]
RayAddressOpt = Annotated[Optional[str], typer.Option("--ray-address", help="Address of a running Ray cluster (auto, HOST:6379, ray://HOST:10001); default: start Ray here with --workers CPUs.")]
WorkersOpt = Annotated[int, typer.Option(min=1, help="Worker processes, this one included (--executor ray without --ray-address: CPUs of the Ray runtime started here).")]
OverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="Delete the output folder first.")]
VerboseOpt = Annotated[bool, typer.Option("--verbose", "-v")]
WORKERS = config_default(ExecutorConfig, "workers")
EXECUTOR = config_default(ExecutorConfig, "kind")
RAY_ADDRESS = config_default(ExecutorConfig, "ray_address")
REAL_LENGTH = REAL_LENGTH_M
"""Default ``--real-length`` (of resolve_meshes, from pcgen.mesh_units)."""
UNITS = DEFAULT_UNITS
"""Default ``--units`` (of resolve_meshes, from pcgen.mesh_units)."""
MESHES = "procedural:24"
"""Default ``--meshes`` of ``render`` and ``sdf``."""
ShardInstancesOpt = Annotated[Optional[int], typer.Option("--shard-instances", min=1, help="Each task processes this many consecutive instances and writes their shard itself (workers must reach --out); default: tasks return rows and this process writes the shards.")]
MeshesOpt = Annotated[str, typer.Option("--meshes", help="ShapeNet root/synset folder, mesh folder, mesh file, or procedural:N[:SEED].")]
ForwardOpt = Annotated[Optional[str], typer.Option(help="Source axis pointing to the vehicle front (+x -x +y -y +z -z); ShapeNet: -z.")]
UpOpt = Annotated[Optional[str], typer.Option(help="Source axis pointing up; ShapeNet: +y.")]
RealLengthOpt = Annotated[float, typer.Option(help="Real vehicle length in metres for metres-per-unit (procedural meshes use their own).")]
UnitsOpt = Annotated[Optional[str], typer.Option(help="The mesh files are at real size in this unit (m, metres, cm, mm): metres-per-unit from each mesh's own extent, --real-length ignored.")]
OcclusionOpt = Annotated[str, typer.Option(help="Pose replay: auto (remove the returns hidden by the real occluders pcgen extract wrote beside the poses, when there are any) or off.")]
OCCLUSION = config_default(OcclusionConfig, "mode")
REPLAY_UNUSED = {
    "sweeps": "pose replay renders one sweep per row of the --poses folder",
    "range_min": "pose replay puts the sensor at each row's sensor_origin",
    "range_max": "pose replay puts the sensor at each row's sensor_origin",
    "height_min": "pose replay puts the sensor at each row's sensor_origin",
    "height_max": "pose replay puts the sensor at each row's sensor_origin",
    "real_length": "pose replay scales every mesh to its row's metres_per_unit",
    "units": "pose replay scales every mesh to its row's metres_per_unit",
}
"""``render`` options that do not apply with ``--poses`` (given explicitly: exit 2), and why."""


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the option ``name`` was given on the command line (or its environment variable), not defaulted."""
    source = ctx.get_parameter_source(name)  # a ParameterSource of typer's click (vendored or not): compared by name
    return source is not None and source.name in ("COMMANDLINE", "ENVIRONMENT")


POSES_LIKE_UNUSED = dict.fromkeys(("range_min", "range_max", "height_min", "height_max"),
                                  "the poses are drawn from the folder's sweeps")
"""``render`` options that do not apply with ``--poses-like`` (given explicitly: exit 2), and why."""


def _check_render_options(ctx: typer.Context, replay: bool, poses_like: bool = False) -> None:
    """Exit 2 on an option given explicitly that the kind of render asked for would ignore."""
    if replay and poses_like:
        _fail("--poses-like does not apply with --poses: pose replay puts the sensor at each row's own sensor_origin")
    if poses_like:
        for name, why in POSES_LIKE_UNUSED.items():
            if _given(ctx, name):
                _fail(f"--{name.replace('_', '-')} does not apply with --poses-like: {why}")
    if replay:
        for name, why in REPLAY_UNUSED.items():
            if _given(ctx, name):
                _fail(f"--{name.replace('_', '-')} does not apply with --poses: {why}")
    elif _given(ctx, "occlusion"):
        _fail("--occlusion applies only to pose replay (--poses DIR): a sampled render has no real scene")


@app.command()
def render(
    ctx: typer.Context,
    out: Annotated[str, typer.Option("--out", help="Output folder (or s3://bucket/prefix) for shards and manifest.json.")],
    meshes: MeshesOpt = MESHES,
    lidar: Annotated[str, typer.Option(help="Sensor: waymo, kitti, kitti_fitted, kitti_learned, vdc, or a .toml/.json/.yaml file.")] = "waymo",
    poses: Annotated[Optional[str], typer.Option("--poses", help="Pose replay: a sweep folder (e.g. pcgen extract output); one sweep per row, the sensor at the row's sensor_origin and scale (metres_per_unit), keeping its instance_id, sweep_index, frame_id and track_id. --meshes is then one mesh for every vehicle, or a folder of <instance_id>.ply/.obj; --sweeps, the pose ranges, --real-length and --units do not apply (exit 2 when given).")] = None,
    poses_like: Annotated[Optional[str], typer.Option("--poses-like", help="Draw the poses from a sweep folder's viewpoints (e.g. pcgen extract output of a driving log): each vehicle takes one of its tracks and --sweeps of that track's sensor positions, at the same metric range and height (pcgen/pose_pool.py); the pose ranges do not apply.")] = None,
    sweeps: Annotated[int, typer.Option(min=1, help="Sweeps per vehicle.")] = config_default(PoseConfig, "sweeps"),
    seed: Annotated[int, typer.Option(help="Global seed (per-vehicle randomness depends on seed and instance id only).")] = config_default(RenderConfig, "seed"),
    workers: WorkersOpt = WORKERS,
    executor: ExecutorOpt = EXECUTOR,
    ray_address: RayAddressOpt = RAY_ADDRESS,
    no_noise: Annotated[bool, typer.Option("--no-noise", help="No range noise and no ray drop: exact geometry.")] = not config_default(RenderConfig, "noise"),
    range_min: Annotated[float, typer.Option(help="Closest sensor distance, canonical units.")] = config_default(PoseConfig, "range_min"),
    range_max: Annotated[float, typer.Option(help="Farthest sensor distance, canonical units.")] = config_default(PoseConfig, "range_max"),
    height_min: Annotated[float, typer.Option(help="Lowest sensor height above ground, canonical units.")] = config_default(PoseConfig, "height_min"),
    height_max: Annotated[float, typer.Option(help="Highest sensor height above ground, canonical units.")] = config_default(PoseConfig, "height_max"),
    backend: Annotated[str, typer.Option(help=f"Ray-casting back end: {' or '.join(RENDER_BACKENDS)} (both Embree).")] = config_default(RenderConfig, "backend"),
    no_cull: Annotated[bool, typer.Option("--no-cull", help="Cast the full sweep instead of only the beams that can reach the vehicle.")] = not config_default(RenderConfig, "cull"),
    occlusion: OcclusionOpt = OCCLUSION,
    dataset: Annotated[Optional[str], typer.Option(help="Dataset definition (name or .toml) assigning splits by instance id.")] = None,
    forward: ForwardOpt = None,
    up: UpOpt = None,
    real_length: RealLengthOpt = REAL_LENGTH,
    units: UnitsOpt = UNITS,
    max_rows: Annotated[int, typer.Option(min=1, help="Roll over to a new shard after this many sweeps.")] = config_default(RENDER_JOB, "max_rows"),
    shard_instances: ShardInstancesOpt = config_default(RENDER_JOB, "shard_instances"),
    overwrite: OverwriteOpt = config_default(RENDER_JOB, "overwrite"),
    verbose: VerboseOpt = False,
) -> None:
    """Render LiDAR sweeps of vehicles into Parquet shards (resumes an interrupted run). With --poses DIR:
    replay the sensor positions of DIR's sweeps instead of sampling poses (pose replay, docs/real-data.md).

    Exit code 0: every vehicle rendered; 1: some failed (listed in manifest.json); 2: nothing rendered."""
    _check_render_options(ctx, poses is not None, poses_like is not None)
    _start_job(out, verbose)
    from pcgen.job import render_dataset
    from pcgen.lidar import SensorConfigError, resolve_lidar
    from pcgen.meshes.sources import MeshError, resolve_meshes

    poses_dir = poses
    try:
        sensor = resolve_lidar(lidar)
        poses = PoseConfig(sweeps=sweeps, range_min=range_min, range_max=range_max, height_min=height_min, height_max=height_max)
        items = [] if poses_dir is not None else resolve_meshes(meshes, _axes(forward, up), real_length, units)
    except (SensorConfigError, MeshError, ValueError) as exc:
        _fail(str(exc))
    if backend not in RENDER_BACKENDS:
        _fail(f"--backend {backend!r}: choose {' or '.join(RENDER_BACKENDS)}")
    if poses_dir is not None:
        _render_replay(poses_dir, meshes, sensor, out, seed=seed, no_noise=no_noise, backend=backend, no_cull=no_cull,
                       dataset=dataset, axes=_axes(forward, up), real_length=real_length, units=units, executor=executor,
                       workers=workers, ray_address=ray_address, max_rows=max_rows, shard_instances=shard_instances,
                       overwrite=overwrite, occlusion=occlusion)
        return
    splits = _dataset_splits(dataset, items)
    pool = None
    if poses_like is not None:
        from data_manifests.opener import DatasetError
        from pcgen.pose_pool import PosePoolError, read_pose_pool

        try:
            pool = read_pose_pool(poses_like)
        except (DatasetError, PosePoolError) as exc:
            _fail(f"--poses-like: {exc}")
    config = RenderConfig(lidar=sensor, poses=poses, seed=seed, noise=not no_noise, backend=backend, cull=not no_cull,
                          pose_pool=pool)
    summary = _run_job(
        "render", render_dataset, items, len(items), config, out, executor=executor, workers=workers,
        ray_address=ray_address, max_rows=max_rows, shard_instances=shard_instances, overwrite=overwrite, splits=splits,
    )
    _print_summary("render", out, summary, [
        ("lidar", sensor.name + (" (no noise)" if no_noise else "")),
        *([("poses like", f"{pool.source} ({len(pool.tracks)} tracks, {pool.poses} poses)")] if pool is not None else []),
        ("instances", summary.instances),
        ("resumed from earlier run", summary.resumed_instances),
        ("sweeps", summary.sweeps),
        ("points", summary.points),
        ("failures", len(summary.failures)),
        ("seconds", f"{summary.seconds:.2f}"),
    ])
    exit_job(summary.instances, len(summary.failures), "mesh", out, "manifest.json")


def _render_replay(poses: str, meshes: str, sensor, out: str, *, seed: int, no_noise: bool, backend: str, no_cull: bool,
                   dataset: Optional[str], axes, real_length: float, units: Optional[str], executor: str, workers: int,
                   ray_address: Optional[str], max_rows: int, shard_instances: Optional[int], overwrite: bool,
                   occlusion: str) -> None:
    """``pcgen render --poses DIR``: the pose replay job (pcgen/replay.py), its summary and exit code."""
    from data_manifests.opener import DatasetError
    from pcgen.meshes.sources import MeshError
    from pcgen.occlusion import OcclusionConfig
    from pcgen.replay import ReplayConfig, plan_replay, replay_dataset

    try:
        occluding = OcclusionConfig(mode=occlusion)
        plan = plan_replay(poses, meshes, axes, real_length, units, occluders=occluding.mode != "off")
    except (DatasetError, MeshError, ValueError) as exc:
        _fail(str(exc))  # a DatasetError names the poses folder and the failed check
    splits = _dataset_splits(dataset, plan.items) or plan.splits
    config = ReplayConfig(lidar=sensor, seed=seed, noise=not no_noise, backend=backend, cull=not no_cull, occlusion=occluding)
    summary = _run_job(
        "replay", replay_dataset, plan, len(plan.items), config, out, executor=executor, workers=workers,
        ray_address=ray_address, max_rows=max_rows, shard_instances=shard_instances, overwrite=overwrite, splits=splits,
    )
    _print_summary("render --poses", out, summary, [
        ("poses", f"{plan.poses['location']} ({plan.poses['instances']} vehicles, {plan.poses['sweeps']} sweeps)"),
        ("meshes", meshes),
        ("lidar", sensor.name + (" (no noise)" if no_noise else "")),
        ("occlusion", occluding.resolved(plan.poses["occluders"]).to_dict()["note"]),
        ("instances", summary.instances),
        ("resumed from earlier run", summary.resumed_instances),
        ("sweeps", summary.sweeps),
        ("points", summary.points),
        ("failures", len(summary.failures)),
        ("seconds", f"{summary.seconds:.2f}"),
    ])
    exit_job(summary.instances, len(summary.failures), "vehicle", out, "manifest.json")


@app.command()
def sdf(
    out: Annotated[str, typer.Option("--out", help="Output folder (or s3://bucket/prefix) for SDF shards and manifest.json.")],
    meshes: MeshesOpt = MESHES,
    samples: Annotated[int, typer.Option(min=1, help="SDF samples per mesh (DeepSDF's reference: about 500000).")] = config_default(SdfConfig, "sampling.num_samples"),
    seed: Annotated[int, typer.Option(help="Global seed (per-mesh samples depend on seed and instance id only).")] = config_default(SdfConfig, "seed"),
    workers: WorkersOpt = WORKERS,
    executor: ExecutorOpt = EXECUTOR,
    ray_address: RayAddressOpt = RAY_ADDRESS,
    sign: Annotated[str, typer.Option(help="Sign method: winding (robust, any mesh) or parity (watertight meshes only).")] = config_default(SdfConfig, "sign"),
    distance: Annotated[str, typer.Option(help="Distance back end: igl (exact, float64) or open3d (float32, faster).")] = config_default(SdfConfig, "distance"),
    sign_check: Annotated[Optional[float], typer.Option("--sign-check", help="Check the signs against a voxel flood fill; a mesh whose share of disagreeing samples exceeds this (e.g. 0.01) is a failure. Default: no check.")] = config_default(SdfConfig, "sign_check"),
    dataset: Annotated[Optional[str], typer.Option(help="Dataset definition (name or .toml) assigning splits by instance id.")] = None,
    forward: ForwardOpt = None,
    up: UpOpt = None,
    real_length: RealLengthOpt = REAL_LENGTH,
    units: UnitsOpt = UNITS,
    max_rows: Annotated[int, typer.Option(min=1, help="Roll over to a new shard after this many meshes.")] = config_default(SDF_JOB, "max_rows"),
    shard_instances: ShardInstancesOpt = config_default(SDF_JOB, "shard_instances"),
    overwrite: OverwriteOpt = config_default(SDF_JOB, "overwrite"),
    verbose: VerboseOpt = False,
) -> None:
    """Write DeepSDF training samples (points and signed distances) of normalised meshes (resumes).

    Exit code 0: every mesh sampled; 1: some failed (listed in manifest.json); 2: nothing written."""
    _start_job(out, verbose)
    from pcgen.meshes.sources import MeshError, resolve_meshes
    from pcgen.sdf import SamplingConfig, SignCheckConfig, sdf_dataset

    try:
        check = None if sign_check is None else SignCheckConfig(max_disagreement=sign_check)
        config = SdfConfig(sampling=SamplingConfig(num_samples=samples), sign=sign, distance=distance, seed=seed, sign_check=check)
        items = resolve_meshes(meshes, _axes(forward, up), real_length, units)
    except (MeshError, ValueError) as exc:
        _fail(str(exc))
    splits = _dataset_splits(dataset, items)
    summary = _run_job(
        "sdf", sdf_dataset, items, len(items), config, out, executor=executor, workers=workers,
        ray_address=ray_address, max_rows=max_rows, shard_instances=shard_instances, overwrite=overwrite, splits=splits,
    )
    per_mesh = summary.seconds / max(summary.instances - summary.resumed_instances, 1)
    _print_summary("sdf", out, summary, [
        ("sign / distance", f"{sign} / {distance}"),
        ("instances", summary.instances),
        ("resumed from earlier run", summary.resumed_instances),
        ("samples", summary.samples),
        ("inside fraction", f"{summary.inside_fraction:.3f}"),
        ("failures", len(summary.failures)),
        ("seconds", f"{summary.seconds:.2f} ({per_mesh:.2f} per mesh)"),
    ])
    exit_job(summary.instances, len(summary.failures), "mesh", out, "manifest.json")


@app.command()
def extract(
    root: Annotated[str, typer.Argument(help="Input folder or s3://bucket/prefix (KITTI: ROOT or ROOT/training).")],
    out: Annotated[str, typer.Option("--out", help="Output folder (or s3://bucket/prefix) for shards, manifest.json and ground_truth/.")],
    fmt: Annotated[str, typer.Option("--format", help="kitti-tracking, kitti-object or tracks (the generic format).")] = "kitti-tracking",
    categories: Annotated[str, typer.Option(help="Comma-separated box categories to extract (case-insensitive).")] = ",".join(config_default(ExtractConfig, "categories")),
    min_frames: Annotated[Optional[int], typer.Option(min=1, help=f"Fewest usable frames per track (default {ExtractConfig(TRACK_FORMATS[0]).resolved_min_frames}; kitti-object: {ExtractConfig('kitti-object').resolved_min_frames}).")] = config_default(ExtractConfig, "min_frames"),
    min_points: Annotated[int, typer.Option(min=1, help="Fewest points a frame needs after ground removal.")] = config_default(ExtractConfig, "min_points"),
    margin: Annotated[float, typer.Option(help="Box enlargement on every side before cropping, metres.")] = config_default(ExtractConfig, "margin_m"),
    ground_height: Annotated[float, typer.Option(help="Points lower than the box bottom plus this (metres) are ground.")] = config_default(ExtractConfig, "ground_height_m"),
    split: Annotated[str, typer.Option(help="Split name of every extracted vehicle.")] = DEFAULT_SPLIT,
    lidar: Annotated[Optional[str], typer.Option(help="Sensor name for the lidar column (default: kitti for KITTI, else unknown).")] = config_default(ExtractConfig, "lidar"),
    id_prefix: Annotated[Optional[str], typer.Option(help="Instance id prefix (default: the format name).")] = config_default(ExtractConfig, "id_prefix"),
    bin_columns: Annotated[int, typer.Option(min=3, help="float32 values per point in .bin scans (x y z intensity ...).")] = config_default(ExtractConfig, "bin_columns"),
    workers: WorkersOpt = WORKERS,
    executor: ExecutorOpt = EXECUTOR,
    ray_address: RayAddressOpt = RAY_ADDRESS,
    max_rows: Annotated[int, typer.Option(min=1, help="Roll over to a new shard after this many sweeps.")] = config_default(EXTRACT_JOB, "max_rows"),
    shard_instances: ShardInstancesOpt = config_default(EXTRACT_JOB, "shard_instances"),
    overwrite: OverwriteOpt = config_default(EXTRACT_JOB, "overwrite"),
    verbose: VerboseOpt = False,
) -> None:
    """Extract real sweep sets of labelled vehicles from LiDAR scans into sweep shards (resumes).

    Exit code 0: every track extracted; 1: some skipped (listed in manifest.json); 2: nothing extracted."""
    _start_job(out, verbose)
    from pcgen.extract import LayoutError, extract_dataset, plan_extraction

    try:
        config = ExtractConfig(
            format=fmt, categories=comma_list(categories), margin_m=margin,
            ground_height_m=ground_height, min_frames=min_frames, min_points=min_points, lidar=lidar,
            id_prefix=id_prefix, bin_columns=bin_columns,
        )
        plan = plan_extraction(root, config)
    except (ValueError, LayoutError) as exc:
        _fail(str(exc))
    summary = _run_job(
        "extract", extract_dataset, plan, len(plan.items), config, out, executor=executor, workers=workers,
        ray_address=ray_address, max_rows=max_rows, shard_instances=shard_instances, overwrite=overwrite, split=split,
    )
    _print_summary("extract", out, summary, [
        ("format / root", f"{fmt} / {plan.root}"),
        ("vehicles", summary.instances),
        ("resumed from earlier run", summary.resumed_instances),
        ("sweeps", summary.sweeps),
        ("points", summary.points),
        ("ground points removed", summary.ground_points_removed),
        ("frames dropped", summary.dropped_frames),
        ("skipped (failures)", len(summary.failures)),
        ("seconds", f"{summary.seconds:.2f}"),
    ], verb="skipped")
    exit_job(summary.instances, len(summary.failures), "track", out, "manifest.json")


@app.command()
def validate(
    out: Annotated[str, typer.Argument(help="A folder (or s3://bucket/prefix) written by pcgen render, pcgen extract, pcgen sdf, train-decoder (RUN/latents) or fit-latents.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Validate a sweep, SDF or latents data set: schema, checksums, counts, keys, values, bounds, poses.

    Exit code 0: every check passed; 1: checks failed (the report lists them); 2: a usage error or no such folder."""
    from data_manifests import validate_dataset
    from data_manifests.storage import is_url

    if not is_url(out) and not Path(out).is_dir():
        _fail(f"{out}: no such folder" if not Path(out).exists() else f"{out}: not a folder (give the folder holding manifest.json)")

    report = validate_dataset(out)
    if as_json:
        typer.echo(json.dumps(report.to_dict(), indent=2))
    else:
        typer.echo(report.render_text())
    raise typer.Exit(0 if report.ok else 1)


@app.command()
def lidars() -> None:
    """List the LiDAR presets with their key numbers."""
    from rich.console import Console
    from rich.table import Table

    from pcgen.lidar import list_presets

    table = Table(title="LiDAR presets")
    for col in ("name", "kind", "beams", "inclination (deg)", "columns", "az step (deg)", "max range (m)", "noise (m)", "FPA K", "description"):
        table.add_column(col)
    for p in list_presets():
        table.add_row(
            p.name, p.kind, str(p.beams), f"{max(p.inclinations_deg):+.1f} .. {min(p.inclinations_deg):+.1f}",
            str(p.columns), f"{p.azimuth_step_deg:.3f}", f"{p.max_range_m:g}", f"{p.range_noise_m:g}", str(p.fpa_subrays), p.description,
        )
    Console().print(table)


@app.command()
def preview(
    out: Annotated[Path, typer.Argument(help="A folder written by pcgen render or pcgen extract.")],
    png: Annotated[Path, typer.Option("--png", help="PNG to write.")] = Path("preview.png"),
    instance: Annotated[Optional[str], typer.Option(help="Instance id (default: the first).")] = None,
) -> None:
    """Write a PNG of a vehicle (top and side view): a rendered one's mesh with its sweeps coloured by
    sweep; a real (extracted) one's sweeps coloured by frame over its stacked ground truth, box drawn."""
    from pcgen.preview import preview_dataset

    check_output_file(png, "--png")
    try:
        path = preview_dataset(out, png, instance)
    except (KeyError, FileNotFoundError, ValueError) as exc:
        _fail(str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc))  # str(KeyError) adds quotes
    _console().print(f"wrote {path}")


@meshes_app.command("list")
def meshes_list(
    source: Annotated[str, typer.Argument(help="ShapeNet folder, mesh folder, mesh file or procedural:N[:SEED].")],
    forward: ForwardOpt = None,
    up: UpOpt = None,
) -> None:
    """List the instances a mesh source resolves to."""
    from pcgen.meshes.sources import MeshError, resolve_meshes

    try:
        items = resolve_meshes(source, _axes(forward, up))
    except MeshError as exc:
        _fail(str(exc))
    for it in items:
        typer.echo(f"{it.instance_id}\t{it.source}")


@meshes_app.command("export")
def meshes_export(
    source: Annotated[str, typer.Argument(help="ShapeNet folder, mesh folder, mesh file or procedural:N[:SEED].")],
    out: Annotated[Path, typer.Option("--out", help="Folder for one normalised mesh per instance.")],
    fmt: Annotated[str, typer.Option("--format", help="ply, obj, stl or off.")] = "ply",
    forward: ForwardOpt = None,
    up: UpOpt = None,
    real_length: RealLengthOpt = REAL_LENGTH,
    units: UnitsOpt = UNITS,
) -> None:
    """Write each instance normalised to the canonical frame, named by its instance id.

    Exit code 0: every mesh written; 1: some failed (printed); 2: none written."""
    check_output_folder(out)
    from pcgen.meshes.export import export_meshes
    from pcgen.meshes.sources import MeshError, resolve_meshes

    try:
        items = resolve_meshes(source, _axes(forward, up), real_length, units)
    except MeshError as exc:
        _fail(str(exc))
    written, failures = export_meshes(items, out, fmt)
    _console().print(f"wrote {len(written)} meshes to {out}")
    from rich.markup import escape

    for f in failures:
        _console().print(f"[yellow]failed[/] {escape(f['instance_id'])}: {escape(f['reason'])}", highlight=False)
    exit_job(len(written), len(failures), "mesh", out)


@app.command()
def compare(
    sim: Annotated[str, typer.Argument(help="Simulated sweep folder (e.g. pcgen render --poses REAL output).")],
    real: Annotated[str, typer.Argument(help="Real sweep folder (e.g. pcgen extract output).")],
    out: Annotated[str, typer.Option("--out", help="Folder for sweeps.csv, summary.json, report.md and figures/.")],
    lidar: Annotated[str, typer.Option(help="Sensor whose beam table estimates the rings of rows with ring -1 (real rows): preset or .toml/.json/.yaml file.")] = config_default(CompareConfig, "lidar"),
    alpha: Annotated[float, typer.Option(min=0.0, help="DCD alpha per metre: exp(-alpha d) of the nearest-neighbour distance d in metres (10: exp(-1) at 10 cm).")] = config_default(CompareConfig, "alpha_per_m"),
    no_ring_offset: Annotated[bool, typer.Option("--no-ring-offset", help="Estimate rings from the nominal beam table as it is (no per-sweep elevation offset).")] = not config_default(CompareConfig, "ring_offset"),
    figure_sweeps: Annotated[int, typer.Option(min=0, help="Sweeps drawn sim over real (spread over the real point counts).")] = config_default(CompareConfig, "figure_sweeps"),
    no_figures: Annotated[bool, typer.Option("--no-figures", help="Write no PNG figures.")] = not config_default(CompareConfig, "figures"),
) -> None:
    """Compare simulated and real sweeps over the (instance_id, sweep_index) keys both folders hold: point
    counts, density-aware Chamfer distance, one-sided nearest-neighbour distances (metres), range, elevation,
    incidence and per-ring distributions (docs/real-data.md, Measuring realism).

    Exit code 0: every sweep of both folders compared; 1: some had no counterpart (named in summary.json); 2: no shared sweeps or bad input."""
    check_output_folder(out)
    from data_manifests.opener import DatasetError
    from pcgen.compare import CompareConfig, CompareError, compare_folders

    config = CompareConfig(lidar=lidar, alpha_per_m=alpha, ring_offset=not no_ring_offset, figure_sweeps=figure_sweeps,
                           figures=not no_figures)
    try:
        s = compare_folders(sim, real, out, config)
    except (DatasetError, CompareError) as exc:
        _fail(str(exc))
    def num(v, digits=3):
        return "-" if v is None else f"{v:.{digits}f}"
    _console().print(f"{s['sweeps']} shared sweeps ({s['unmatched']['count']} unmatched): points sim {s['points_sim']}, real "
                  f"{s['points_real']}; median sim/real {num(s['median_count_ratio'], 2)}, median |ln ratio| "
                  f"{num(s['median_abs_log_count_ratio'])}; DCD mean {num(s['dcd_mean'])}; mean NN sim->real "
                  f"{num(s['nn_sim_to_real_m_mean'])} m, real->sim {num(s['nn_real_to_sim_m_mean'])} m", highlight=False)
    _console().print(f"wrote {out.rstrip('/')}/{{sweeps.csv,summary.json,report.md}} and {len(s['figures'])} figures", highlight=False)
    exit_job(s["sweeps"], s["unmatched"]["count"], "sweep", out, "summary.json")


@app.command("fit-sensor")
def fit_sensor(
    real: Annotated[str, typer.Argument(help="Real sweep folder (pcgen extract output) the replayed sweeps should match.")],
    meshes: Annotated[str, typer.Option("--meshes", help="Meshes to replay on: a folder of <instance_id>.ply (pcgen meshes match output) or any mesh source.")],
    out: Annotated[Path, typer.Option("--out", help="Sensor TOML to write (use it as --lidar FILE).")],
    lidar: Annotated[str, typer.Option(help="Starting sensor (preset or file): its beams, range and FPA are kept, its drop and noise are where the search starts.")] = config_default(FitSensorConfig, "lidar"),
    report: Annotated[Optional[Path], typer.Option("--report", help="JSON report (default: --out with suffix .json).")] = None,
    fit_fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help="Share of the vehicles (by sha256 of the instance id) fitted on; the rest are held out.")] = config_default(FitSensorConfig, "fit_fraction"),
    fit_vehicles: Annotated[str, typer.Option("--fit-vehicles", help="Comma-separated instance ids to fit on instead of the hash split (--fit-fraction unused); the rest are held out.")] = "",
    seed: Annotated[int, typer.Option(help="Seed of the replay's phases and noise and drop streams.")] = config_default(FitSensorConfig, "seed"),
    keep_columns: Annotated[bool, typer.Option("--keep-columns", help="Keep the sensor's columns instead of measuring them from the real azimuth step.")] = not config_default(FitSensorConfig, "fit_columns"),
    passes: Annotated[int, typer.Option(min=1, help="Most coordinate-descent passes.")] = config_default(FitSensorConfig, "passes"),
    alpha: Annotated[float, typer.Option(min=0.0, help="DCD alpha per metre (as pcgen compare).")] = config_default(FitSensorConfig, "alpha_per_m"),
    occlusion: Annotated[str, typer.Option(help="auto (remove the replayed returns hidden by REAL's occluders, as pcgen render --poses does) or off.")] = config_default(FitSensorConfig, "occlusion"),
    learned_drop: Annotated[str, typer.Option(help="auto (also fit a learned per-ray drop; write it when it beats the parametric fit on the held-out vehicles), on (write it) or off.")] = config_default(FitSensorConfig, "learned_drop"),
) -> None:
    """Fit the parametric ray drop (the sensor file's drop section) and range noise of a sensor so that pose-replayed sweeps of REAL
    match the real ones (columns measured first), then a learned per-ray drop, on a hash split of the vehicles; writes the
    sensor TOML and a JSON report of before / after on the fit and held-out vehicles (docs/real-data.md).

    Exit code 0: fitted on every vehicle; 1: some vehicles could not be replayed (listed in the report); 2: nothing fitted."""
    check_output_file(out, "--out")
    report_path = report if report is not None else out.with_suffix(".json")
    check_output_file(report_path, "--report")
    from data_manifests.opener import DatasetError
    from pcgen.fit_sensor import FitError, FitSensorConfig
    from pcgen.fit_sensor import fit_sensor as run_fit
    from pcgen.meshes.sources import MeshError

    config = FitSensorConfig(lidar=lidar, fit_fraction=fit_fraction, fit_vehicles=comma_list(fit_vehicles), seed=seed, fit_columns=not keep_columns, passes=passes,
                             alpha_per_m=alpha, occlusion=occlusion, learned_drop=learned_drop)
    try:
        r = run_fit(real, meshes, out, config, report_path,
                    on_progress=lambda n, name, params, obj: _console().print(f"pass {n + 1} {name}: objective {obj:.4f}", highlight=False))
    except (DatasetError, MeshError, FitError) as exc:
        _fail(str(exc))

    def line(group: str, label: str) -> str:
        b, a = r["before"][group], r["after"][group]
        if b is None or a is None:
            return f"{label}: none"
        return (f"{label} ({a['sweeps']} sweeps): median sim/real {b['median_count_ratio']:.2f} -> {a['median_count_ratio']:.2f}, "
                f"median |ln ratio| {b['median_abs_log_count_ratio']:.3f} -> {a['median_abs_log_count_ratio']:.3f}, "
                f"DCD {b['dcd_mean']:.3f} -> {a['dcd_mean']:.3f}")
    f = r["fitted"]
    if f.get("learned") is not None:
        w = f["learned"]
        _console().print(f"fitted: columns {f['columns']}, learned drop (bias {w['bias']:.3g}, "
                      + ", ".join(f"{k} {w[k]:.3g}" for k in w if k != "bias") + f"); noise {f['range_noise_m']:g} m", highlight=False)
    else:
        _console().print(f"fitted: columns {f['columns']}, drop base {f['base_rate']:g}, grazing {f['grazing_rate']:g} from "
                      f"{f['grazing_start_deg']:g} deg, far {f['far_rate']:g}; noise {f['range_noise_m']:g} m", highlight=False)
    learned = r.get("learned_drop") or {}
    if "reason" in learned:
        _console().print(f"learned drop: {learned['reason']}", highlight=False)
    _console().print(line("fit", "fit"), highlight=False)
    _console().print(line("held_out", "held out"), highlight=False)
    _console().print(f"occlusion: {r['occlusion']['note']}", highlight=False)
    _console().print(f"wrote {out} and {report_path}", highlight=False)
    exit_job(len(r["split"]["fit"]) + len(r["split"]["held_out"]) - len(r["failures"]), len(r["failures"]), "vehicle", out, str(report_path))


@meshes_app.command("match")
def meshes_match(
    tracks: Annotated[str, typer.Argument(help="A sweep folder of real vehicles (pcgen extract output: source records with size_m).")],
    meshes: Annotated[str, typer.Option("--meshes", help="Candidate CAD models: any mesh source, e.g. \"$MVDEEPSDF_DATA/cars/apollocar3d?forward=+z&up=-y&units=m\".")],
    out: Annotated[Path, typer.Option("--out", help="Folder for <instance_id>.ply (the chosen model, normalised) and match.json.")],
) -> None:
    """Pick for each real vehicle the model whose proportions best fit its labelled box (smallest sum of
    squared log ratios of length, width and height, the model scaled as pose replay scales it).

    Exit code 0: every vehicle matched; 1: some had no box size (listed in match.json); 2: none matched."""
    check_output_folder(out)
    from data_manifests.opener import DatasetError
    from pcgen.meshes.match import MATCH_FILE, match_meshes
    from pcgen.meshes.sources import MeshError

    try:
        report = match_meshes(tracks, meshes, out)
    except (DatasetError, MeshError, ValueError) as exc:
        _fail(str(exc))
    from rich.markup import escape

    for m in report["matches"]:
        _console().print(f"{escape(m['instance_id'])}: {escape(m['model'])} (score {m['score']:.4f}; box "
                      f"{' x '.join(f'{v:.2f}' for v in m['box_size_m'])} m, model as replayed "
                      f"{' x '.join(f'{v:.2f}' for v in m['replayed_dimensions_m'])} m)", highlight=False)
    for f in report["failures"]:
        _console().print(f"[yellow]failed[/] {escape(f['instance_id'])}: {escape(f['reason'])}", highlight=False)
    _console().print(f"wrote {len(report['matches'])} meshes and {MATCH_FILE} to {out} ({report['candidates']} candidates)")
    exit_job(len(report["matches"]), len(report["failures"]), "vehicle", out, MATCH_FILE)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
