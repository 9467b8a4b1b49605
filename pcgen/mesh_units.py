"""How big a mesh source is in metres: the ``--units`` names and the real length of unit-less meshes, without numpy.

:func:`pcgen.meshes.sources.resolve_meshes` takes its defaults from here (and :mod:`pcgen.meshes.sources`
re-exports :data:`UNITS`); the command line reads ``--real-length`` and ``--units`` from here at start-up
(importing anything of :mod:`pcgen.meshes` loads numpy).
"""

from __future__ import annotations

__all__ = ["DEFAULT_UNITS", "REAL_LENGTH_M", "UNITS"]

UNITS = {"m": 1.0, "metres": 1.0, "cm": 0.01, "mm": 0.001}
"""``--units`` names and their length in metres: the file is at real size in that unit."""
DEFAULT_UNITS: str | None = None
"""No unit: the files' size means nothing, ``metres_per_unit`` comes from :data:`REAL_LENGTH_M` (or ``--real-length``)."""
REAL_LENGTH_M = 4.5
"""Real vehicle length in metres of a mesh of unknown unit (its ``metres_per_unit``: this over its length)."""
