"""Every command-line default is the default of the config field (or job parameter) it fills.

``FIELDS`` maps each option, as ``(cli, command, parameter)``, to where its default is stated: a
config dataclass field or a job function's parameter (:func:`~data_manifests.config_defaults.config_default`),
with the conversion the command applies (``--no-noise`` False is ``RenderConfig.noise`` True).
``PRESET_OVERRIDES`` are options whose default None keeps a preset's value; ``CLI_ONLY`` options
fill no config (output folders, verbosity, sources). Every option with a default must be in one of
them, so a new option is classified when it is added, and a default changed on one side only fails
here (pcgen and pipelines take theirs from the configs; mvdeepsdf states literals, since its configs
import torch).
"""

from __future__ import annotations

import operator
import subprocess
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import pytest
import typer
from typer.testing import CliRunner

from data_manifests.config_defaults import comma_list, config_default
from data_manifests.executor import ExecutorConfig
from mvdeepsdf import cli as mv_cli
from mvdeepsdf.evaluation.scoring import EvalConfig, evaluate
from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig
from mvdeepsdf.meshing.job import MeshJobConfig
from mvdeepsdf.evaluation.reconstruction import BASELINES, ReconstructConfig, model_specs
from mvdeepsdf.runtime.runs import resolve_device
from mvdeepsdf.decoder.train import TRAIN_PRESETS, TrainDecoderConfig, train_decoder
from mvdeepsdf.setnet.train import TrainMVConfig, train_mv
from pcgen import cli as pcgen_cli
from pcgen.compare import CompareConfig
from pcgen.fit_sensor import FitSensorConfig
from pcgen.occlusion import OcclusionConfig
from pcgen.extract.config import ExtractConfig
from pcgen.extract.job import extract_dataset
from pcgen.job import render_dataset
from pcgen.meshes.export import export_meshes
from pcgen.meshes.sources import resolve_meshes
from pcgen.poses import PoseConfig
from pcgen.preview import preview_dataset
from pcgen.raycast import BACKENDS, RENDER_BACKENDS, TEST_ONLY_BACKENDS, make_caster
from pcgen.render import RenderConfig
from pcgen.sdf import SdfConfig, sdf_dataset
from pipelines import cli as pipe_cli
from pipelines.demo import run_demo
from pipelines.presets import PipelineConfig

ROOT = Path(__file__).resolve().parents[1]
APPS = {"pcgen": pcgen_cli.app, "mvdeepsdf": mv_cli.app, "pipelines": pipe_cli.app}


def _same(value: Any) -> Any:
    return value


@dataclass(frozen=True)
class Field:
    """Where an option's default is stated, and how the command turns the option into it."""

    owner: Any
    """A config dataclass or a job function."""
    path: str
    """Its field (dots into nested configs) or parameter."""
    to_config: Callable[[Any], Any] = _same
    """The option's value as the command passes it on (e.g. ``not`` for a ``--no-...`` flag)."""
    of_config: Callable[[Any], Any] = _same
    """Applied to the field's default before comparing (for flags that only switch a value off)."""

    def expected(self) -> Any:
        return self.of_config(config_default(self.owner, self.path))

    def __str__(self) -> str:
        return f"{getattr(self.owner, '__qualname__', self.owner)}.{self.path}"


def _tuple(value: Any) -> tuple:
    return tuple(value or ())




def _executor(command: str) -> dict:
    return {(command, "workers"): Field(ExecutorConfig, "workers"), (command, "executor"): Field(ExecutorConfig, "kind"),
            (command, "ray_address"): Field(ExecutorConfig, "ray_address")}


def _job(command: str, job: Callable) -> dict:
    return {(command, name): Field(job, name) for name in ("max_rows", "shard_instances", "overwrite")}


