"""Run bookkeeping shared by the trainers: atomic files and per-epoch metrics (CSV + TensorBoard)."""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from data_manifests.atomic import atomic_write_bytes

__all__ = ["atomic_bytes", "atomic_json", "MetricsLog"]

log = logging.getLogger(__name__)


def atomic_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :mod:`data_manifests.atomic`)."""
    atomic_write_bytes(path, data)


def atomic_json(path: str | Path, obj: Any) -> None:
    """:func:`atomic_bytes` of indented JSON (NaN refused)."""
    atomic_bytes(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


class MetricsLog:
    """``metrics.csv`` with one row per epoch, and an optional TensorBoard writer.

    On resume (``start_epoch > 0``) rows after ``start_epoch`` (and a line cut short by an
    interruption) are dropped, so the file matches the checkpoint the run continues from.
    """

    def __init__(
        self, run: str | Path, fields: Sequence[str], start_epoch: int = 0, tensorboard: bool = True,
        file_name: str = "metrics.csv", tb_dir: str = "tensorboard", prefix: str = "train",
    ) -> None:
        run = Path(run)
        self.fields = list(fields)
        self.prefix = prefix
        self.path = run / file_name
        rows: list[dict[str, str]] = []
        if start_epoch > 0 and self.path.is_file():
            with open(self.path, newline="") as f:
                for row in csv.DictReader(f):
                    try:
                        if int(row["epoch"]) <= start_epoch:
                            rows.append(row)
                    except (KeyError, TypeError, ValueError):
                        continue
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.fields, lineterminator="\n")
        w.writeheader()
        w.writerows({k: r.get(k, "") for k in self.fields} for r in rows)
        atomic_bytes(self.path, buf.getvalue().encode())
        self._file = open(self.path, "a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields, lineterminator="\n")
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                log.warning("tensorboard is not installed: metrics go to %s only (pip install tensorboard)", self.path)
            else:
                self._tb = SummaryWriter(log_dir=str(run / tb_dir), purge_step=start_epoch + 1 if start_epoch else None)

    def log(self, row: Mapping[str, Any]) -> None:
        """Append one epoch's row (must hold ``epoch``); numeric fields also go to TensorBoard."""
        self._writer.writerow({k: row.get(k, "") for k in self.fields})
        self._file.flush()
        if self._tb is not None:
            for k, v in row.items():
                if k != "epoch" and isinstance(v, (int, float)):
                    self._tb.add_scalar(f"{self.prefix}/{k}", v, int(row["epoch"]))

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> "MetricsLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
