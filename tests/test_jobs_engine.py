"""The data layer's job engine (data_manifests/jobs.py) on a toy job: no mesh, no torch, no pcgen.

Items are plain dataclasses; one item becomes a few latent rows and a side file. The engine's
guarantees are checked on it directly: the same bytes for any worker count, resume after an
interruption, failures recorded and skipped, a different config refused, a complete folder left
alone, a damaged one redone from its first damaged shard, tasks writing their own shards.
"""

from __future__ import annotations

import hashlib
import multiprocessing
import os
import signal
from dataclasses import dataclass
from pathlib import Path

import pytest

from data_manifests import Manifest, latents_kind
from data_manifests.jobs import (
    FileRecords,
    InstanceError,
    InstanceJob,
    JobError,
    JobOptions,
    JobSummary,
    job_folder,
    run_instance_job,
    summary_total,
)

KIND = latents_kind(2)


@dataclass(frozen=True)
class ToyItem:
    instance_id: str
    source: str


def _toy(item: ToyItem, payload: int, split: str):
    """``payload`` rows of one item, its source record and one side file (``side/<id>.txt``)."""
    if item.instance_id.startswith("bad"):
        raise InstanceError(f"{item.source}: cannot be used")
    if item.instance_id.startswith("a-crash"):  # a helper killed while on it (the kernel's OOM killer, say)
        if multiprocessing.parent_process() is None:
            raise InstanceError("a crash item may only run in a helper process")
        os.kill(os.getpid(), signal.SIGKILL)
    n = int(item.instance_id[-1]) % payload + 1
    rows = [
        {"instance_id": item.instance_id, "sweep_index": i, "kind": "sweep", "latent": [float(i), float(n)],
         "final_loss": 0.5, "iterations": 3, "decoder_id": "toy", "protocol": "none"}
        for i in range(n)
    ]
    data = f"{item.instance_id} {split}\n".encode()
    side = f"side/{item.instance_id}.txt"
    source = {"instance_id": item.instance_id, "source": item.source, "split": split,
              "side": side, "side_sha256": hashlib.sha256(data).hexdigest()}
    return rows, source, {side: data}


class Totals(JobSummary):
    rows = summary_total("rows")


JOB = InstanceJob(kind=KIND, section="toy", config={"rows": 3}, process=_toy, payload=3, created_by="toy 1.0",
                  totals=lambda out, m: {"rows": sum(s.rows for s in m.shards)}, summary=Totals)
ITEMS = [ToyItem(f"car{i}", f"mem://car{i}") for i in (4, 1, 3, 0, 2)] + [ToyItem("bad9", "mem://bad9")]


def _shards(out: Path) -> list[tuple[str, str]]:
    return [(s.path, s.sha256) for s in Manifest.load(out).shards]


def _rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return [r for path, _ in _shards(out) for r in pq.read_table(out / path).to_pylist()]


def test_same_bytes_for_any_worker_count_and_failures_recorded(tmp_path):
    a = run_instance_job(ITEMS, JOB, tmp_path / "a", max_rows=4)
    b = run_instance_job(ITEMS, JOB, tmp_path / "b", JobOptions(workers=2, max_rows=4))
    assert isinstance(a, Totals) and a.rows == 1 + 2 + 3 + 1 + 2 == b.rows
    assert a.done == 5 and a.failed == 1 and a.failures[0]["instance_id"] == "bad9" and a.shards == len(_shards(tmp_path / "a"))
    assert _shards(tmp_path / "a") == _shards(tmp_path / "b") and len(_shards(tmp_path / "a")) > 1
    m = Manifest.load(tmp_path / "a")
    assert m.status == "complete" and m.created_by == "toy 1.0" and m.shard_keys() == ["car0", "car1", "car2", "car3", "car4"]
    assert (tmp_path / "a" / "side" / "car2.txt").read_text() == "car2 all\n"


def test_a_helper_killed_on_an_instance_is_that_instances_failure(tmp_path):
    """The job goes on past a helper that dies: the instance it ran is retried, then recorded as a
    WorkerCrashedError; every other instance is written, the shards as a run without it."""
    run_instance_job(ITEMS, JOB, tmp_path / "ref", max_rows=4)
    crash = ToyItem("a-crash", "mem://a-crash")  # sorts first: the helper's first task
    s = run_instance_job([crash, *ITEMS], JOB, tmp_path / "o", JobOptions(workers=2, max_rows=4))
    assert s.done == 5 and s.failed == 2
    (failure,) = [f for f in s.failures if f["instance_id"] == "a-crash"]
    assert failure["reason"].startswith("WorkerCrashedError: the helper process running this task was killed by SIGKILL")
    assert _shards(tmp_path / "o") == _shards(tmp_path / "ref")


