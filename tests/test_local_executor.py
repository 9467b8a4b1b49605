"""The local executor with helpers: this process works beside them; outcomes in order, failures recorded,
a helper that dies costs its task (after retries), not the job."""

from __future__ import annotations

import faulthandler
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import pytest

import data_manifests.local_executor as local_executor
from data_manifests.executor import ExecutorConfig, open_executor


@pytest.fixture(autouse=True)
def _no_hang():
    """A regression here would hang, not fail: end the run with every thread's stack instead."""
    faulthandler.dump_traceback_later(120, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def _task(factor: int, x: int) -> tuple[int, int]:
    if x == 5:
        raise ValueError("five")
    time.sleep(0.005)
    return x * factor, os.getpid()


def _in_helper() -> bool:
    return mp.parent_process() is not None


def _dies_at(shared: tuple[set[int], str], x: int) -> tuple[int, int]:
    """Kills its helper on the args in ``shared[0]``: always, or (with a marker folder) on the first try only."""
    doomed, marker = shared
    time.sleep(0.01)
    if x in doomed and _in_helper():
        first = not marker or not (Path(marker) / str(x)).exists()
        if marker:
            (Path(marker) / str(x)).touch()
        if first:
            os.kill(os.getpid(), signal.SIGKILL)
    return x, os.getpid()


@pytest.mark.parametrize("ahead", [64, 2])  # 2: this process soon waits for the helper instead of running ahead
def test_this_process_works_beside_its_helper(monkeypatch, ahead):
    monkeypatch.setattr(local_executor, "LOCAL_AHEAD", ahead)
    with open_executor(ExecutorConfig(workers=2)) as pool:
        outcomes = list(pool.imap(_task, range(30), shared=3))
        again = list(pool.imap(_task, range(4), shared=1))  # the same helper serves a second imap
    assert [o.index for o in outcomes] == list(range(30)) and [o.arg for o in outcomes] == list(range(30))
    assert [o.value[0] for o in outcomes if o.ok] == [3 * x for x in range(30) if x != 5]
    (failed,) = [o for o in outcomes if not o.ok]
    assert failed.arg == 5 and failed.failure.reason == "ValueError: five" and "Traceback" in failed.failure.traceback
    pids = {o.value[1] for o in outcomes if o.ok}
    assert os.getpid() in pids and len(pids) == 2  # tasks 0 and 1 wait at the helper while this process goes on
    assert [o.value[0] for o in again] == [0, 1, 2, 3]


def test_one_worker_or_one_task_runs_here():
    for config, args in ((ExecutorConfig(workers=1), range(3)), (ExecutorConfig(workers=3), [7])):
        with open_executor(config) as pool:
            assert {o.value[1] for o in pool.imap(_task, args, shared=1)} == {os.getpid()}


@pytest.mark.parametrize("ahead", [64, 2])
def test_a_helper_that_dies_fails_its_task_after_the_retries(monkeypatch, caplog, ahead):
    """Tasks 0 and 7 kill every helper that runs them (this process never runs a task that crashed a
    helper): both fail after 1 + max_retries attempts, naming the signal; the rest come back in order."""
    monkeypatch.setattr(local_executor, "LOCAL_AHEAD", ahead)
    caplog.set_level("WARNING", logger="data_manifests.local_executor")
    with open_executor(ExecutorConfig(workers=2, max_retries=1)) as pool:
        outcomes = list(pool.imap(_dies_at, range(12), shared=({0, 7}, "")))
        after = list(pool.imap(_task, range(6), shared=2))  # the replacement helper works on
    assert [o.index for o in outcomes] == list(range(12))
    failed = {o.arg: o.failure for o in outcomes if not o.ok}
    assert set(failed) <= {0, 7} and 0 in failed  # 0 is at the helper from the start; 7 may have run here
    for failure in failed.values():
        assert failure.type == "WorkerCrashedError" and failure.attempts == 2
        assert "SIGKILL" in failure.message and "fewer --workers" in failure.message
    assert "task 0: its helper process was killed by SIGKILL" in caplog.text and "(attempt 2 of 2)" in caplog.text
    assert [o.value[0] for o in outcomes if o.ok] == [x for x in range(12) if x not in failed]
    assert [o.value[0] for o in after if o.ok] == [0, 2, 4, 6, 8] and len({o.value[1] for o in after if o.ok}) == 2


def test_a_task_whose_helper_died_once_succeeds_on_the_retry(tmp_path):
    with open_executor(ExecutorConfig(workers=3)) as pool:
        outcomes = list(pool.imap(_dies_at, range(10), shared=({0, 1, 2, 3}, str(tmp_path))))
    assert all(o.ok for o in outcomes) and [o.value[0] for o in outcomes] == list(range(10))
    killed = {int(p.name) for p in tmp_path.iterdir()}
    assert 0 in killed and killed <= {0, 1, 2, 3}
    assert all(o.value[1] != os.getpid() for o in outcomes if o.arg in killed)  # retried at a helper, not here


def test_an_unpicklable_value_is_that_tasks_failure():
    with open_executor(ExecutorConfig(workers=2)) as pool:
        outcomes = list(pool.imap(_lambda_at_zero, range(3), shared=None))
    assert [o.ok for o in outcomes] == [False, True, True]
    assert "pickle" in outcomes[0].failure.reason.lower()


def _lambda_at_zero(_: None, x: int):
    return (lambda: x) if x == 0 and _in_helper() else x


def test_a_second_imap_after_one_stopped_early():
    """Outcomes of tasks an abandoned imap left at the helper are dropped, not taken for the next imap's."""
    with open_executor(ExecutorConfig(workers=2)) as pool:
        first = pool.imap(_task, range(10), shared=100)
        assert next(first).value[0] == 0
        first.close()
        outcomes = list(pool.imap(_task, range(8), shared=1))
    assert [o.value[0] for o in outcomes if o.ok] == [0, 1, 2, 3, 4, 6, 7] and not outcomes[5].ok


def test_no_more_helpers_than_a_job_can_use():
    with open_executor(ExecutorConfig(workers=6)) as pool:
        assert [o.value[0] for o in pool.imap(_task, range(3), shared=1)] == [0, 1, 2]
        assert len(pool._helpers) == 2  # 3 tasks: this process and two helpers
        assert [o.value[0] for o in pool.imap(_task, range(7), shared=1) if o.ok] == [0, 1, 2, 3, 4, 6]
        assert len(pool._helpers) == 5
