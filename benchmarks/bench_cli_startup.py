"""Start-up cost of the command lines: the wall time of commands that should only load what they use.

Each command runs in a fresh process (``python -m <entry point> ...``, the same imports as the
installed ``pcgen`` / ``mvdeepsdf`` scripts) ``--repeats`` times; the best wall time is printed,
with the best CPU time (user + system) beside it, which a busy machine disturbs less, and
``python -c pass`` (the interpreter alone) for reference. ``pcgen validate`` reads a small sweep
folder rendered once beforehand (``pcgen render --meshes procedural:2 --sweeps 2``, not timed) or
the ``--dataset`` given. ``tests/test_lazy_imports.py`` checks which modules these commands load
(never their time).

Bytecode is cached as an installed package caches it, also where ``PYTHONDONTWRITEBYTECODE`` is
set: in a temporary ``PYTHONPYCACHEPREFIX`` (the checkout gets no ``__pycache__``), filled by one
untimed warm-up run per command. ``--no-bytecode-cache`` keeps the environment's setting (with
``PYTHONDONTWRITEBYTECODE=1`` every run compiles the project's sources again).

Run: ``python benchmarks/bench_cli_startup.py [--repeats 5] [--root CHECKOUT ...] [--dataset DIR]``;
``--root`` times another checkout (e.g. an older commit unpacked with ``git archive``) with this
interpreter; given several times, the checkouts' runs are interleaved (one column each), so a
change in the machine's load falls on all of them alike.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def commands(dataset: str) -> list[tuple[str, list[str]]]:
    """(label, argv after the interpreter) of every timed command, the reference first."""
    return [
        ("python -c pass", ["-c", "pass"]),
        ("pcgen --help", ["-m", "pcgen.cli", "--help"]),
        ("pcgen render --help", ["-m", "pcgen.cli", "render", "--help"]),
        ("pcgen lidars", ["-m", "pcgen.cli", "lidars"]),
        ("pcgen validate DIR", ["-m", "pcgen.cli", "validate", dataset]),
        ("mvdeepsdf --help", ["-m", "mvdeepsdf.cli", "--help"]),
        ("python -m pipelines --help", ["-m", "pipelines", "--help"]),
    ]


def child_env(pycache: str | None) -> dict[str, str]:
    """The commands' environment: a fixed help width; bytecode cached under ``pycache`` unless None."""
    env = {**os.environ, "COLUMNS": "100"}  # the same help layout however the benchmark is run
    if pycache is not None:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = pycache
    return env


def timed_run(argv: list[str], root: Path, env: dict[str, str]) -> tuple[float, float]:
    """(wall, CPU) seconds of one fresh run (output discarded; a failure raises)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run([sys.executable, *argv], cwd=root, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def best_times(argv: list[str], roots: list[Path], repeats: int, env: dict[str, str]) -> list[tuple[float, float]]:
    """Best (wall, CPU) of ``repeats`` fresh runs in each checkout after one warm-up run each, the
    checkouts interleaved."""
    for root in roots:
        timed_run(argv, root, env)
    best = [(float("inf"), float("inf"))] * len(roots)
    for _ in range(repeats):
        for i, root in enumerate(roots):
            wall, cpu = timed_run(argv, root, env)
            best[i] = (min(best[i][0], wall), min(best[i][1], cpu))
    return best


def render_dataset(root: Path, out: Path) -> None:
    subprocess.run([sys.executable, "-m", "pcgen.cli", "render", "--out", str(out), "--meshes", "procedural:2",
                    "--sweeps", "2"], cwd=root, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="fresh runs per command; the best is reported")
    parser.add_argument("--root", type=Path, action="append",
                        help="checkout whose packages are timed (default: this one); repeat to compare checkouts")
    parser.add_argument("--dataset", help="sweep folder for pcgen validate (default: render a small one first)")
    parser.add_argument("--no-bytecode-cache", action="store_true",
                        help="keep the environment's bytecode setting (PYTHONDONTWRITEBYTECODE=1: every run compiles)")
    args = parser.parse_args()
    roots = [r.resolve() for r in args.root or [ROOT]]
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        env = child_env(None if args.no_bytecode_cache else str(Path(tmp) / "pycache"))
        dataset = args.dataset
        if dataset is None:
            dataset = str(Path(tmp) / "sweeps")
            render_dataset(roots[-1], Path(dataset))
        cache = "the environment's bytecode setting" if args.no_bytecode_cache else "bytecode cached"
        print(f"CLI start-up, best of {args.repeats} fresh processes ({cache}): wall s (CPU s); "
              f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
        for i, root in enumerate(roots):
            print(f"  [{i}] {root}")
        print(f"  {'command':<28} " + " ".join(f"{f'[{i}]':>15}" for i in range(len(roots))))
        for label, argv in commands(dataset):
            cells = [f"{wall:6.2f} ({cpu:5.2f})" for wall, cpu in best_times(argv, roots, args.repeats, env)]
            print(f"  {label:<28} " + " ".join(f"{c:>15}" for c in cells), flush=True)


if __name__ == "__main__":
    main()
