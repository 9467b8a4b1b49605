"""One sweep: casters agree, geometry is exact, culling changes nothing, FPA behaves."""

import dataclasses

import numpy as np
import pytest
import trimesh

from conftest import surface_distance
from pcgen.beams import beam_directions
from pcgen.lidar import load_preset
from pcgen.raycast import EmbreexCaster, Open3dCaster, ReferenceCaster, make_caster
from pcgen.scan import first_peak_average, scan_sweep


def _car_like():
    """A small non-trivial closed shape: a box body with a sphere cabin."""
    body = trimesh.creation.box(extents=(2.0, 0.9, 0.5))
    cabin = trimesh.creation.icosphere(subdivisions=3, radius=0.45)
    cabin.apply_translation([0.0, 0.0, 0.3])
    m = trimesh.util.concatenate([body, cabin])
    v = m.vertices - 0.5 * (m.vertices.min(0) + m.vertices.max(0))
    return v / np.abs(v).max(), m.faces


def test_backends_agree_with_reference():
    v, f = _car_like()
    rng = np.random.default_rng(0)
    o = np.tile([[3.0, 1.0, 0.5]], (400, 1))
    d = -o + rng.normal(size=o.shape) * 0.5
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ref = ReferenceCaster(v, f).cast(o, d)
    assert 0.3 < ref.hit.mean() < 1.0
    for caster in (EmbreexCaster(v, f), Open3dCaster(v, f)):
        h = caster.cast(o, d)
        assert np.array_equal(h.hit, ref.hit), caster.name
        worst = np.abs(h.t[ref.hit] - ref.t[ref.hit]).max()
        assert worst < 1e-5, f"{caster.name}: worst |t - t_ref| = {worst}"
        assert np.allclose(np.abs(np.sum(h.normal * ref.normal, axis=1))[ref.hit], 1.0, atol=1e-5)


def test_unknown_backend():
    v, f = _car_like()
    with pytest.raises(ValueError, match="unknown ray-casting back end"):
        make_caster(v, f, "optix")


@pytest.mark.parametrize("preset", ["waymo", "kitti", "vdc"])
def test_noise_free_points_lie_on_surface_and_on_their_beams(preset):
    v, f = _car_like()
    lidar = load_preset(preset).without_noise()
    caster = EmbreexCaster(v, f)
    origin = np.array([2.5, -1.5, 0.4])
    sweep = scan_sweep(caster, lidar, origin, 17.0, 2.25, None, np.stack([v.min(0), v.max(0)]))
    assert len(sweep) > 100
    dist = surface_distance(v, f, sweep.points)
    assert dist.max() < 1e-5, f"worst distance to the surface {dist.max():.2e}"
    rel = sweep.points.astype(np.float64) - origin
    elevation = np.rad2deg(np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])))
    expected = np.asarray(lidar.inclinations_deg)[sweep.ring]
    assert np.abs(elevation - expected).max() < 1e-3
    azimuth = np.rad2deg(np.arctan2(rel[:, 1], rel[:, 0]))
    col_az = (17.0 + sweep.column * lidar.azimuth_step_deg + 180.0) % 360.0 - 180.0
    assert np.abs((azimuth - col_az + 180.0) % 360.0 - 180.0).max() < 1e-3
    assert np.allclose(np.linalg.norm(rel, axis=1), sweep.return_range, atol=1e-5)


@pytest.mark.parametrize("k", [1, 4])
def test_culled_sweep_equals_full_sweep(k):
    v, f = _car_like()
    lidar = dataclasses.replace(load_preset("kitti"), fpa_subrays=k, beam_divergence_mrad=3.0)
    caster = EmbreexCaster(v, f)
    bounds = np.stack([v.min(0), v.max(0)])
    rng = np.random.default_rng(5)
    for trial in range(12):
        theta = rng.uniform(-np.pi, np.pi)
        r = [3.0, 15.0, 1.2][trial % 3]  # 1.2: inside the box's horizontal circle
        origin = np.array([r * np.cos(theta), r * np.sin(theta), rng.uniform(-0.5, 0.9)])
        phase = rng.uniform(0, 360)
        full = scan_sweep(caster, lidar, origin, phase, 2.25, np.random.default_rng(trial), None)
        culled = scan_sweep(caster, lidar, origin, phase, 2.25, np.random.default_rng(trial), bounds)
        assert culled.rays_cast <= full.rays_cast
        for name in ("points", "ring", "column", "return_range", "incidence_deg", "intensity"):
            assert np.array_equal(getattr(full, name), getattr(culled, name)), f"trial {trial}: {name} differs"
        if r >= 3:
            assert culled.rays_cast * 5 < full.rays_cast


