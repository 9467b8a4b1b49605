"""Lazy imports: a command loads only what it uses (issue 15).

Each command runs in a fresh interpreter, through its entry point (``pcgen.cli:main`` and
``mvdeepsdf.cli:main`` as the installed scripts call them, ``python -m pipelines``); a small wrapper
records ``sys.modules`` when the command has finished. The checks are on the modules loaded, never
on time (``benchmarks/bench_cli_startup.py`` prints the wall times). ``test_layering.py`` checks
the other side for pcgen: that it works with torch unavailable.

``pcgen --help`` and every pcgen command's ``--help`` load no array library (numpy, pyarrow, scipy,
pandas): the option defaults come from config modules without them (``pcgen/cli.py``); ``pcgen
lidars`` loads numpy (the sensor presets) and nothing heavier; ``pcgen validate`` loads the data
layer (pyarrow) and none of pcgen's render or extract machinery.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# argv[1]: "module:function" (an entry point) or "module" (run as ``python -m module``); argv[2]: the
# JSON file written at the end; the rest: the command's arguments.
_WRAPPER = r"""
import importlib, json, runpy, sys
target, record, *args = sys.argv[1:]
module, _, function = target.partition(":")
sys.argv = [module, *args]
try:
    if function:
        getattr(importlib.import_module(module), function)()
    else:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    code = 0
except SystemExit as exc:
    code = 0 if exc.code is None else exc.code
with open(record, "w") as f:
    json.dump({"code": code, "modules": sorted(sys.modules)}, f)
"""

PCGEN, MVDEEPSDF, PIPELINES = "pcgen.cli:main", "mvdeepsdf.cli:main", "pipelines"

HEAVY = ("torch", "open3d", "trimesh", "matplotlib", "scipy", "manifold3d", "embreex", "igl", "dash", "plotly")
"""Never loaded by a command that only prints help, lists presets or validates a folder."""
ARRAYS = ("numpy", "pyarrow", "scipy", "pandas")
"""Never loaded by a pcgen or mvdeepsdf command's ``--help``."""


def commands(app) -> list[list[str]]:
    """Every command and command group of the typer ``app`` as its arguments, the top level (``[]``) first."""
    import typer

    found: list[list[str]] = [[]]

    def walk(group, prefix: list[str]) -> None:
        for name, command in sorted(group.commands.items()):
            found.append([*prefix, name])
            if hasattr(command, "commands"):  # a group (typer may ship its own click: recognised by its commands)
                walk(command, [*prefix, name])

    walk(typer.main.get_command(app), [])
    return found


def _apps():
    from mvdeepsdf.cli import app as mvdeepsdf_app
    from pcgen.cli import app as pcgen_app
    from pipelines.cli import app as pipelines_app

    return {PCGEN: pcgen_app, MVDEEPSDF: mvdeepsdf_app, PIPELINES: pipelines_app}


COMMANDS = {target: commands(app) for target, app in _apps().items()}
"""Every command of each command line (collected from the apps, so a new command is checked when it is added)."""


def _name(target: str, command: list[str]) -> str:
    return " ".join([target.partition(".")[0], *command])


