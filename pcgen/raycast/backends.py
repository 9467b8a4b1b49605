"""The names of the ray-casting back ends, without numpy: what ``pcgen render --backend`` offers.

The casters are in :mod:`pcgen.raycast.casters` (its :data:`~pcgen.raycast.casters.BACKENDS` maps these
names to them, the default first; ``tests/test_cli_defaults.py`` checks the two agree); this module is
what the command line reads at start-up.
"""

from __future__ import annotations

__all__ = ["BACKEND_NAMES", "RENDER_BACKENDS", "TEST_ONLY_BACKENDS"]

BACKEND_NAMES = ("open3d", "embreex", "reference")
"""Every back end by name, the default first: the keys of :data:`pcgen.raycast.casters.BACKENDS`."""
TEST_ONLY_BACKENDS = ("reference",)
"""Back ends for tests only (the slow numpy reference): accepted by the library, not offered to users."""
RENDER_BACKENDS = tuple(name for name in BACKEND_NAMES if name not in TEST_ONLY_BACKENDS)
"""The back ends ``pcgen render --backend`` offers: :data:`BACKEND_NAMES` without :data:`TEST_ONLY_BACKENDS`."""