def _quad(x, y0, y1, z0=-5.0, z1=5.0):
    v = np.array([[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_fpa_on_a_flat_wall_equals_plain_casting():
    v, f = _quad(0.0, -500.0, 500.0, -500.0, 500.0)  # no edge in view
    base = dataclasses.replace(load_preset("waymo").without_noise(), beam_divergence_mrad=3.0, max_range_m=10.0)
    caster = EmbreexCaster(v, f)
    origin = np.array([4.0, 0.3, 0.2])
    plain = scan_sweep(caster, dataclasses.replace(base, fpa_subrays=1), origin, 180.0, 1.0, None, None)
    fpa = scan_sweep(caster, dataclasses.replace(base, fpa_subrays=8), origin, 180.0, 1.0, None, None)
    assert len(plain) > 1000
    assert np.abs(fpa.points[:, 0]).max() < 1e-5, "FPA points must stay on the wall"
    # Same beams return, except right at the max-range cut-off.
    key_p = {(r, c): i for i, (r, c) in enumerate(zip(plain.ring, plain.column))}
    key_f = {(r, c): i for i, (r, c) in enumerate(zip(fpa.ring, fpa.column))}
    only = [plain.return_range[i] for k, i in key_p.items() if k not in key_f]
    only += [fpa.return_range[i] for k, i in key_f.items() if k not in key_p]
    assert all(r > 9.9 for r in only), f"beams that differ in presence, ranges {sorted(only)[:5]}"
    common = [(key_p[k], key_f[k]) for k in key_p if k in key_f]
    ip, jf = np.array(common).T
    # Off-axis sub-rays hit around the central one; their centroid stays within a small part of the footprint.
    footprint = plain.return_range[ip] * 1.5e-3 / np.cos(np.deg2rad(plain.incidence_deg[ip]))
    offset = np.linalg.norm(fpa.points[jf] - plain.points[ip], axis=1)
    assert (offset <= 0.1 * footprint + 1e-6).all(), f"worst offset / footprint {np.max(offset / footprint):.3f}"


def test_fpa_at_a_depth_edge_averages_only_the_first_peak():
    front_v, front_f = _quad(0.0, -5.0, 0.0)  # covers y < 0 at x = 0
    back_v, back_f = _quad(-1.0, -5.0, 5.0)  # everything at x = -1
    v = np.vstack([front_v, back_v])
    f = np.vstack([front_f, back_f + 4])
    origin = np.array([4.0, 0.0, 0.0])
    lidar = dataclasses.replace(
        load_preset("waymo").without_noise(), beam_divergence_mrad=20.0, fpa_subrays=16, fpa_gap_m=0.2
    )
    caster = EmbreexCaster(v, f)
    # Beams aimed straight at the edge y = 0: half of each footprint on the front wall.
    d = beam_directions(lidar, 180.0, np.arange(lidar.beams), np.array([0]))
    from pcgen.scan import _subray_directions

    sub = _subray_directions(d, lidar.fpa_subrays, 0.5 * 20e-3)
    hits = caster.cast(np.broadcast_to(origin, (sub.size // 3, 3)), sub.reshape(-1, 3))
    t = hits.t.reshape(sub.shape[:2])
    on_front = np.abs((origin[None, None] + sub * t[..., None])[..., 0]) < 1e-6
    mixed = on_front.any(axis=1) & (~on_front).any(axis=1)
    assert mixed.sum() > 10, "the test needs beams straddling the edge"
    hit, pts, _ = first_peak_average(origin, sub, t, hits.normal.reshape(sub.shape), gap=0.2)
    assert hit[mixed].all()
    assert np.abs(pts[mixed, 0]).max() < 1e-6, "FPA must ignore the returns behind the first peak"
    naive = np.nanmean(np.where(np.isfinite(t)[..., None], origin + sub * t[..., None], np.nan), axis=1)
    assert (naive[mixed, 0] < -0.05).all(), "a naive average would mix both walls"
    # And through scan_sweep the same beams land on the front wall.
    sweep = scan_sweep(caster, lidar, origin, 180.0, 1.0, None, None)
    assert (np.abs(sweep.points[:, 0]) < 1e-5).sum() + (np.abs(sweep.points[:, 0] + 1) < 1e-5).sum() == len(sweep)


def test_noise_and_drop_are_applied_and_bounded():
    v, f = _car_like()
    lidar = dataclasses.replace(load_preset("waymo"), range_noise_m=0.05)
    caster = EmbreexCaster(v, f)
    origin = np.array([3.0, 0.5, 0.3])
    exact = scan_sweep(caster, lidar.without_noise(), origin, 1.0, 2.0, None, None)
    noisy = scan_sweep(caster, lidar, origin, 1.0, 2.0, np.random.default_rng(0), None)
    assert 0.8 * len(exact) < len(noisy) < len(exact)  # some drop
    keyed = {(r, c): p for r, c, p in zip(exact.ring, exact.column, exact.return_range)}
    diff = np.array([rr - keyed[(r, c)] for r, c, rr in zip(noisy.ring, noisy.column, noisy.return_range)])
    sigma_units = 0.05 / 2.0
    assert abs(diff.std() - sigma_units) < 0.1 * sigma_units
    assert (noisy.intensity > 0).all() and (noisy.intensity <= 1).all()
    assert ((noisy.incidence_deg >= 0) & (noisy.incidence_deg <= 90)).all()


def test_max_range_cuts_returns():
    v, f = _car_like()
    lidar = dataclasses.replace(load_preset("waymo").without_noise(), max_range_m=5.0)
    caster = EmbreexCaster(v, f)
    far = scan_sweep(caster, lidar, np.array([10.0, 0.0, 0.3]), 0.0, 1.0, None, None)
    near = scan_sweep(caster, lidar, np.array([3.0, 0.0, 0.3]), 0.0, 1.0, None, None)
    assert len(far) == 0 and len(near) > 0 and near.return_range.max() <= 5.0