FIELDS: dict[tuple[str, str, str], Field] = {
    ("pcgen", *key): value
    for key, value in {
        ("render", "sweeps"): Field(PoseConfig, "sweeps"),
        ("render", "seed"): Field(RenderConfig, "seed"),
        ("render", "no_noise"): Field(RenderConfig, "noise", operator.not_),
        ("render", "range_min"): Field(PoseConfig, "range_min"),
        ("render", "range_max"): Field(PoseConfig, "range_max"),
        ("render", "height_min"): Field(PoseConfig, "height_min"),
        ("render", "height_max"): Field(PoseConfig, "height_max"),
        ("render", "backend"): Field(RenderConfig, "backend"),
        ("render", "no_cull"): Field(RenderConfig, "cull", operator.not_),
        ("render", "occlusion"): Field(OcclusionConfig, "mode"),
        ("render", "real_length"): Field(resolve_meshes, "real_length_m"),
        ("render", "units"): Field(resolve_meshes, "units"),
        **_executor("render"),
        **_job("render", render_dataset),
        ("sdf", "samples"): Field(SdfConfig, "sampling.num_samples"),
        ("sdf", "seed"): Field(SdfConfig, "seed"),
        ("sdf", "sign"): Field(SdfConfig, "sign"),
        ("sdf", "distance"): Field(SdfConfig, "distance"),
        ("sdf", "sign_check"): Field(SdfConfig, "sign_check"),
        ("sdf", "real_length"): Field(resolve_meshes, "real_length_m"),
        ("sdf", "units"): Field(resolve_meshes, "units"),
        **_executor("sdf"),
        **_job("sdf", sdf_dataset),
        ("extract", "categories"): Field(ExtractConfig, "categories", comma_list),
        ("extract", "min_frames"): Field(ExtractConfig, "min_frames"),
        ("extract", "min_points"): Field(ExtractConfig, "min_points"),
        ("extract", "margin"): Field(ExtractConfig, "margin_m"),
        ("extract", "ground_height"): Field(ExtractConfig, "ground_height_m"),
        ("extract", "lidar"): Field(ExtractConfig, "lidar"),
        ("extract", "id_prefix"): Field(ExtractConfig, "id_prefix"),
        ("extract", "bin_columns"): Field(ExtractConfig, "bin_columns"),
        ("extract", "split"): Field(extract_dataset, "split"),
        **_executor("extract"),
        **_job("extract", extract_dataset),
        ("preview", "instance"): Field(preview_dataset, "instance_id"),
        ("meshes export", "fmt"): Field(export_meshes, "fmt"),
        ("meshes export", "real_length"): Field(resolve_meshes, "real_length_m"),
        ("meshes export", "units"): Field(resolve_meshes, "units"),
        ("compare", "lidar"): Field(CompareConfig, "lidar"),
        ("compare", "alpha"): Field(CompareConfig, "alpha_per_m"),
        ("compare", "no_ring_offset"): Field(CompareConfig, "ring_offset", operator.not_),
        ("compare", "figure_sweeps"): Field(CompareConfig, "figure_sweeps"),
        ("compare", "no_figures"): Field(CompareConfig, "figures", operator.not_),
        ("fit-sensor", "lidar"): Field(FitSensorConfig, "lidar"),
        ("fit-sensor", "fit_fraction"): Field(FitSensorConfig, "fit_fraction"),
        ("fit-sensor", "fit_vehicles"): Field(FitSensorConfig, "fit_vehicles", comma_list),
        ("fit-sensor", "seed"): Field(FitSensorConfig, "seed"),
        ("fit-sensor", "keep_columns"): Field(FitSensorConfig, "fit_columns", operator.not_),
        ("fit-sensor", "passes"): Field(FitSensorConfig, "passes"),
        ("fit-sensor", "alpha"): Field(FitSensorConfig, "alpha_per_m"),
        ("fit-sensor", "occlusion"): Field(FitSensorConfig, "occlusion"),
        ("fit-sensor", "learned_drop"): Field(FitSensorConfig, "learned_drop"),
    }.items()
} | {
    ("mvdeepsdf", *key): value
    for key, value in {
        ("info", "device"): Field(resolve_device, "device"),
        ("mesh", "resolution"): Field(MeshJobConfig, "meshing.resolution"),
        ("mesh", "file_format"): Field(MeshJobConfig, "file_format", str.lower),
        ("mesh", "dense"): Field(MeshJobConfig, "dense"),
        ("mesh", "instance"): Field(MeshJobConfig, "instances", _tuple),
        ("mesh", "kind"): Field(MeshJobConfig, "kinds", _tuple),
        ("mesh", "bound"): Field(MeshJobConfig, "meshing.bound"),
        ("mesh", "coarse_factor"): Field(MeshJobConfig, "meshing.coarse_factor"),
        ("mesh", "device"): Field(MeshJobConfig, "device"),
        ("fit-latents", "protocol"): Field(FitJobConfig, "protocol.name"),
        ("fit-latents", "stacked"): Field(FitJobConfig, "stacked"),
        ("fit-latents", "batch"): Field(FitJobConfig, "batch"),
        ("fit-latents", "device"): Field(FitJobConfig, "device"),
        ("fit-latents", "seed"): Field(FitJobConfig, "seed"),
        ("fit-latents", "init_latents"): Field(FitJobConfig, "init_latents"),
        ("fit-latents", "no_free_space"): Field(FitJobConfig, "samples.free_space_per_point", operator.not_, lambda n: n > 0),
        ("fit-latents", "max_rows"): Field(FitJobConfig, "max_rows"),
        ("fit-latents", "split"): Field(FitJobConfig, "splits", _tuple),
        ("fit-latents", "executor"): Field(FitJobConfig, "executor.kind"),
        ("fit-latents", "ray_address"): Field(FitJobConfig, "executor.ray_address"),
        ("fit-latents", "workers"): Field(FitJobConfig, "executor.workers"),
        ("fit-latents", "overwrite"): Field(FitJobConfig, "overwrite"),
        ("train-decoder", "resume"): Field(train_decoder, "resume"),
        ("train", "epochs"): Field(TrainMVConfig, "epochs"),
        ("train", "lr"): Field(TrainMVConfig, "lr"),
        ("train", "batch_vehicles"): Field(TrainMVConfig, "batch_vehicles"),
        ("train", "variant"): Field(TrainMVConfig, "net.variant"),
        ("train", "feature_size"): Field(TrainMVConfig, "net.feature_size"),
        ("train", "head_init"): Field(TrainMVConfig, "net.head_init"),
        ("train", "points"): Field(TrainMVConfig, "points_per_sweep"),
        ("train", "max_sweeps"): Field(TrainMVConfig, "max_sweeps"),
        ("train", "split"): Field(TrainMVConfig, "train_split", lambda v: v or None),
        ("train", "resume"): Field(train_mv, "resume"),
        ("train", "device"): Field(train_mv, "device"),
        ("train", "seed"): Field(TrainMVConfig, "seed"),
        ("reconstruct", "model"): Field(ReconstructConfig, "models", lambda v: model_specs(v or [])),
        ("reconstruct", "latents"): Field(ReconstructConfig, "latents"),
        ("reconstruct", "stacked_latents"): Field(ReconstructConfig, "stacked_latents"),
        ("reconstruct", "baseline"): Field(ReconstructConfig, "baselines", lambda v: tuple(v or BASELINES)),
        ("reconstruct", "no_baselines"): Field(ReconstructConfig, "baselines", lambda v: () if v else BASELINES),
        ("reconstruct", "resolution"): Field(ReconstructConfig, "resolution"),
        ("reconstruct", "file_format"): Field(ReconstructConfig, "file_format", str.lower),
        ("reconstruct", "split"): Field(ReconstructConfig, "split"),
        ("reconstruct", "instance"): Field(ReconstructConfig, "instances", _tuple),
        ("reconstruct", "max_sweeps"): Field(ReconstructConfig, "max_sweeps"),
        ("reconstruct", "points"): Field(ReconstructConfig, "points_per_sweep"),
        ("reconstruct", "batch"): Field(ReconstructConfig, "batch"),
        ("reconstruct", "device"): Field(ReconstructConfig, "device"),
        ("reconstruct", "seed"): Field(ReconstructConfig, "seed"),
        ("evaluate", "protocol"): Field(EvalConfig, "protocol"),
        ("evaluate", "gt_meshes"): Field(evaluate, "gt_meshes"),
        ("evaluate", "sweeps"): Field(evaluate, "sweeps"),
        ("evaluate", "points"): Field(EvalConfig, "points"),
        ("evaluate", "recall_threshold"): Field(EvalConfig, "recall_threshold"),
        ("evaluate", "recall_distance"): Field(EvalConfig, "recall_squared", operator.not_),
        ("evaluate", "figures"): Field(EvalConfig, "figures"),
        ("evaluate", "instance"): Field(EvalConfig, "instances", _tuple),
        ("evaluate", "seed"): Field(EvalConfig, "seed"),
        ("evaluate", "unit_sphere"): Field(EvalConfig, "unit_sphere"),
    }.items()
} | {
    ("pipelines", "demo", "dataset"): Field(run_demo, "dataset"),
    ("pipelines", "demo", "workers"): Field(run_demo, "workers"),
}