def test_resume_after_an_interruption_gives_the_same_bytes(tmp_path):
    run_instance_job(ITEMS, JOB, tmp_path / "ref", max_rows=2)

    class Killed(Exception):
        pass

    def die(done, total, iid):
        if done == 3:
            raise Killed

    with pytest.raises(Killed):
        run_instance_job(ITEMS, JOB, tmp_path / "cut", max_rows=2, on_progress=die)
    cut = Manifest.load(tmp_path / "cut")
    assert cut.status == "in_progress" and cut.shards
    s = run_instance_job(ITEMS, JOB, tmp_path / "cut", max_rows=2)
    assert s.resumed_instances == len(cut.shard_keys()) > 0
    assert _shards(tmp_path / "cut") == _shards(tmp_path / "ref")


def test_another_config_is_refused_and_a_complete_folder_checked(tmp_path):
    out = tmp_path / "o"
    run_instance_job(ITEMS, JOB, out, max_rows=2)
    ref = _shards(out)
    with pytest.raises(JobError, match="written by a different job"):
        run_instance_job(ITEMS, JOB, out, max_rows=3)
    again = run_instance_job(ITEMS, JOB, out, max_rows=2)
    assert again.already_complete and again.done == 5 and again.rows == 9
    (out / "side" / "car3.txt").write_text("damaged\n")  # the side file of an instance in a later shard
    fixed = run_instance_job(ITEMS, JOB, out, max_rows=2)
    assert not fixed.already_complete and fixed.repaired and "car3.txt" in fixed.repaired[0]
    assert _shards(out) == ref and (out / "side" / "car3.txt").read_text() == "car3 all\n"


def test_tasks_writing_their_own_shards(tmp_path):
    run_instance_job(ITEMS, JOB, tmp_path / "one", max_rows=2)
    for name, workers in [("k1", 1), ("k2", 2)]:
        s = run_instance_job(ITEMS, JOB, tmp_path / name, workers=workers, shard_instances=2)
        assert s.done == 5 and s.failed == 1
    assert _shards(tmp_path / "k1") == _shards(tmp_path / "k2")
    assert [len(s.keys) for s in Manifest.load(tmp_path / "k1").shards] == [1, 2, 2]  # bad9 sorts first and fails
    assert _rows(tmp_path / "k1") == _rows(tmp_path / "one")


def test_job_folder_refuses_stray_shards_and_retries_failures_on_request(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "latents-00000.parquet").write_bytes(b"x")
    with pytest.raises(JobError, match=r"holds shards but no manifest.json \("):
        with job_folder(out, KIND, {"a": 1}, owner="toy", created_by="toy"):
            pass
    with pytest.raises(ValueError, match="holds shards but no manifest.json; use"):
        with job_folder(out, KIND, {"a": 1}, owner="toy", created_by="toy", error=ValueError, list_strays=False):
            pass
    (out / "latents-00000.parquet").unlink()
    with job_folder(out, KIND, {"a": 1}, owner="toy", created_by="toy") as folder:
        folder.manifest.failures.append({"instance_id": "x", "source": "s", "reason": "r"})
        folder.write()
    with job_folder(out, KIND, {"a": 1}, owner="toy", created_by="toy") as folder:
        assert folder.resumed and [f["instance_id"] for f in folder.manifest.failures] == ["x"]
    with job_folder(out, KIND, {"a": 1}, owner="toy", created_by="toy", retry_failures=True) as folder:
        assert folder.resumed and folder.manifest.failures == []


def test_file_records_keep_intact_files_only(tmp_path):
    from data_manifests.storage import open_storage

    store = open_storage(tmp_path)
    records = FileRecords(store, report="r.json", partial="r.partial.json", key="items", verb="making")
    assert records.earlier() == []
    (tmp_path / "a.txt").write_bytes(b"a")
    good = {"input_hash": "h1", "file": "a.txt", "sha256": hashlib.sha256(b"a").hexdigest()}
    gone = {"input_hash": "h2", "file": "b.txt", "sha256": ""}
    records.save_partial("toy", [good, gone])
    assert records.earlier() == [good, gone] and records.intact(good) and not records.intact(gone)
    records.finish({"items": [good]})
    assert not store.is_file("r.partial.json") and records.earlier() == [good]
    (tmp_path / "a.txt").write_bytes(b"changed")
    assert not records.intact(good)
    (tmp_path / "r.json").write_text("{not json")
    assert records.earlier() == []
