"""Sensor presets and custom sensor files."""

import json

import numpy as np
import pytest

from pcgen.lidar import PRESET_NAMES, SensorConfigError, load_preset, load_sensor_file, resolve_lidar


def test_presets_have_the_documented_numbers():
    waymo, kitti, vdc = (load_preset(n) for n in ("waymo", "kitti", "vdc"))
    assert (waymo.beams, waymo.columns, waymo.max_range_m) == (64, 2650, 75.0)
    assert max(waymo.inclinations_deg) == pytest.approx(2.4) and min(waymo.inclinations_deg) == pytest.approx(-17.6)
    gaps = -np.diff(waymo.inclinations_deg)
    assert gaps[0] < gaps[-1], "Waymo beams must be denser near the horizon"
    assert (kitti.beams, kitti.max_range_m) == (64, 120.0)
    assert kitti.azimuth_step_deg == pytest.approx(0.09)
    upper, lower = -np.diff(kitti.inclinations_deg[:32]), -np.diff(kitti.inclinations_deg[32:])
    assert np.allclose(upper, upper[0], atol=1e-3) and upper[0] == pytest.approx(0.34, abs=0.01)
    assert np.allclose(lower, lower[0], atol=1e-3) and lower[0] == pytest.approx(0.51, abs=0.01)
    assert kitti.inclinations_deg[0] == pytest.approx(2.0) and kitti.inclinations_deg[-1] == pytest.approx(-24.8)
    assert np.allclose(-np.diff(vdc.inclinations_deg), 0.2) and vdc.range_noise_m == 0.0
    assert len({load_preset(n).config_hash() for n in PRESET_NAMES}) == len(PRESET_NAMES) == 5
    # kitti_fitted (pcgen fit-sensor on the shared KITTI tracking sequence, with occlusion): kitti's beams,
    # the real sensor's 2000 columns (0.18 deg, measured on the scans), a mild drop and 1 cm range noise.
    fitted = load_preset("kitti_fitted")
    assert fitted.inclinations_deg == kitti.inclinations_deg and fitted.max_range_m == kitti.max_range_m
    assert fitted.columns == 2000 and fitted.range_noise_m == pytest.approx(0.01)
    assert not fitted.drop.is_off and fitted.drop.base_rate < 0.2 and fitted.drop.learned is None
    # kitti_learned (the same fit with its learned per-ray drop, 2026-12-21): the same beams, columns and noise,
    # the parametric drop off, a logistic model that drops roofs and isolated returns
    learned = load_preset("kitti_learned")
    assert learned.inclinations_deg == kitti.inclinations_deg and learned.columns == 2000 and learned.range_noise_m == fitted.range_noise_m
    assert learned.drop.base_rate == learned.drop.grazing_rate == learned.drop.far_rate == 0.0 and learned.drop.learned is not None
    assert learned.drop.learned.height_fraction < 0 < learned.drop.learned.neighbour_fraction


def test_no_noise_variant_differs_in_hash():
    w = load_preset("waymo")
    assert w.without_noise().range_noise_m == 0 and w.without_noise().drop.is_off
    assert w.without_noise().config_hash() != w.config_hash()


GOOD = """
name = "my16"
columns = 1800
max_range_m = 100
range_noise_m = 0.03
[inclination_range]
top_deg = 15
bottom_deg = -15
beams = 16
[drop]
base_rate = 0.05
"""


@pytest.mark.parametrize("suffix", [".toml", ".json", ".yaml"])
def test_custom_sensor_in_each_format(tmp_path, suffix):
    import tomllib

    import yaml

    data = tomllib.loads(GOOD)
    path = tmp_path / f"s{suffix}"
    text = {".toml": GOOD, ".json": json.dumps(data), ".yaml": yaml.safe_dump(data)}[suffix]
    path.write_text(text)
    s = resolve_lidar(str(path))
    assert s.name == "my16" and s.beams == 16 and s.columns == 1800
    assert s.inclinations_deg[0] == 15 and s.inclinations_deg[-1] == -15
    assert s.drop.base_rate == 0.05


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("columns = 10\n", "missing required field 'max_range_m'"),
        (GOOD.replace("columns = 1800", "columns = -3"), "field 'columns': must be >= 1"),
        (GOOD.replace("columns = 1800", "columns = 10.5"), "field 'columns': expected an integer"),
        (GOOD.replace("columns = 1800", 'columns = "many"'), "field 'columns': expected a number"),
        (GOOD.replace("max_range_m = 100", "max_range_m = 0"), "field 'max_range_m': must be > 0"),
        ("colour = 3\n" + GOOD, "unknown field(s) ['colour'] in the top level"),
        (GOOD.replace("base_rate = 0.05", "base_rate = 1.5"), "field 'drop.base_rate': must be <= 1.0"),
        (GOOD.replace("base_rate = 0.05", "bsae_rate = 0.05"), "unknown field(s) ['bsae_rate'] in [drop]"),
        (GOOD.replace("top_deg = 15", "top_deg = -20"), "top_deg (-20.0) must be above bottom_deg"),
        (GOOD.replace("beams = 16", ""), "missing field 'inclination_range.beams'"),
        ("inclinations_deg = [1, 2]\n" + GOOD, "give exactly one of 'inclinations_deg'"),
        ("columns = 10\nmax_range_m = 5\ninclinations_deg = [1, 1]\n", "duplicate inclinations"),
        ("columns = 10\nmax_range_m = 5\ninclinations_deg = [1, 95]\n", "field 'inclinations_deg[1]': must be <= 90"),
        ("columns = [10\n", "cannot parse"),
    ],
)
def test_custom_sensor_mistakes_get_clear_errors(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SensorConfigError) as info:
        load_sensor_file(path)
    assert str(path) in str(info.value)
    assert fragment in str(info.value)


def test_unknown_preset_and_missing_file(tmp_path):
    with pytest.raises(SensorConfigError, match="not a preset"):
        resolve_lidar("velodyne")
    with pytest.raises(SensorConfigError, match="sensor file not found"):
        resolve_lidar(str(tmp_path / "nope.toml"))