PRESET_OVERRIDES: dict[tuple[str, str, str], tuple[type, str]] = {
    ("mvdeepsdf", "train-decoder", "preset"): (TrainDecoderConfig, ""),  # None: DEFAULT_TRAIN_PRESET (tested below)
    ("mvdeepsdf", "train-decoder", "epochs"): (TrainDecoderConfig, "epochs"),
    ("mvdeepsdf", "train-decoder", "device"): (TrainDecoderConfig, "device"),
    ("mvdeepsdf", "train-decoder", "samples_per_shape"): (TrainDecoderConfig, "samples_per_shape"),
    ("mvdeepsdf", "train-decoder", "batch_shapes"): (TrainDecoderConfig, "shapes_per_batch"),
    ("mvdeepsdf", "train-decoder", "checkpoint_every"): (TrainDecoderConfig, "checkpoint_every"),
    ("mvdeepsdf", "train-decoder", "seed"): (TrainDecoderConfig, "seed"),
    ("mvdeepsdf", "train-decoder", "split"): (TrainDecoderConfig, "splits"),
    ("pipelines", "run", "dataset"): (PipelineConfig, "dataset"),
    ("pipelines", "run", "device"): (PipelineConfig, "device"),
    ("pipelines", "run", "workers"): (PipelineConfig, "workers"),
    ("pipelines", "run", "threads"): (PipelineConfig, "threads"),
    ("pipelines", "run", "real"): (PipelineConfig, "real"),
    ("pipelines", "run", "real_format"): (PipelineConfig, "real_format"),
    ("pipelines", "run", "real_categories"): (PipelineConfig, "real_categories"),
    ("pipelines", "run", "real_sweeps"): (PipelineConfig, "real_sweeps"),
    ("pipelines", "run", "real_sweep_rule"): (PipelineConfig, "real_sweep_rule"),
    ("pipelines", "run", "train_processes"): (PipelineConfig, "train_processes"),
}
"""Options whose default None leaves the preset's (or a resumed run's) value: (config, field)."""