def loaded(tmp_path: Path, target: str, *args: str) -> set[str]:
    """The modules in ``sys.modules`` after ``target`` ran with ``args`` in a fresh interpreter (which exited 0)."""
    record = tmp_path / "modules.json"
    out = subprocess.run([sys.executable, "-c", _WRAPPER, target, str(record), *args], capture_output=True,
                         text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    result = json.loads(record.read_text())
    assert result["code"] == 0, f"{target} {' '.join(args)} exited {result['code']}:\n{out.stdout}\n{out.stderr}"
    assert out.stdout.strip(), "the command printed nothing"
    return set(result["modules"])


def heavy_in(modules: set[str], names=HEAVY) -> list[str]:
    """The packages of ``names`` that ``modules`` holds (a package counts with any of its submodules)."""
    return sorted({m.split(".")[0] for m in modules} & set(names))


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> Path:
    """A small sweep folder written by ``pcgen render`` (one procedural vehicle, one sweep)."""
    out = tmp_path_factory.mktemp("lazy") / "sweeps"
    run = subprocess.run([sys.executable, "-m", "pcgen.cli", "render", "--out", str(out), "--meshes", "procedural:1",
                          "--sweeps", "1"], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    return out


@pytest.mark.parametrize("args", [["--help"], ["lidars"]], ids=" ".join)
def test_pcgen_help_and_lidars_load_no_heavy_module(tmp_path, args):
    modules = loaded(tmp_path, PCGEN, *args)
    assert not heavy_in(modules), f"pcgen {' '.join(args)} loads {heavy_in(modules)}"
    # The data layer's Parquet and compute modules load with the first shard read or written, not at start-up.
    early = sorted({"pyarrow.parquet", "pyarrow.compute"} & modules)
    assert not early, f"pcgen {' '.join(args)} loads {early}"


@pytest.mark.parametrize("command", COMMANDS[PCGEN], ids=lambda c: _name(PCGEN, c))
def test_pcgen_help_loads_no_array_library(tmp_path, command):
    """``pcgen --help``, ``pcgen render --help`` and every other command's: no numpy, pyarrow, scipy or pandas
    (nor anything of HEAVY), no progress bars."""
    modules = loaded(tmp_path, PCGEN, *command, "--help")
    assert not heavy_in(modules, (*HEAVY, *ARRAYS)), f"{_name(PCGEN, command)} --help loads {heavy_in(modules, (*HEAVY, *ARRAYS))}"
    assert "rich.progress" not in modules


def test_pcgen_lidars_loads_numpy_only(tmp_path):
    """``pcgen lidars`` reads the shipped sensor presets (numpy arrays): numpy, but no pyarrow, scipy or pandas."""
    modules = loaded(tmp_path, PCGEN, "lidars")
    assert "pcgen.lidar" in modules  # it did list the presets
    assert not heavy_in(modules, (*HEAVY, "pyarrow", "pandas")), heavy_in(modules, (*HEAVY, "pyarrow", "pandas"))
    assert "rich.progress" not in modules


def test_pcgen_validate_loads_no_heavy_module(tmp_path, sweeps):
    modules = loaded(tmp_path, PCGEN, "validate", str(sweeps))
    assert not heavy_in(modules, (*HEAVY, "pandas", "scipy")), f"pcgen validate loads {heavy_in(modules, (*HEAVY, 'pandas', 'scipy'))}"
    assert "data_manifests.validate" in modules  # it did validate


def test_pcgen_validate_loads_no_render_or_extract_machinery(tmp_path, sweeps):
    """``pcgen validate`` needs the data layer only: the pcgen modules it loads are those ``pcgen --help``
    loads (the command line and its config modules), and no progress bars."""
    help_modules = loaded(tmp_path, PCGEN, "--help")
    modules = loaded(tmp_path, PCGEN, "validate", str(sweeps))
    pcgen = {m for m in modules if m.split(".")[0] == "pcgen"}
    assert pcgen <= help_modules, f"pcgen validate loads {sorted(pcgen - help_modules)}"
    assert "rich.progress" not in modules


def test_pcgen_render_of_ply_files_loads_only_the_renderer(tmp_path):
    """``pcgen render`` of exported PLY meshes: open3d's compiled core, no trimesh, pandas, scipy or open3d's
    visualisation stack (dash, plotly)."""
    from pcgen.meshes import resolve_meshes
    from pcgen.meshes.export import export_meshes

    written, failures = export_meshes(resolve_meshes("procedural:2"), tmp_path / "meshes")
    assert len(written) == 2 and not failures
    record = tmp_path / "modules.json"
    out = subprocess.run([sys.executable, "-c", _WRAPPER, PCGEN, str(record), "render", "--meshes", str(tmp_path / "meshes"),
                          "--out", str(tmp_path / "out"), "--sweeps", "1"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and json.loads(record.read_text())["code"] == 0, out.stderr
    assert "instances" in out.stderr  # the summary table (rich, on stderr)
    modules = set(json.loads(record.read_text())["modules"])
    assert heavy_in(modules) == ["open3d"], heavy_in(modules)
    assert not heavy_in(modules, ("pandas", "pyarrow.compute")) and "pyarrow.compute" not in modules
    assert "open3d.pybind" in modules and "open3d.visualization" not in modules and "open3d.ml" not in modules


def test_mvdeepsdf_help_loads_no_array_library(tmp_path):
    """``mvdeepsdf --help`` needs typer and the exit-code rule only: no torch, and not even numpy or pyarrow."""
    modules = loaded(tmp_path, MVDEEPSDF, "--help")
    assert not heavy_in(modules, (*HEAVY, "numpy", "pyarrow")), heavy_in(modules, (*HEAVY, "numpy", "pyarrow"))


@pytest.mark.parametrize("command", COMMANDS[MVDEEPSDF][1:], ids=lambda c: _name(MVDEEPSDF, c))
def test_mvdeepsdf_command_help_loads_no_torch_or_array_library(tmp_path, command):
    modules = loaded(tmp_path, MVDEEPSDF, *command, "--help")
    assert not heavy_in(modules, (*HEAVY, *ARRAYS)), f"{_name(MVDEEPSDF, command)} --help loads {heavy_in(modules, (*HEAVY, *ARRAYS))}"


def test_pipelines_help_loads_no_renderer_or_plotting(tmp_path):
    modules = loaded(tmp_path, PIPELINES, "--help")
    assert not heavy_in(modules, tuple(h for h in HEAVY if h != "torch")), heavy_in(modules)


def test_pipelines_help_loads_no_torch_or_array_library(tmp_path):
    modules = loaded(tmp_path, PIPELINES, "--help")
    assert not heavy_in(modules, ("torch", *ARRAYS)), heavy_in(modules, ("torch", *ARRAYS))


@pytest.mark.parametrize("command", COMMANDS[PIPELINES][1:], ids=lambda c: _name(PIPELINES, c))
def test_pipelines_command_help_loads_no_torch_or_renderer(tmp_path, command):
    modules = loaded(tmp_path, PIPELINES, *command, "--help")
    assert not heavy_in(modules), f"{_name(PIPELINES, command)} --help loads {heavy_in(modules)}"


def test_lazy_package_namespaces_resolve_every_name():
    """data_manifests, pipelines and pcgen's extract, sdf and raycast packages re-export their names on first
    use (PEP 562): each listed name resolves, and ``import *`` still gives all of them."""
    import data_manifests
    import pcgen.extract
    import pcgen.raycast
    import pcgen.sdf
    import pipelines

    for package in (data_manifests, pipelines, pcgen.extract, pcgen.sdf, pcgen.raycast):
        names = package.__all__
        assert names and all(getattr(package, n) is not None for n in names), package.__name__
        namespace: dict = {}
        exec(f"from {package.__name__} import *", namespace)
        assert set(names) <= set(namespace), package.__name__
        assert set(names) <= set(dir(package)), package.__name__
    assert data_manifests.storage.__name__ == "data_manifests.storage"  # a submodule, as before
    with pytest.raises(AttributeError):
        data_manifests.no_such_name
