"""Two short tracks of the real KITTI tracking sequence in ``../shared/data/kitti-tracking``, as a small KITTI root.

Its files are KITTI's (CC BY-NC-SA 3.0) and stay out of the repository: tests that use them skip
with a message when the folder is absent (or set ``PCGEN_KITTI_TRACKING_TEST_DATA`` to its path).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TRACKING = Path(os.environ.get("PCGEN_KITTI_TRACKING_TEST_DATA",
                               Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-tracking")) / "training"
REAL_TRACKS = {4: "Car", 5: "Car"}
"""Two short tracks of sequence 0000: track 4 is labelled in frames 113-120, track 5 in 109-143."""
REAL_FRAMES = range(109, 121)
"""The frames kept (12 scans): track 4 whole (8 sweeps), track 5's first 12."""


def write_short_tracks(root: Path) -> Path:
    """A KITTI tracking root at ``root`` (``.../training``) holding only :data:`REAL_TRACKS` in
    :data:`REAL_FRAMES`: calibration and filtered labels copied, scans linked. Skips the test when
    the shared sequence is absent."""
    if not (TRACKING / "label_02" / "0000.txt").is_file():
        pytest.skip(f"real KITTI tracking files not found in {TRACKING.parent} (expected ../shared/data/kitti-tracking "
                    "next to the checkout, or set PCGEN_KITTI_TRACKING_TEST_DATA)")
    (root / "label_02").mkdir(parents=True)
    (root / "calib").mkdir()
    (root / "velodyne" / "0000").mkdir(parents=True)
    (root / "calib" / "0000.txt").write_bytes((TRACKING / "calib" / "0000.txt").read_bytes())
    lines = [ln for ln in (TRACKING / "label_02" / "0000.txt").read_text().splitlines()
             if ln.split() and int(ln.split()[0]) in REAL_FRAMES and int(ln.split()[1]) in REAL_TRACKS]
    (root / "label_02" / "0000.txt").write_text("\n".join(lines) + "\n")
    for frame in REAL_FRAMES:  # links, not copies
        (root / "velodyne" / "0000" / f"{frame:06d}.bin").symlink_to(TRACKING / "velodyne" / "0000" / f"{frame:06d}.bin")
    return root