CLI_ONLY: dict[tuple[str, str], set[str]] = {
    ("pcgen", "render"): {"meshes", "lidar", "poses", "poses_like", "dataset", "forward", "up", "verbose"},
    ("pcgen", "sdf"): {"meshes", "dataset", "forward", "up", "verbose"},
    ("pcgen", "extract"): {"fmt", "verbose"},
    ("pcgen", "validate"): {"as_json"},
    ("pcgen", "preview"): {"png"},
    ("pcgen", "fit-sensor"): {"report"},
    ("pcgen", "meshes list"): {"forward", "up"},
    ("pcgen", "meshes export"): {"forward", "up"},
    ("mvdeepsdf", "fit-latents"): {"threads", "verbose"},
    ("mvdeepsdf", "train-decoder"): {"threads", "verbose"},
    ("mvdeepsdf", "reconstruct"): {"threads", "verbose"},
    ("mvdeepsdf", "evaluate"): {"methods", "run", "verbose"},
    ("pipelines", "demo"): {"out"},
    ("pipelines", "run"): {"preset", "until"},
    ("pipelines", "real-study"): {"variants"},
}
"""Options that fill no config field (sources, output files, logging, torch threads, the run's preset name)."""


def _commands() -> dict[tuple[str, str], Any]:
    """Every (cli, command) -> its click command (typer may ship its own click: groups by their ``commands``)."""
    found: dict[tuple[str, str], Any] = {}

    def walk(cli: str, group: Any, prefix: str) -> None:
        for name, cmd in group.commands.items():
            if hasattr(cmd, "commands"):
                walk(cli, cmd, f"{prefix}{name} ")
            else:
                found[(cli, f"{prefix}{name}")] = cmd

    for cli, app in APPS.items():
        walk(cli, typer.main.get_command(app), "")
    return found


