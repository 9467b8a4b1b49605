"""Executors: where a job's independent tasks run -- this machine (``local``) or a Ray cluster (``ray``).

A job turns its work into tasks ``fn(shared, arg)`` (one per instance, or per batch of latents)
and consumes their outcomes **in the order of the arguments**, writing shards and the manifest
itself. So the output of a job does not depend on the executor, the number of workers or the
order in which tasks finish: the same seed gives the same bytes with every executor.

- ``local`` (:mod:`data_manifests.local_executor`): in this process (``workers <= 1``), or in this
  process and ``workers - 1`` spawned helpers: the helpers take the next tasks as they finish, and
  this process does the next one itself while the task it must hand on next is still at a helper.
  A task whose helper dies (killed for memory, a crash in compiled code) is sent again, up to
  ``max_retries`` more times, then fails as a ``WorkerCrashedError``; the other tasks go on.
- ``ray``: every task is a Ray task (one CPU each) on the cluster at ``ray_address``, or on one
  already initialised in this process, or else on a Ray runtime started here with ``workers``
  CPUs, on the loopback address (and shut down afterwards). ``shared`` is put into the object store once. At most
  ``window`` tasks are in flight (default twice the cluster's CPUs), which bounds the memory
  held by finished but not yet consumed results. A task that raises, or whose worker dies, is
  retried by Ray (``max_retries``, ``retry_exceptions``); after the last attempt its outcome
  carries a :class:`TaskFailure` and the other tasks go on.

``fn`` must be a module-level function (pickled by reference). A task should *return* the
failures it expects (a mesh that cannot be used: retrying will not help) and *raise* on the
others, which are then retried under Ray and reported as a :class:`TaskFailure` by every executor.

Ray is optional (``pip install 'mvdeepsdf-toolkit[ray]'``); :func:`check_executor` says how to
install it before a job starts.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .executor_types import EXECUTORS, ExecutorConfig, Outcome, TaskFailure, guarded_call
from .local_executor import LocalExecutor

__all__ = [
    "EXECUTORS",
    "RAY_INSTALL",
    "ExecutorError",
    "ExecutorConfig",
    "TaskFailure",
    "Outcome",
    "check_executor",
    "guarded_call",
    "open_executor",
]

log = logging.getLogger(__name__)

RAY_INSTALL = "pip install 'mvdeepsdf-toolkit[ray]' (or: pip install 'ray>=2.40')"
"""How to install the Ray extra (said by every error about a missing Ray)."""


class ExecutorError(RuntimeError):
    """The executor cannot run (Ray is not installed, the cluster cannot be reached)."""


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ExecutorError(f"--executor ray needs Ray, which is not installed here: {RAY_INSTALL}") from None
    return ray


def _reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast when a ``HOST:PORT`` / ``ray://HOST:PORT`` address does not accept connections.

    (Ray itself retries a wrong address for many minutes before it gives up.)
    """
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        return  # "auto" and other forms: Ray resolves them itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ExecutorError(f"cannot reach the Ray cluster at {address}: {exc}") from None


def check_executor(config: ExecutorConfig) -> None:
    """Fail early, before a job writes anything, when ``config`` cannot run here: Ray is missing, or
    the cluster at ``ray_address`` does not answer."""
    if config.kind == "ray":
        _import_ray()
        if config.ray_address is not None:
            _reachable(config.ray_address)


def _ray_call(fn: Callable[[Any, Any], Any], shared: Any, arg: Any) -> Any:
    """The body of every Ray task (exceptions propagate, so Ray retries them)."""
    return fn(shared, arg)


class RayExecutor:
    """Tasks as Ray tasks on a cluster; outcomes in argument order (see the module docstring)."""

    def __init__(self, config: ExecutorConfig) -> None:
        self.config = config
        self.ray = _import_ray()
        self._started = False
        self._pending: deque = deque()

    def __enter__(self) -> RayExecutor:
        ray = self.ray
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if self.config.ray_address is not None:
                _reachable(self.config.ray_address)
                kwargs["address"] = self.config.ray_address
            elif not os.environ.get("RAY_ADDRESS"):  # a runtime of our own, private to this machine
                kwargs.update(num_cpus=self.config.workers, _node_ip_address="127.0.0.1")
            try:
                ray.init(**kwargs)
            except Exception as exc:  # ConnectionError, RuntimeError, ValueError: all mean "cannot start"
                where = self.config.ray_address or os.environ.get("RAY_ADDRESS") or "a local Ray runtime"
                raise ExecutorError(f"cannot start Ray ({where}): {type(exc).__name__}: {exc}") from exc
            self._started = True
            log.info("started Ray: %s", ray.cluster_resources())
        return self

    def __exit__(self, *exc: Any) -> None:
        for ref, _, _ in self._pending:  # the consumer stopped early: do not leave work running
            with contextlib.suppress(Exception):
                self.ray.cancel(ref)
        self._pending.clear()
        if self._started:
            self.ray.shutdown()
            self._started = False

    def _window(self) -> int:
        if self.config.window:
            return self.config.window
        cpus = int(self.ray.cluster_resources().get("CPU", 1))
        return max(2, 2 * cpus)

    def imap(self, fn: Callable[[Any, Any], Any], args: Iterable[Any], shared: Any = None) -> Iterator[Outcome]:
        """``fn(shared, arg)`` for every arg as Ray tasks, yielded in order as :class:`Outcome`."""
        ray = self.ray
        attempts = self.config.max_retries + 1
        remote = ray.remote(num_cpus=1, max_retries=self.config.max_retries, retry_exceptions=True)(_ray_call)
        shared_ref = ray.put(shared)
        window = self._window()
        source = enumerate(args)
        pending = self._pending
        exhausted = False
        while True:
            while not exhausted and len(pending) < window:
                nxt = next(source, None)
                if nxt is None:
                    exhausted = True
                    break
                i, arg = nxt
                pending.append((remote.remote(fn, shared_ref, arg), i, arg))
            if not pending:
                return
            ref, i, arg = pending.popleft()
            try:
                value = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:  # the task raised on every attempt
                cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
                failure = TaskFailure(type(cause).__name__, str(cause), attempts, str(exc))
                log.warning("task %d failed after %d attempt(s): %s", i, attempts, failure.reason)
                yield Outcome(i, arg, None, failure)
                continue
            except ray.exceptions.RayError as exc:  # its worker died (every attempt), the object was lost, ...
                text = str(exc).strip()
                failure = TaskFailure(type(exc).__name__, text.splitlines()[0] if text else "", attempts, text)
                log.warning("task %d failed after %d attempt(s): %s", i, attempts, failure.reason)
                yield Outcome(i, arg, None, failure)
                continue
            yield Outcome(i, arg, value, None)


def open_executor(config: ExecutorConfig | None = None) -> LocalExecutor | RayExecutor:
    """The executor of ``config`` (default: local, in this process), to use as a context manager::

        with open_executor(ExecutorConfig("ray")) as ex:
            for outcome in ex.imap(process_one, items, shared=job_config):
                ...
    """
    config = config or ExecutorConfig()
    if config.kind == "ray":
        return RayExecutor(config)
    return LocalExecutor(config)
