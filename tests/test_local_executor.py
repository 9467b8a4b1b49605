"""The local executor with helpers: this process works beside them; outcomes in order, failures recorded."""

from __future__ import annotations

import os
import time

import pytest

import data_manifests.executor as executor
from data_manifests.executor import ExecutorConfig, open_executor


def _task(factor: int, x: int) -> tuple[int, int]:
    if x == 5:
        raise ValueError("five")
    time.sleep(0.005)
    return x * factor, os.getpid()


@pytest.mark.parametrize("ahead", [64, 2])  # 2: this process soon waits for the helper instead of running ahead
def test_this_process_works_beside_its_helper(monkeypatch, ahead):
    monkeypatch.setattr(executor, "LOCAL_AHEAD", ahead)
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