COMMANDS = _commands()


def test_every_option_is_classified():
    """An option with a default is in FIELDS, PRESET_OVERRIDES or CLI_ONLY, and every entry names a real option."""
    options = {(cli, cmd, p.name) for (cli, cmd), c in COMMANDS.items() for p in c.params if not p.required}
    only = {(cli, cmd, name) for (cli, cmd), names in CLI_ONLY.items() for name in names}
    listed = set(FIELDS) | set(PRESET_OVERRIDES) | only
    assert not options - listed, f"options with a default but no source (add them to FIELDS or CLI_ONLY): {sorted(options - listed)}"
    assert not listed - options, f"listed but not options of the commands: {sorted(listed - options)}"
    assert not set(FIELDS) & only and not set(PRESET_OVERRIDES) & (set(FIELDS) | only)
    assert len(FIELDS) >= 90, len(FIELDS)


@pytest.mark.parametrize("key", sorted(FIELDS), ids=lambda k: " ".join(k))
def test_option_default_is_the_config_default(key):
    cli, command, name = key
    param = next(p for p in COMMANDS[(cli, command)].params if p.name == name)
    source = FIELDS[key]
    got, want = source.to_config(param.default), source.expected()
    assert got == want, (
        f"{cli} {command} --{name.replace('_', '-')}: default {param.default!r} (as passed on: {got!r}) != {source} default {want!r}; "
        "change both, or take the option's default from the config (data_manifests.config_defaults.config_default)"
    )


@pytest.mark.parametrize("key", sorted(PRESET_OVERRIDES), ids=lambda k: " ".join(k))
def test_preset_overrides_default_to_none(key):
    cli, command, name = key
    param = next(p for p in COMMANDS[(cli, command)].params if p.name == name)
    assert param.default is None, f"{cli} {command} --{name}: default {param.default!r} would override the preset"
    config, field = PRESET_OVERRIDES[key]
    assert not field or field in {f.name for f in fields(config)}, f"{config.__name__} has no field {field!r}"


def test_default_train_preset():
    assert mv_cli.DEFAULT_TRAIN_PRESET in TRAIN_PRESETS
    assert f"default {mv_cli.DEFAULT_TRAIN_PRESET};" in _help("mvdeepsdf", "train-decoder")


def _help(cli: str, command: str) -> str:
    r = CliRunner().invoke(APPS[cli], [*command.split(), "--help"], terminal_width=400, env={"COLUMNS": "400"})
    assert r.exit_code == 0, r.output
    return " ".join(r.output.split())  # rich wraps long help lines


@pytest.mark.parametrize("cli, command", sorted(COMMANDS), ids=lambda v: v)
def test_help(cli, command):
    text = _help(cli, command)
    assert "Usage:" in text and "--help" in text


