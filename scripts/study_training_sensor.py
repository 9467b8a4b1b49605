"""Does a more realistic training sensor help on real sweeps? (issue 14, item 5; a study, not a test)

Takes a finished ``apollo`` run with ``--real`` (``python -m pipelines run --preset apollo --out RUN
--real ROOT``) and trains its MV-DeepSDF model again on sweeps of the same cars, poses protocol and
decoder, rendered with another sensor (default ``kitti_fitted``, fitted to KITTI by ``pcgen
fit-sensor``), then reconstructs and scores the run's real vehicles with it exactly as the real
stage does (same chosen sweeps, same per-sweep and stacked latents, same ground truth):

    python scripts/study_training_sensor.py --run out/apollo [--lidar kitti_fitted] [--out RUN/sensor_study]

Writes OUT/<lidar>/ (sweeps, latents, mv, reconstruct, evaluate) and prints the real table's rows of
the run's MV-DeepSDF and of the new model.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
from pathlib import Path

from mvdeepsdf.evaluation.reconstruction import ModelSpec, ReconstructConfig, read_reconstruction, reconstruct
from mvdeepsdf.evaluation.scoring import evaluate
from mvdeepsdf.fitting import FitJobConfig, run_fit_job
from mvdeepsdf.setnet.train import train_mv
from pcgen.job import render_dataset
from pipelines.context import RunContext, count_logger, eval_config, fitting_protocol, render_config
from pipelines.presets import PipelineConfig
from pipelines.stages import _mv_train_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a finished apollo run with --real")
    ap.add_argument("--lidar", default="kitti_fitted", help="the training sensor (a preset or a sensor file)")
    ap.add_argument("--out", type=Path, default=None, help="default: RUN/sensor_study")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")

    ctx = RunContext(PipelineConfig.from_dict(json.loads((args.run / "pipeline.json").read_text())), args.run)
    out = (args.out or args.run / "sensor_study") / Path(args.lidar).stem
    train = ctx.items("train")
    render_dataset(train, render_config(ctx.definition, lidar=args.lidar), out / "sweeps", workers=ctx.config.workers,
                   splits={it.instance_id: "train" for it in train})
    run_fit_job(FitJobConfig(sweeps=out / "sweeps", decoder=ctx.path("decoder"), out=out / "latents",
                             protocol=fitting_protocol(ctx), batch=ctx.config.fit_batch, seed=ctx.config.seed),
                on_progress=count_logger("latents"))
    name = f"mvdeepsdf_{Path(args.lidar).stem}"
    train_mv(out / "sweeps", out / "latents", ctx.path("decoder", "latents"), out / "mv", _mv_train_config(ctx, "full"),
             device=ctx.config.device, resume=True)
    real = ctx.path("real")
    reconstruct(ReconstructConfig(
        sweeps=real / "sweeps", decoder=ctx.path("decoder"), out=out / "reconstruct", models=(ModelSpec(name, out / "mv"),),
        latents=real / "latents" / "sweep", stacked_latents=real / "latents" / "stacked", baselines=(),
        resolution=ctx.config.mesh_resolution, batch=ctx.config.fit_batch, seed=ctx.config.seed))
    methods = [("mvdeepsdf", real / "reconstruct" / "mvdeepsdf"), *read_reconstruction(out / "reconstruct")]
    config = dataclasses.replace(eval_config(ctx), protocol="wild", recall_squared=False)
    result = evaluate(methods, out / "evaluate", config, sweeps=real / "sweeps_all", input_sweeps=real / "sweeps")
    with open(out / "evaluate" / "results.csv", newline="") as f:
        for row in csv.DictReader(f):
            print(f"{row['method']}: ACD x 1e3 mean {float(row['acd_mean']):.2f}, median {float(row['acd_median']):.2f}, "
                  f"recall {float(row['recall']):.1f} % (n = {row['n']})")
    print(f"compared on {len(result.instances)} vehicles -> {out / 'evaluate'}")


if __name__ == "__main__":
    main()
