"""The pipeline's training stages under torchrun: ``python -m pipelines run --train-processes N``.

With ``train_processes`` > 1 the ``decoder`` and ``train_mv`` stages do not train in the pipeline's
process: :func:`train_under_torchrun` writes the stage's jobs (inputs, run folder, the full training
config of each; the MV-DeepSDF stage has one per model) to a JSON file and starts, once per stage, ``python -m torch.distributed.run --standalone
--nproc-per-node N -m pipelines.torchrun SPEC``. Every rank runs :func:`main`, which calls
:func:`mvdeepsdf.decoder.train.train_decoder` or :func:`mvdeepsdf.setnet.train.train_mv` for each job
(DistributedDataParallel, gloo on CPU, nccl on CUDA: :mod:`mvdeepsdf.runtime.distributed`); rank 0 writes
the run folders and a small result file the stage reads back. The run folder is the one an
in-process run writes, so stage hashes, resume and the later stages do not change; the weights
equal an in-process run's up to the order of float sums (tests/test_distributed.py).

Jobs that cannot use a second rank (MV-DeepSDF models with one vehicle per batch, the presets' setting:
the other ranks would only idle and wait in every step) train side by side instead
(:func:`train_side_by_side`): ``N`` plain processes running the same :func:`main`, each training its
share of the models alone, with the weights of an in-process run bit for bit.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from data_manifests import write_json_atomic

__all__ = ["train_under_torchrun", "train_side_by_side", "main"]

log = logging.getLogger("pipelines.torchrun")  # not __name__: that is "__main__" under -m

_JOBS = ("decoder", "mv")
_RANK_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "GROUP_RANK", "ROLE_RANK", "MASTER_ADDR", "MASTER_PORT")
"""What torchrun tells its ranks; a side-by-side process must not see it."""


def _check_launch(jobs: list[dict[str, Any]], processes: int, work_dir: Path) -> None:
    """Raise ``ValueError`` for an unknown job kind or a process count below 1; make ``work_dir``."""
    bad = [j.get("job") for j in jobs if j.get("job") not in _JOBS]
    if bad:
        raise ValueError(f"job must be one of {_JOBS}, got {bad[0]!r}")
    if processes < 1:
        raise ValueError(f"processes must be >= 1, got {processes}")
    work_dir.mkdir(parents=True, exist_ok=True)


def train_under_torchrun(
    name: str, jobs: list[dict[str, Any]], processes: int, work_dir: Path, threads: int = 0,
) -> list[dict[str, Any]]:
    """Run training jobs, one after the other, on ``processes`` local ranks; returns rank 0's results.

    Args:
        name: names the job files (``WORK/<name>.json``, ``WORK/<name>.result.json``).
        jobs: each ``{"job": "decoder", "sdf", "run", "config", "resume"}`` or ``{"job": "mv",
            "sweeps", "latents", "targets", "run", "config", "device", "resume"}`` (paths as strings,
            ``config`` the training config's ``to_dict()``).
        processes: ranks to start (>= 1).
        work_dir: where the job and result files go (created).
        threads: torch CPU threads per rank (0: torchrun's default of one per rank).

    Raises:
        RuntimeError: torchrun exited with an error (its output went to this process's stderr).
    """
    _check_launch(jobs, processes, work_dir)
    spec_path = work_dir / f"{name}.json"
    result_path = work_dir / f"{name}.result.json"
    result_path.unlink(missing_ok=True)
    spec = {"jobs": jobs, "threads": threads, "result": str(result_path)}
    write_json_atomic(spec_path, spec, allow_nan=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}",
           "-m", "pipelines.torchrun", str(spec_path)]
    env = dict(os.environ)
    if threads > 0:
        env["OMP_NUM_THREADS"] = str(threads)
    log.info("%s: training on %d processes (torchrun)", name, processes)
    code = subprocess.run(cmd, env=env).returncode
    if code != 0 or not result_path.is_file():
        raise RuntimeError(f"torchrun with {processes} processes failed (exit code {code}); see its output above "
                           f"(job spec: {spec_path})")
    return json.loads(result_path.read_text(encoding="utf-8"))


def train_side_by_side(
    name: str, jobs: list[dict[str, Any]], processes: int, work_dir: Path, threads: int = 0,
) -> list[dict[str, Any]]:
    """Run independent training jobs in ``processes`` single processes at once; returns their results in order.

    For jobs that cannot use more than one rank: process ``p`` trains jobs ``p, p + N, ...`` one after the
    other, without torchrun, on ``threads`` torch threads (0: one, what torchrun gives each rank), so every
    job's run folder is what training it alone in one process writes. ``jobs`` and ``work_dir`` as for
    :func:`train_under_torchrun` (the job files are ``WORK/<name>.<p>.json``).

    Raises:
        RuntimeError: a process exited with an error (after the others finished; their output went to this
            process's stderr).
    """
    _check_launch(jobs, processes, work_dir)
    env = {k: v for k, v in os.environ.items() if k not in _RANK_ENV}  # each process alone, even inside a torchrun
    env["OMP_NUM_THREADS"] = str(threads if threads > 0 else 1)
    shares = [list(range(p, len(jobs), processes)) for p in range(min(processes, len(jobs)))]
    running = []
    try:
        for p, share in enumerate(shares):
            spec_path, result_path = work_dir / f"{name}.{p}.json", work_dir / f"{name}.{p}.result.json"
            result_path.unlink(missing_ok=True)
            write_json_atomic(spec_path, {"jobs": [jobs[i] for i in share], "threads": threads or 1,
                                          "result": str(result_path), "label": f"process {p + 1}/{len(shares)}"},
                              allow_nan=True)
            command = [sys.executable, "-m", "pipelines.torchrun", str(spec_path)]
            running.append((spec_path, result_path, subprocess.Popen(command, env=env)))
        log.info("%s: %d jobs side by side in %d processes", name, len(jobs), len(shares))
        codes = [proc.wait() for _, _, proc in running]
    finally:  # interrupted (Ctrl-C, an error here): no process trains on unwatched
        for _, _, proc in running:
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
    failed = [f"{spec} (exit code {code})" for (spec, result, _), code in zip(running, codes) if code != 0 or not result.is_file()]
    if failed:
        raise RuntimeError(f"{len(failed)} of {len(running)} training processes failed; see their output above (job specs: "
                           f"{', '.join(failed)})")
    results: list[dict[str, Any]] = [{} for _ in jobs]
    for share, (_, result_path, _) in zip(shares, running):
        for i, result in zip(share, json.loads(result_path.read_text(encoding="utf-8"))):
            results[i] = result
    return results


def _train(spec: dict[str, Any]) -> dict[str, Any]:
    """This rank's part of one job; the result every rank computes (rank 0's is written)."""
    if spec["job"] == "decoder":
        from mvdeepsdf.decoder.train import TrainDecoderConfig, train_decoder

        cfg = TrainDecoderConfig.from_dict(spec["config"])

        def on_decoder_epoch(stats) -> None:
            if stats.epoch == stats.epochs or stats.epoch % max(stats.epochs // 10, 1) == 0:
                log.info("decoder: epoch %d/%d, loss %.5f", stats.epoch, stats.epochs, stats.loss)

        result = train_decoder(spec["sdf"], spec["run"], cfg, resume=spec["resume"], on_epoch=on_decoder_epoch)
        return {"decoder_id": result.decoder_id, "final_loss": result.final_loss, "shapes": len(result.instance_ids)}
    from mvdeepsdf.setnet.train import TrainMVConfig, train_mv

    cfg = TrainMVConfig.from_dict(spec["config"])

    def on_mv_epoch(e) -> None:
        if e.epoch == cfg.epochs or e.epoch % max(cfg.epochs // 5, 1) == 0:
            log.info("train %s: epoch %d/%d, train MSE %.4g, val MSE %.4g", Path(spec["run"]).name, e.epoch,
                     cfg.epochs, e.train_loss, e.val_loss)

    history = train_mv(spec["sweeps"], spec["latents"], spec["targets"], spec["run"], cfg, device=spec["device"],
                       resume=spec["resume"], on_epoch=on_mv_epoch)
    return {"train_loss": history[-1].train_loss, "vehicles": history[-1].vehicles} if history else {}


def main(argv: list[str] | None = None) -> int:
    """One rank (started by torchrun), or one process of :func:`train_side_by_side`: ``python -m pipelines.torchrun SPEC``."""
    from mvdeepsdf.runtime import distributed

    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m torch.distributed.run ... -m pipelines.torchrun SPEC.json", file=sys.stderr)
        return 2
    spec = json.loads(Path(args[0]).read_text(encoding="utf-8"))
    rank = int(os.environ.get("RANK", "0"))
    label = spec.get("label", f"rank {rank}")
    logging.basicConfig(level=logging.WARNING, format=f"%(asctime)s {label} %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    logging.getLogger("pipelines").setLevel(logging.INFO if rank == 0 else logging.WARNING)
    if spec.get("threads"):
        import torch

        torch.set_num_threads(int(spec["threads"]))
    try:
        results = [_train(job) for job in spec["jobs"]]
        if distributed.is_main():
            write_json_atomic(Path(spec["result"]), results, indent=None, allow_nan=True)
        # Leave together, and only after a success (a rank that raised must not wait here for the others):
        # a rank tearing gloo down while its peer is still busy can abort at exit ("terminate called
        # without an active exception", seen once in CI in the last step of a finished training).
        distributed.barrier()
    finally:
        distributed.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