@pytest.mark.parametrize("cli", sorted(APPS))
def test_top_level_help(cli):
    r = CliRunner().invoke(APPS[cli], ["--help"])
    assert r.exit_code == 0 and "Usage:" in r.output, r.output


def test_help_numbers_match_the_configs():
    """Numbers in help texts that are not option defaults: derived, or checked here."""
    paper = PROTOCOLS["paper"]
    assert f"paper ({paper.iterations} iterations, {paper.samples_per_iteration} samples)" in _help("mvdeepsdf", "fit-latents")
    text = _help("pcgen", "extract")
    assert f"default {ExtractConfig('tracks').resolved_min_frames}; kitti-object: {ExtractConfig('kitti-object').resolved_min_frames}" in text


# -- the render back end: one list, in pcgen.raycast ---------------------------------------------------------
def test_render_backends():
    from pcgen.raycast import casters
    from pcgen.raycast.backends import BACKEND_NAMES

    # The names the command line reads at start-up (pcgen.raycast.backends, no numpy) are the casters' keys.
    assert tuple(BACKENDS) == BACKEND_NAMES and BACKENDS is casters.BACKENDS
    assert (casters.RENDER_BACKENDS, casters.TEST_ONLY_BACKENDS) == (RENDER_BACKENDS, TEST_ONLY_BACKENDS)
    assert RENDER_BACKENDS == tuple(b for b in BACKENDS if b not in TEST_ONLY_BACKENDS)
    assert config_default(RenderConfig, "backend") == config_default(make_caster, "backend") == RENDER_BACKENDS[0] == next(iter(BACKENDS))
    assert set(TEST_ONLY_BACKENDS) <= set(BACKENDS) and "reference" in TEST_ONLY_BACKENDS
    assert f"Ray-casting back end: {' or '.join(RENDER_BACKENDS)}" in _help("pcgen", "render")
    tri, face = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0, 1, 2]]
    assert make_caster(tri, face, "reference").name == "reference"  # the library takes a test-only back end


@pytest.mark.parametrize("backend", [*TEST_ONLY_BACKENDS, "optix"])
def test_render_cli_refuses_other_backends(tmp_path, backend):
    r = CliRunner().invoke(pcgen_cli.app, ["render", "--out", str(tmp_path / "o"), "--meshes", "procedural:1", "--backend", backend])
    assert r.exit_code == 2, r.output
    assert f"error: --backend {backend!r}: choose {' or '.join(RENDER_BACKENDS)}" in r.output
    assert not (tmp_path / "o").exists()


def test_mvdeepsdf_cli_imports_without_torch():
    """Why mvdeepsdf's defaults are literals: its command line loads (and ``info`` explains) without torch."""
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from typer.testing import CliRunner\n"
        "from mvdeepsdf.cli import app\n"
        "r = CliRunner().invoke(app, ['info'])\n"
        "assert r.exit_code == 2 and 'needs torch' in r.output, r.output\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr + out.stdout


def test_config_default():
    assert config_default(PoseConfig, "sweeps") == PoseConfig().sweeps
    assert config_default(SdfConfig, "sampling.num_samples") == SdfConfig().sampling.num_samples  # a default_factory
    assert config_default(PoseConfig(sweeps=3), "sweeps") == 3  # an instance: its value
    assert config_default(render_dataset, "max_rows") == render_dataset.__kwdefaults__["max_rows"]
    with pytest.raises(KeyError, match="no field 'nope'"):
        config_default(PoseConfig, "nope")
    with pytest.raises(KeyError, match="RenderConfig.lidar has no default"):
        config_default(RenderConfig, "lidar")
    with pytest.raises(KeyError, match="no parameter 'items' with a default"):
        config_default(render_dataset, "items")


def test_comma_list():
    assert comma_list("Car, Van,") == ("Car", "Van")
    assert comma_list(" a ,, b ") == ("a", "b")
    assert comma_list("") == () == comma_list(" , ")
