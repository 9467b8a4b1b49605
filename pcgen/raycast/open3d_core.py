"""open3d's compiled core for the ray caster, loaded without the package's visualisation stack.

``import open3d`` runs the package's ``__init__``, which after the compiled module (``open3d.pybind``:
``core``, ``t.geometry.RaycastingScene``, all the caster uses) imports ``open3d.visualization``
(dash, plotly, werkzeug, flask) and ``open3d.ml``: about a third of the import, paid by every
``pcgen render``. :func:`open3d_core` loads the compiled module alone, under its own name
``open3d.pybind``, doing first what ``__init__`` does before it (``TCM_ENABLE=1`` for TBB), so a
later ``import open3d`` finds it in ``sys.modules`` and works as usual. Where the layout differs
(another open3d version) or open3d is already imported, it is the ordinary import.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

__all__ = ["open3d_core"]

_NAME = "open3d.pybind"


def _compiled_module() -> Path | None:
    """Path of ``open3d/pybind.<abi>.so`` of the installed open3d, or None (not found, or another layout)."""
    spec = importlib.util.find_spec("open3d")  # a top-level name: finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = Path(folder) / f"pybind{suffix}"
            if path.is_file():
                return path
    return None


def open3d_core() -> ModuleType:
    """A module with open3d's ``core`` and ``t`` (``t.geometry.RaycastingScene``); raises ImportError without open3d."""
    for name in (_NAME, "open3d"):
        if name in sys.modules:
            return sys.modules[name]
    path = _compiled_module()
    if path is None:
        import open3d

        return open3d
    os.environ["TCM_ENABLE"] = "1"  # as open3d/__init__.py sets it before its compiled module loads TBB
    spec = importlib.util.spec_from_file_location(_NAME, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[_NAME] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_NAME]
        raise
    return module
