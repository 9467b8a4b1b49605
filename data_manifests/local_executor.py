"""The local executor: a job's tasks in this process and in ``workers - 1`` spawned helper processes.

Each helper is a spawned process (embree, open3d and libigl hold threads, so never forked) with a
pipe for tasks and one for outcomes. It runs the tasks it is sent in the order sent, at most
:data:`HELPER_QUEUE` at a time, so this process always knows which task a helper is running: the
oldest one it holds. That is what makes a dead helper (killed for memory, a crash in compiled code)
an error of one task instead of a hang: its task is sent to a helper again (a new one replaces the
dead), up to ``max_retries`` more times, and then comes back as a ``WorkerCrashedError``
:class:`~data_manifests.executor_types.TaskFailure` while the other tasks go on. A task that crashed a
helper is never run in this process, whose death would end the job.

This process runs the next task itself whenever the outcome it must yield next is still at a helper
(from the first task on, while the helpers still import their modules), up to :data:`LOCAL_AHEAD`
tasks past it, which bounds the finished outcomes it holds. Outcomes are yielded in argument order,
so a job's output does not depend on the number of workers.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import multiprocessing.connection
import pickle
import queue
import signal
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .executor_types import ExecutorConfig, Outcome, TaskFailure, guarded_call

__all__ = ["HELPER_QUEUE", "LOCAL_AHEAD", "LocalExecutor"]

log = logging.getLogger(__name__)

HELPER_QUEUE = 2
"""Tasks each helper holds at most (so that it never waits for this process)."""
LOCAL_AHEAD = 64
"""How far past the next outcome to yield this process runs tasks itself."""
_STOP_WAIT_S = 5.0
"""How long a helper may take to finish when the executor closes, before it is terminated."""


def _helper_main(tasks: mp.connection.Connection, outcomes: mp.connection.Connection) -> None:
    """A helper's loop: ``("job", pickled (fn, shared))`` sets the job, ``("task", job, index, pickled
    arg)`` runs one task and sends back ``(job, index, value, failure)``; the end of the task pipe ends it.

    A thread receives the messages as they come, so that this process never blocks on sending a task
    while the helper blocks on sending an outcome. Unpickling happens here, in the main thread, so an
    argument that cannot be loaded is that task's failure.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the calling process, which stops the helpers
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def receive() -> None:
        try:
            while True:
                inbox.put(tasks.recv())
        except (EOFError, OSError):
            inbox.put(None)

    threading.Thread(target=receive, daemon=True).start()
    job: tuple[Callable[[Any, Any], Any], Any] | TaskFailure | None = None
    while (message := inbox.get()) is not None:
        if message[0] == "job":
            try:
                job = pickle.loads(message[1])
            except Exception as exc:  # e.g. the task's module does not import here
                job = TaskFailure.of(exc)
            continue
        _, job_id, index, arg = message
        if isinstance(job, TaskFailure):
            value, failure = None, job
        else:
            try:
                fn, shared = job
                value, failure = guarded_call(fn, shared, pickle.loads(arg))
            except Exception as exc:
                value, failure = None, TaskFailure.of(exc)
        try:
            outcomes.send((job_id, index, value, failure))
        except Exception as exc:  # the value cannot be pickled
            outcomes.send((job_id, index, None, TaskFailure.of(exc)))


def _exit_reason(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (often the kernel's out-of-memory killer)" if -exitcode == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited with code {exitcode}"


class _Helper:
    """One spawned helper process and the (job, index) of the tasks it holds, in the order it runs them."""

    def __init__(self, ctx: Any) -> None:
        task_out, task_in = ctx.Pipe(duplex=False)  # (receiving end, sending end)
        outcome_out, outcome_in = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_helper_main, args=(task_out, outcome_in), daemon=True,
                                   name="executor-helper")
        self.process.start()
        task_out.close()
        outcome_in.close()
        self.tasks = task_in
        self.outcomes = outcome_out
        self.held: deque[tuple[int, int]] = deque()
        self.job: int | None = None  # the job (imap) it was sent last

    def stop(self) -> None:
        self.tasks.close()  # the helper's end of the task pipe: it finishes what it holds and exits
        self.process.join(_STOP_WAIT_S)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(_STOP_WAIT_S)
        self.outcomes.close()

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(_STOP_WAIT_S)
        self.tasks.close()
        self.outcomes.close()


class LocalExecutor:
    """Tasks in this process, or in it and ``workers - 1`` spawned helpers; outcomes in argument order.

    The helpers are spawned by the first ``imap`` with more than one task (no more than it has tasks
    beside the one this process takes; a later, longer ``imap`` adds the rest) and serve every later
    ``imap`` of the executor (several jobs can share them: a spawn imports the task's modules anew,
    seconds on a busy machine); they end with the executor. A task run here must leave the process as
    it found it (the jobs' tasks do: the torch ones set their thread count and restore it).
    """

    def __init__(self, config: ExecutorConfig) -> None:
        self.config = config
        self._helpers: list[_Helper] = []
        self._jobs = 0  # imaps that used the helpers, to send each helper each job once

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: Any) -> None:
        # On an error or an early stop helpers may still run tasks nobody wants: terminate them then.
        for helper in self._helpers:
            if exc[0] is None:
                helper.stop()
            else:
                helper.kill()
        self._helpers = []

    def imap(self, fn: Callable[[Any, Any], Any], args: Iterable[Any], shared: Any = None) -> Iterator[Outcome]:
        """``fn(shared, arg)`` for every arg, yielded in order as :class:`~data_manifests.executor_types.Outcome`."""
        args = list(args) if self.config.workers > 1 else args
        if self.config.workers <= 1 or len(args) <= 1:
            for i, arg in enumerate(args):
                value, failure = guarded_call(fn, shared, arg)
                yield Outcome(i, arg, value, failure)
            return
        yield from _HelpedRun(self, fn, args, shared).outcomes()

    def _spawned(self, tasks: int) -> list[_Helper]:
        """The helpers, spawned as needed: ``workers - 1``, but never more than ``tasks - 1`` (this
        process takes a task too), so a short job does not start processes it cannot use."""
        wanted = min(self.config.workers - 1, tasks - 1)
        if len(self._helpers) < wanted:
            ctx = mp.get_context("spawn")
            self._helpers.extend(_Helper(ctx) for _ in range(wanted - len(self._helpers)))
        return self._helpers


