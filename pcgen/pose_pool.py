"""Sensor poses drawn from real sweeps (``pcgen render --poses-like DIR``): real viewpoints on any mesh.

PCGen (Li et al., ICRA 2023) places its virtual sensor where real sensors are relative to real
vehicles. The paper's protocol that ``pcgen render`` samples by default (:mod:`pcgen.poses`: one side
of the car, azimuths uniform over that half) sees cars from every side; a driving log does not (the
12 vehicles of KITTI tracking 0000 are seen from behind in 60 % of their sweeps, from the front in 35 %,
from a side in 4 %). A **pose pool** is the viewpoints of a sweep folder (e.g. ``pcgen extract``
output), one tuple per track (vehicle) of its sweeps' ``(azimuth_deg, range_m, height_m)``: the sensor's
azimuth about the box's +z (counter-clockwise from the heading, degrees), its horizontal distance from
the box centre and its height above the box bottom, both in metres (the rows' ``azimuth_deg``,
``range`` and ``height`` times their ``metres_per_unit``), in sweep order.

Each rendered vehicle draws one track of the pool and ``sweeps`` of that track's poses, both from the
stream ``(seed, instance id, "poses")`` (without replacement, kept in the track's order; with
replacement when the track has fewer poses), and puts its sensor at the same metric offsets: range
and height divided by the vehicle's own metres per unit, the azimuth as it is. The pool is saved in
the render's config (so its hash covers it); without one the config is what it always was.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pcgen.poses import SensorPose

__all__ = ["PosePool", "PosePoolError", "read_pose_pool", "sample_pool_poses"]

Pose = tuple[float, float, float]
"""(azimuth_deg, range_m, height_m) of one real sweep's sensor."""


class PosePoolError(ValueError):
    """A folder that gives no pose pool (no rows, a pose field missing or not finite): one line, exit 2."""


@dataclass(frozen=True)
class PosePool:
    """The viewpoints of a sweep folder, per track."""

    tracks: tuple[tuple[Pose, ...], ...]
    """Per track (sorted by instance id), its sweeps' (azimuth_deg, range_m, height_m) in sweep order."""
    source: str = ""
    """Where the pool was read (for the record)."""

    def __post_init__(self) -> None:
        if not self.tracks or not all(self.tracks):
            raise PosePoolError(f"pose pool {self.source or '(in memory)'}: no poses (every track needs at least one)")

    @property
    def poses(self) -> int:
        return sum(len(t) for t in self.tracks)

    def expectations(self, metres_per_unit: list[float]) -> dict[str, list[float]]:
        """What ``pcgen validate`` holds a render of vehicles at these scales to: the pool's ranges and heights in
        canonical units (``range``, ``height``: [lowest / largest scale, highest / smallest scale])."""
        poses = [p for track in self.tracks for p in track]
        lo, hi = min(metres_per_unit), max(metres_per_unit)
        return {"range": [min(p[1] for p in poses) / hi, max(p[1] for p in poses) / lo],
                "height": [min(p[2] for p in poses) / hi, max(p[2] for p in poses) / lo]}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (the render config's ``pose_pool``): the source, counts and every pose."""
        return {"source": self.source, "track_count": len(self.tracks), "poses": self.poses,
                "tracks": [[list(p) for p in t] for t in self.tracks]}


def read_pose_pool(folder: str) -> PosePool:
    """The pose pool of a sweep folder (read through the verifying opener).

    Raises :class:`~data_manifests.opener.DatasetError` (not a sweep folder) or :class:`PosePoolError`."""
    import math

    from data_manifests.opener import open_dataset

    dataset = open_dataset(folder, "sweeps")
    fields = ("azimuth_deg", "range", "height", "metres_per_unit")
    table = dataset.read_table(["instance_id", "sweep_index", *fields])
    columns = {name: table.column(name).to_pylist() for name in table.column_names}
    by_track: dict[str, list[tuple[int, Pose]]] = {}
    for k, iid in enumerate(columns["instance_id"]):
        values = [columns[name][k] for name in fields]
        bad = [name for name, v in zip(fields, values) if v is None or not math.isfinite(v)]
        if bad or values[3] <= 0:
            raise PosePoolError(f"{dataset.location}: sweep {iid}/{columns['sweep_index'][k]}: "
                                + (f"{', '.join(bad)} missing or not finite" if bad else "metres_per_unit <= 0")
                                + "; a pose pool needs every row's pose fields (pcgen extract and pcgen render write them)")
        az, rng, height, mpu = values
        by_track.setdefault(iid, []).append((int(columns["sweep_index"][k]), (float(az), float(rng * mpu), float(height * mpu))))
    if not by_track:
        raise PosePoolError(f"{dataset.location}: no sweeps: nothing to take poses from")
    tracks = tuple(tuple(pose for _, pose in sorted(rows)) for _, rows in sorted(by_track.items()))
    return PosePool(tracks=tracks, source=str(dataset.location))


def sample_pool_poses(pool: PosePool, sweeps: int, seed: int, instance_id: str, ground_z: float,
                      metres_per_unit: float) -> list[SensorPose]:
    """``sweeps`` poses of one track of ``pool`` for a vehicle (module docstring); deterministic in (seed, instance_id).

    ``ground_z`` is the ground plane in the canonical frame (the mesh's minimum z) and ``metres_per_unit``
    the vehicle's scale: the pose's metric range and height become canonical units."""
    import numpy as np

    from pcgen.poses import SensorPose
    from pcgen.seeding import instance_rng

    rng = instance_rng(seed, instance_id, "poses")
    track = pool.tracks[int(rng.integers(len(pool.tracks)))]
    if len(track) >= sweeps:
        picks = np.sort(rng.choice(len(track), size=sweeps, replace=False))
    else:
        picks = np.sort(rng.integers(len(track), size=sweeps))
    return [SensorPose.at(az, range_m / metres_per_unit, height_m / metres_per_unit, ground_z)
            for az, range_m, height_m in (track[int(k)] for k in picks)]
