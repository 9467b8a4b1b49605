"""``python -m pipelines real-study --out DIR``: how the real table depends on the sweeps the methods read.

Runs the real stage (:mod:`pipelines.real`) again on a finished run with ``--real``, once per
variant, with the same models and the same extracted tracks (DIR/real/sweeps_all, so the same
ground truth): the sweep rule (``spread`` / ``densest``) and the sweeps per vehicle. Each variant
is written under DIR/real_study/<variant>/ as the stage writes DIR/real; the run's own setting is
read from DIR/real, not run again. The table, DIR/real_study/study.csv and study.md, has one row
per variant and method.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import re
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_VARIANTS", "parse_variant", "run_real_study", "study_markdown"]

log = logging.getLogger(__name__)

DEFAULT_VARIANTS = ("spread_3", "spread_6", "densest_6", "spread_12")
"""Variants ``<rule>_<sweeps>`` of the default study (``<rule>_all``: every sweep of the track)."""
STUDY_CSV = "study.csv"
STUDY_MD = "study.md"


def parse_variant(name: str) -> tuple[str, int]:
    """``spread_6`` -> (``spread``, 6); ``densest_all`` -> (``densest``, 0)."""
    from mvdeepsdf.data.subsets import SWEEP_RULES

    m = re.fullmatch(r"([a-z]+)_(\d+|all)", name)
    if not m or m[1] not in SWEEP_RULES or m[2] == "0":
        raise ValueError(f"variant {name!r}: write <rule>_<sweeps> with a rule among {list(SWEEP_RULES)} and sweeps "
                         "a positive number or 'all', e.g. spread_6")
    return m[1], 0 if m[2] == "all" else int(m[2])


def run_real_study(out: Path, variants: tuple[str, ...] = DEFAULT_VARIANTS) -> list[dict[str, Any]]:
    """Run every variant on the finished run in ``out`` and write the study table; returns its rows.

    Raises:
        StageError: ``out`` is no finished run with ``--real``.
        ValueError: a malformed variant name.
    """
    from data_manifests import write_bytes_atomic  # here: the command line reads DEFAULT_VARIANTS at start-up
    from pipelines.context import RunContext, StageError
    from pipelines.presets import PipelineConfig
    from pipelines.real import REAL_CSV, run_real

    parsed = {v: parse_variant(v) for v in variants}
    try:
        config = PipelineConfig.from_dict(json.loads((out / "pipeline.json").read_text()))
    except (OSError, ValueError) as exc:
        raise StageError(f"{out}: not a pipeline run folder ({exc})") from None
    own = out / "real" / REAL_CSV
    if config.real is None or not own.is_file():
        raise StageError(f"{out}: the run has no real table ({own} is missing); run it with --real ROOT first")
    rows: list[dict[str, Any]] = []
    for name, (rule, k) in parsed.items():
        if (rule, k) == (config.real_sweep_rule, config.real_sweeps):
            table = own
            log.info("real study %s: the run's own setting (%s)", name, own)
        else:
            ctx = RunContext(dataclasses.replace(config, real_sweep_rule=rule, real_sweeps=k), out)
            log.info("real study %s: %s rule, %s sweeps per vehicle", name, rule, k or "all")
            run_real(ctx, folder=f"real_study/{name}", all_sweeps=out / "real" / "sweeps_all")
            table = out / "real_study" / name / REAL_CSV
        with open(table, newline="") as f:
            rows += [{"variant": name, **r} for r in csv.DictReader(f)]
    root = out / "real_study"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(root / STUDY_CSV, buf.getvalue().encode("utf-8"))
    write_bytes_atomic(root / STUDY_MD, study_markdown(rows, list(parsed)).encode("utf-8"))
    return rows


def study_markdown(rows: list[dict[str, Any]], variants: list[str]) -> str:
    """ACD x 1e3 mean / recall (%) per method (rows) and variant (columns)."""
    from mvdeepsdf.evaluation.scoring import METHOD_TITLES

    methods = list(dict.fromkeys(r["method"] for r in rows))
    lines = ["### Real vehicles: which sweeps the methods read", "",
             "ACD x 1e3 mean / recall (%) per sweep rule and sweeps per vehicle; the ground truth is all of each "
             "track's sweeps in every column.", "",
             "| method | " + " | ".join(v.replace("_", " ") for v in variants) + " |",
             "| --- |" + " ---: |" * len(variants)]
    for m in methods:
        cells = []
        for v in variants:
            hit = [r for r in rows if r["variant"] == v and r["method"] == m]
            cells.append(f"{float(hit[0]['acd_mean']):.2f} / {float(hit[0]['recall_mean']):.1f}" if hit else "-")
        lines.append(f"| {METHOD_TITLES.get(m, m)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
