"""Does a more realistic training sensor help on real sweeps? (issue 14, item 5; a study, not a test)

Takes a finished ``apollo`` run with ``--real`` (``python -m pipelines run --preset apollo --out RUN
--real ROOT``) and trains its MV-DeepSDF model again on sweeps of the same cars, poses protocol and
decoder, rendered with another sensor (default ``kitti_fitted``, fitted to KITTI by ``pcgen
fit-sensor``), then reconstructs and scores the run's real vehicles with it exactly as the real
stage does (same chosen sweeps, same per-sweep and stacked latents, same ground truth):

    python scripts/study_training_sensor.py --run out/apollo [--lidar kitti_fitted] [--mv-seed 0] [--out RUN/sensor_study]
        [--poses-like REAL]

With ``--poses-like REAL`` (a sweep folder, e.g. the run's ``real/sweeps_all`` or ``pcgen extract`` output)
the training sweeps take their viewpoints from REAL's tracks (``pcgen render --poses-like``,
:mod:`pcgen.pose_pool`) instead of the paper's protocol, in OUT/<lidar>_poses_like/.

Writes OUT/<lidar>/ (sweeps, latents, mv, reconstruct, evaluate; with ``--mv-seed N`` other than the run's
seed, the model and its scores in OUT/<lidar>/seed<N>/, the sweeps and latents shared) and prints the real
table's rows of the run's MV-DeepSDF and of the new model. The sweeps and latents depend only on the sensor
(render and fitting keep the run's seed), so a second training seed reuses them; with ``--lidar`` the run's
own training sensor they are the run's own (same bytes), read from the run instead of made again.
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
from pcgen.pose_pool import read_pose_pool
from pipelines.context import RunContext, count_logger, eval_config, fitting_protocol, render_config
from pipelines.presets import PipelineConfig
from pipelines.stages import _mv_train_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="a finished apollo run with --real")
    ap.add_argument("--lidar", default="kitti_fitted", help="the training sensor (a preset or a sensor file)")
    ap.add_argument("--out", type=Path, default=None, help="default: RUN/sensor_study")
    ap.add_argument("--mv-seed", type=int, default=None, help="seed of MV-DeepSDF's training (default: the run's)")
    ap.add_argument("--poses-like", default=None, help="draw the training poses from this sweep folder's tracks")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")

    ctx = RunContext(PipelineConfig.from_dict(json.loads((args.run / "pipeline.json").read_text())), args.run)
    label = Path(args.lidar).stem + ("_poses_like" if args.poses_like else "")
    data = (args.out or args.run / "sensor_study") / label
    seed = ctx.config.seed if args.mv_seed is None else args.mv_seed
    out = data if seed == ctx.config.seed else data / f"seed{seed}"
    if args.lidar == ctx.definition.lidar and not args.poses_like:
        sweeps, latents = ctx.path("sweeps", "waymo"), ctx.path("latents", "sweep")
    else:
        sweeps, latents = data / "sweeps", data / "latents"
        train = ctx.items("train")
        config = render_config(ctx.definition, lidar=args.lidar)
        if args.poses_like:
            config = dataclasses.replace(config, pose_pool=read_pose_pool(args.poses_like))
        render_dataset(train, config, sweeps, workers=ctx.config.workers, splits={it.instance_id: "train" for it in train})
        run_fit_job(FitJobConfig(sweeps=sweeps, decoder=ctx.path("decoder"), out=latents,
                                 protocol=fitting_protocol(ctx), batch=ctx.config.fit_batch, seed=ctx.config.seed),
                    on_progress=count_logger("latents"))
    name = f"mvdeepsdf_{label}" + ("" if out is data else f"_seed{seed}")
    train_mv(sweeps, latents, ctx.path("decoder", "latents"), out / "mv",
             dataclasses.replace(_mv_train_config(ctx, "full"), seed=seed), device=ctx.config.device, resume=True)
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
    from data_manifests.opener import DatasetError
    from pcgen.lidar import SensorConfigError
    from pcgen.meshes.sources import MeshError
    from pcgen.pose_pool import PosePoolError

    try:
        main()
    except (DatasetError, MeshError, SensorConfigError, PosePoolError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None  # e.g. MVDEEPSDF_DATA unset: the run's mesh source names it
