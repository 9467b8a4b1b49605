"""Defaults read from where they are stated: a config dataclass's field or a function's parameter.

The command lines take their option defaults from here, so every default is stated once, in the
config (``tests/test_cli_defaults.py`` compares every option with its field)::

    sweeps: int = config_default(PoseConfig, "sweeps")
    samples: int = config_default(SdfConfig, "sampling.num_samples")  # a nested config's field
    max_rows: int = config_default(sdf_dataset, "max_rows")           # a keyword default of a job
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

__all__ = ["comma_list", "config_default"]


def config_default(owner: Any, path: str) -> Any:
    """The default of ``path`` in ``owner``; raises ``KeyError`` naming what is missing.

    ``owner`` is a dataclass (the field's ``default``, or a fresh value of its ``default_factory``),
    a dataclass instance (its value), or a function (the parameter's default). ``path`` may name a
    field of a nested config after dots (``"sampling.num_samples"``, ``"executor.kind"``).
    """
    head, _, rest = path.partition(".")
    value = _default(owner, head)
    for name in rest.split(".") if rest else ():
        value = getattr(value, name)
    return value


def _default(owner: Any, name: str) -> Any:
    if dataclasses.is_dataclass(owner):
        if not isinstance(owner, type):
            return getattr(owner, name)
        fields = {f.name: f for f in dataclasses.fields(owner)}
        if name not in fields:
            raise KeyError(f"{owner.__name__} has no field {name!r}")
        f = fields[name]
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        raise KeyError(f"{owner.__name__}.{name} has no default")
    if callable(owner):
        params = inspect.signature(owner).parameters
        if name not in params or params[name].default is inspect.Parameter.empty:
            raise KeyError(f"{getattr(owner, '__qualname__', owner)}() has no parameter {name!r} with a default")
        return params[name].default
    raise TypeError(f"config_default: {owner!r} is neither a dataclass nor a function")


def comma_list(value: str) -> tuple[str, ...]:
    """A comma-separated option value as the tuple a config holds: items stripped, empty ones left out
    (``"Car, Van,"`` -> ``("Car", "Van")``, ``""`` -> ``()``)."""
    return tuple(item for item in (part.strip() for part in value.split(",")) if item)