class _HelpedRun:
    """One ``imap`` over helpers: which task is where, the outcomes that came back, the crashes."""

    def __init__(self, executor: LocalExecutor, fn: Callable[[Any, Any], Any], args: list[Any], shared: Any) -> None:
        self.executor = executor
        self.helpers = executor._spawned(len(args))
        executor._jobs += 1
        self.job_id = executor._jobs
        self.job = pickle.dumps((fn, shared), protocol=pickle.HIGHEST_PROTOCOL)  # once, not once per task
        self.fn, self.shared, self.args = fn, shared, args
        self.unsent: deque[int] = deque(range(len(args)))
        self.crashes: dict[int, int] = {}  # index -> times its helper died running it (never run here again)
        self.finished: dict[int, tuple[Any, TaskFailure | None]] = {}

    def outcomes(self) -> Iterator[Outcome]:
        for i, arg in enumerate(self.args):
            while i not in self.finished:
                self._dispatch()
                self._collect(block=False)
                if i in self.finished:
                    break
                local = self._next_local(i)
                if local is not None:
                    self.finished[local] = guarded_call(self.fn, self.shared, self.args[local])
                else:
                    self._collect(block=True)
            yield Outcome(i, arg, *self.finished.pop(i))

    def _next_local(self, i: int) -> int | None:
        """The task this process runs now, or None (wait for a helper instead)."""
        for j in self.unsent:  # in index order; a task that crashed a helper stays with the helpers
            if j > i + LOCAL_AHEAD:
                return None
            if j not in self.crashes:
                self.unsent.remove(j)
                return j
        return None

    def _dispatch(self) -> None:
        for helper in self.helpers:
            while len(helper.held) < HELPER_QUEUE and self.unsent:
                index = self.unsent[0]
                try:
                    if helper.job != self.job_id:
                        helper.tasks.send(("job", self.job))
                        helper.job = self.job_id
                    helper.tasks.send(("task", self.job_id, index, pickle.dumps(self.args[index], protocol=pickle.HIGHEST_PROTOCOL)))
                except (BrokenPipeError, ConnectionResetError):  # it died: _collect sees it and replaces it
                    break
                self.unsent.popleft()
                helper.held.append((self.job_id, index))

    def _collect(self, block: bool) -> None:
        """Take in every outcome the helpers have sent (waiting for one, or a helper's death, if ``block``)."""
        if block:
            waitables = [h.outcomes for h in self.helpers] + [h.process.sentinel for h in self.helpers]
            mp.connection.wait(waitables)
        for k, helper in enumerate(self.helpers):
            # Dead before the outcomes are read, so that every outcome it sent is read: its running
            # task is then the oldest it still holds, never one that had finished.
            dead = helper.process.exitcode is not None
            try:
                while helper.outcomes.poll():
                    job_id, index, value, failure = helper.outcomes.recv()
                    helper.held.popleft()  # the oldest task it held: it runs them in order
                    if job_id == self.job_id:  # else an earlier imap's, whose consumer stopped early
                        self.finished[index] = (value, failure)
            except (EOFError, OSError):
                pass
            if dead:
                self._replace(k, helper)

    def _replace(self, k: int, dead: _Helper) -> None:
        """A helper died: its running task crashed, the tasks it held go back to be sent again."""
        held = [index for job_id, index in dead.held if job_id == self.job_id]
        running_ours = bool(dead.held) and dead.held[0][0] == self.job_id
        reason = _exit_reason(dead.process.exitcode)
        dead.kill()
        self.helpers[k] = _Helper(mp.get_context("spawn"))  # the executor's own list: later imaps use it too
        if running_ours:
            running = held.pop(0)
            attempts = self.crashes.get(running, 0) + 1
            self.crashes[running] = attempts
            total = self.executor.config.max_retries + 1
            if attempts < total:
                log.warning("task %d: its helper process %s; sending it to a new helper (attempt %d of %d)",
                            running, reason, attempts + 1, total)
                held.append(running)
            else:
                message = (f"the helper process running this task {reason}, on each of {attempts} attempt(s); "
                           "if it ran out of memory, use fewer --workers or a machine with more memory")
                self.finished[running] = (None, TaskFailure("WorkerCrashedError", message, attempts, message))
        self.unsent = deque(sorted([*self.unsent, *held]))
