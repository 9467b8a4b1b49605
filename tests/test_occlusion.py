"""Occlusion by the real scene (pcgen/occlusion.py, pcgen/extract/occluders.py): the footprint test, its
reference, the occluders file and the angular window of a box."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from pcgen.extract.occluders import box_window, select_occluders
from pcgen.lidar import LidarConfig, resolve_lidar
from pcgen.occlusion import (
    OcclusionConfig,
    OccludersError,
    elevation_bounds_deg,
    footprint_ranges,
    footprint_ranges_reference,
    occluded_mask,
    occluders_bytes,
    read_occluders,
)


def _small_sensor(columns: int = 90) -> LidarConfig:
    """Eight beams with uneven gaps (the footprints are not all alike)."""
    incl = (3.0, 1.5, 0.7, -0.2, -1.9, -4.0, -4.6, -9.0)
    return LidarConfig(name="small", inclinations_deg=incl, columns=columns, max_range_m=100.0)


@pytest.mark.parametrize("az_tol, el_tol", [(0.5, 0.5), (1.0, 1.0), (0.3, 0.8)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_footprint_ranges_match_the_reference_on_random_inputs(az_tol, el_tol, seed):
    """The binned footprint test and the loop over returns and points agree: the same returns have an
    occluder, at the same range (sqrt of the same sum), and the same returns are occluded."""
    rng = np.random.default_rng(seed)
    lidar = _small_sensor()
    config = OcclusionConfig(margin_m=0.3, azimuth_tolerance_steps=az_tol, elevation_tolerance_spacings=el_tol)
    origin = rng.uniform(-3.0, 3.0, 3)
    phase = float(rng.uniform(0.0, 360.0))
    # points all around, in the beams' elevations and beyond them (above the top beam, below the bottom one)
    m = 400
    az = rng.uniform(-np.pi, np.pi, m)
    el = np.deg2rad(rng.uniform(-11.0, 5.0, m))
    r = rng.uniform(0.5, 6.0, m)
    occ = origin + np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)
    n = 300
    ring = rng.integers(0, lidar.beams, n).astype(np.int16)
    column = rng.integers(0, lidar.columns, n).astype(np.int32)
    fast = footprint_ranges(lidar, phase, origin, ring, column, occ, config)
    slow = footprint_ranges_reference(lidar, phase, origin, ring, column, occ, config)
    assert np.isfinite(fast).sum() > 50  # the test is not vacuous
    assert np.array_equal(np.isfinite(fast), np.isfinite(slow))
    assert np.allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)], rtol=0, atol=1e-12)
    ranges = rng.uniform(0.5, 7.0, n)
    assert np.array_equal(occluded_mask(fast, ranges, 2.0, config), occluded_mask(slow, ranges, 2.0, config))


def test_footprint_of_a_point_on_a_beam_and_between_beams():
    """A point on beam (ring 2, column 10) occludes that beam only; at the defaults the footprints tile:
    a point a hair past half a step belongs to the next column."""
    lidar = _small_sensor()
    config = OcclusionConfig()
    step = lidar.azimuth_step_deg
    origin = np.zeros(3)

    def point(az_deg: float, el_deg: float, r: float = 2.0) -> np.ndarray:
        a, e = np.deg2rad(az_deg), np.deg2rad(el_deg)
        return np.array([[r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e)]])

    rings = np.repeat(np.arange(lidar.beams), lidar.columns)
    columns = np.tile(np.arange(lidar.columns), lidar.beams)
    hit = np.isfinite(footprint_ranges(lidar, 7.0, origin, rings, columns, point(7.0 + 10 * step, 0.7), config))
    assert [(rings[i], columns[i]) for i in np.flatnonzero(hit)] == [(2, 10)]
    hit = np.isfinite(footprint_ranges(lidar, 7.0, origin, rings, columns, point(7.0 + 10.51 * step, 0.7), config))
    assert [(rings[i], columns[i]) for i in np.flatnonzero(hit)] == [(2, 11)]
    # elevation: half-way from 0.7 to 1.5 deg is 1.1; 1.09 is ring 2's, 1.11 ring 1's
    for el, want in ((1.09, 2), (1.11, 1), (-4.29, 5), (-4.31, 6), (5.0, None), (3.7, 0), (-11.1, 7), (-11.3, None)):
        hit = np.isfinite(footprint_ranges(lidar, 7.0, origin, rings, columns, point(7.0 + 10 * step, el), config))
        assert [int(rings[i]) for i in np.flatnonzero(hit)] == ([] if want is None else [want]), el


def test_elevation_bounds_tile_the_beams():
    lo, hi = elevation_bounds_deg((3.0, 1.0, 0.0, -4.0), 0.5)
    assert np.allclose(lo, [2.0, 0.5, -2.0, -6.0]) and np.allclose(hi, [4.0, 2.0, 0.5, -2.0])


def test_occluded_needs_the_margin():
    config = OcclusionConfig(margin_m=0.3)
    occ = np.array([1.0, 1.0, np.inf, 1.0])
    ranges = np.array([1.2, 1.4, 5.0, 0.5])  # units of 1 m: 0.2 m behind (no), 0.4 m (yes), none, in front
    assert occluded_mask(occ, ranges, 1.0, config).tolist() == [False, True, False, False]


def test_config_checks():
    with pytest.raises(ValueError, match="--occlusion 'on'"):
        OcclusionConfig(mode="on")
    with pytest.raises(ValueError, match="azimuth_tolerance_steps"):
        OcclusionConfig(azimuth_tolerance_steps=1.5)
    assert OcclusionConfig().resolved(3).active and not OcclusionConfig().resolved(0).active
    assert not OcclusionConfig(mode="off").resolved(3).active
    assert "no occluders" in OcclusionConfig().resolved(0).to_dict()["note"]


def test_occluders_file_round_trip_and_checks():
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    idx = np.array([0, 0, 2, 3])
    data = occluders_bytes(pts, idx)
    assert occluders_bytes(pts, idx) == data  # no time stamp: the same bytes for the same points
    with np.load(io.BytesIO(data)) as z:  # an ordinary .npz
        assert z["points"].dtype == np.float32 and z["sweep_index"].dtype == np.int32
    occ = read_occluders(data, "occluders/a.npz")
    assert np.array_equal(occ.points, pts) and np.array_equal(occ.of_sweep(0), pts[:2]) and len(occ.of_sweep(1)) == 0
    import hashlib

    read_occluders(data, "occluders/a.npz", hashlib.sha256(data).hexdigest())
    with pytest.raises(OccludersError, match="occluders/a.npz: sha256 does not match"):
        read_occluders(data, "occluders/a.npz", "0" * 64)
    with pytest.raises(OccludersError, match="occluders/a.npz: not an occluders file"):
        read_occluders(b"garbage", "occluders/a.npz")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("points.npy", io.BytesIO().getvalue())
    with pytest.raises(OccludersError, match="not an occluders file"):
        read_occluders(buf.getvalue(), "occluders/a.npz")


@pytest.mark.parametrize("origin", [(-8.0, 1.0, 0.8), (3.0, -9.0, 2.5), (0.5, 6.0, -0.2), (12.0, 12.0, 0.0)])
def test_box_window_holds_the_box(origin):
    """Every point of a densely sampled box lies in its window, and the window is tight (its bounds are
    reached by the samples to within the sampling step)."""
    half = np.array([2.3, 0.95, 0.8])
    o = np.array(origin)
    w = box_window(o, half)
    g = np.linspace(-1.0, 1.0, 61)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1) * half
    d = pts - o
    az = (np.arctan2(d[:, 1], d[:, 0]) - w.centre_az + np.pi) % (2 * np.pi) - np.pi
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    dist = np.linalg.norm(d, axis=1)
    eps = 1e-9
    assert (az >= w.az_lo - eps).all() and (az <= w.az_hi + eps).all()
    assert (el >= w.el_lo - eps).all() and (el <= w.el_hi + eps).all() and (dist <= w.far + eps).all()
    tight = 0.02
    assert az.min() < w.az_lo + tight and az.max() > w.az_hi - tight
    assert el.min() < w.el_lo + tight and el.max() > w.el_hi - tight and dist.max() > w.far - 1e-6


def test_select_occluders_keeps_what_is_in_front():
    """A box 10 m ahead (sensor frame = box frame shifted); points: on the box and in its grown box (not
    occluders), in front of it in its window (occluders), above or beside the window (not), behind it but
    nearer than its farthest corner (kept: it hides nothing, replay's range test sees to that), beyond it
    (not)."""
    sensor_from_box = np.eye(4)
    sensor_from_box[:3, 3] = (10.0, 0.0, 0.0)
    size = (4.0, 2.0, 1.5)
    pts = np.array([
        [10.0, 0.0, 0.0],    # the vehicle itself
        [5.0, 0.2, 0.1],     # in front, in the window
        [5.0, 0.2, 3.0],     # in front, far above the window
        [5.0, 4.0, 0.0],     # in front, to the side of the window
        [12.15, 0.0, 0.0],   # behind the grown box (x <= 12.1), nearer than its farthest corner (12.18 m): kept
        [14.0, 0.0, 0.0],    # behind the box, beyond its farthest corner
        [7.85, 0.0, 0.0],    # 5 cm outside the 0.1 m grown box: an occluder candidate
        [7.95, 0.0, 0.0],    # inside the grown box: the vehicle's
    ])
    got = select_occluders(pts, sensor_from_box, size, 0.1, 1.0) + sensor_from_box[:3, 3]
    assert {tuple(np.round(p, 6)) for p in got} == {(5.0, 0.2, 0.1), (12.15, 0.0, 0.0), (7.85, 0.0, 0.0)}


def test_kitti_preset_beams_are_distinct():
    """The footprints need distinct inclinations (a gap of 0 would give a beam an empty footprint)."""
    for name in ("kitti", "kitti_fitted", "waymo", "vdc"):
        incl = np.sort(resolve_lidar(name).inclinations_deg)
        assert (np.diff(incl) > 0).all(), name
