"""Ray casting back ends (Embree via embreex or open3d) and a numpy reference.

The names are re-exported lazily (PEP 562): the back ends' names (:mod:`.backends`, read by the
command line at start-up) load no numpy; the casters (:mod:`.casters`) load with the first name that
needs them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from data_manifests.lazy import resolve_lazy

_EXPORTS: dict[str, tuple[str, ...]] = {
    "backends": ("BACKEND_NAMES", "RENDER_BACKENDS", "TEST_ONLY_BACKENDS"),
    "casters": ("BACKENDS", "EmbreexCaster", "Hits", "Open3dCaster", "RayCaster", "ReferenceCaster", "check_backend", "make_caster"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "BACKENDS",
    "BACKEND_NAMES",
    "RENDER_BACKENDS",
    "TEST_ONLY_BACKENDS",
    "EmbreexCaster",
    "Hits",
    "Open3dCaster",
    "RayCaster",
    "ReferenceCaster",
    "make_caster",
    "check_backend",
]


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals())


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from pcgen.raycast.backends import BACKEND_NAMES, RENDER_BACKENDS, TEST_ONLY_BACKENDS
    from pcgen.raycast.casters import (
        BACKENDS, EmbreexCaster, Hits, Open3dCaster, RayCaster, ReferenceCaster, check_backend, make_caster,
    )
