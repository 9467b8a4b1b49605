"""The one lazy re-export (PEP 562) the packages' ``__init__`` modules share: a name, or a submodule, imported on first use."""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["resolve_lazy"]


def resolve_lazy(package: str, name: str, module_of: dict[str, str], namespace: dict[str, Any],
                 own_all: list[str] | None = None, whole: tuple[str, ...] = ()) -> Any:
    """The value of ``package.name``: the name from its module in ``module_of``, else the submodule ``name``;
    cached in ``namespace`` (the package's globals). Raises AttributeError for anything else (and for dunders).

    With ``own_all``, ``__all__`` is also resolved: ``own_all`` (the names of the modules re-exported in part)
    followed by the ``__all__`` of each submodule in ``whole`` (re-exported whole), imported for it."""
    if name == "__all__" and own_all is not None:
        value: Any = list(own_all)
        for module in whole:
            value += importlib.import_module(f"{package}.{module}").__all__
    elif name in module_of:
        value = getattr(importlib.import_module(f"{package}.{module_of[name]}"), name)
    elif name.startswith("__"):  # a dunder lookup (pickle, inspect, pytest): never a submodule
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    else:
        try:
            value = importlib.import_module(f"{package}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{package}.{name}":
                raise
            raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
    namespace[name] = value
    return value
