"""What the executors share: their config, a task's outcome or failure, and the guarded call of one task.

:mod:`data_manifests.executor` (which re-exports these names and opens executors) and
:mod:`data_manifests.local_executor` both build on it.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["EXECUTORS", "ExecutorConfig", "TaskFailure", "Outcome", "guarded_call"]

EXECUTORS = ("local", "ray")
"""Executor kinds, for ``--executor``."""


@dataclass(frozen=True)
class ExecutorConfig:
    """How a job's tasks run; not part of any job's config hash (the output does not depend on it)."""

    kind: str = "local"
    """``local`` (this machine) or ``ray`` (a Ray cluster)."""
    workers: int = 1
    """local: processes doing the tasks, this one and ``workers - 1`` spawned helpers (1: this process
    alone); ray: CPUs of the Ray runtime started on this
    machine when there is no ``ray_address`` and none is initialised (ignored otherwise)."""
    ray_address: str | None = None
    """Address of a running Ray cluster (``auto``, ``HOST:6379``, ``ray://HOST:10001``); None: start
    one here (Ray's own ``RAY_ADDRESS`` variable is honoured as ``ray.init`` does)."""
    max_retries: int = 2
    """Further attempts of a task whose worker died (local and ray) or that raised (ray only: a local
    task that raises fails at once)."""
    window: int = 0
    """ray: tasks in flight at once; 0: twice the cluster's CPUs."""

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ValueError(f"unknown executor {self.kind!r}; choose one of {', '.join(EXECUTORS)}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.window < 0:
            raise ValueError(f"window must be >= 0, got {self.window}")
        if self.ray_address is not None and self.kind != "ray":
            raise ValueError("a Ray address needs the ray executor (--executor ray)")


@dataclass(frozen=True)
class TaskFailure:
    """A task that raised (after all its attempts)."""

    type: str
    """Class name of the exception, e.g. ``RuntimeError`` (``WorkerCrashedError`` for a dead worker)."""
    message: str
    """``str()`` of the exception."""
    attempts: int = 1
    """How many times the task ran."""
    traceback: str = ""
    """The formatted traceback where one is known."""

    @property
    def reason(self) -> str:
        """``"Type: message"``, the text a manifest records (the same for every executor)."""
        return f"{self.type}: {self.message}"

    @classmethod
    def of(cls, exc: BaseException, attempts: int = 1) -> TaskFailure:
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        return cls(type(exc).__name__, str(exc), attempts, tb)


@dataclass(frozen=True)
class Outcome:
    """What became of one task: its argument and either its value or its failure."""

    index: int
    """Position of the argument in the input."""
    arg: Any
    """The argument itself."""
    value: Any = None
    """What ``fn`` returned (None when it failed)."""
    failure: TaskFailure | None = None
    """Why it failed, or None."""

    @property
    def ok(self) -> bool:
        return self.failure is None


def guarded_call(fn: Callable[[Any, Any], Any], shared: Any, arg: Any) -> tuple[Any, TaskFailure | None]:
    """Run one task, turning an exception into a :class:`TaskFailure` (picklable, unlike some exceptions)."""
    try:
        return fn(shared, arg), None
    except Exception as exc:  # a batch job records every failure and goes on
        return None, TaskFailure.of(exc)
