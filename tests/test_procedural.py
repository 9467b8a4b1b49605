"""Tests for the procedural vehicle generator (pcgen.meshes.procedural)."""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pcgen.meshes.procedural import (
    BODY_TYPES,
    VehicleParams,
    build_vehicle_mesh,
    procedural_instance_id,
    procedural_vehicle,
    sample_vehicle_params,
)

REPO_ROOT = Path(__file__).resolve().parents[1]

# Specified ranges: length, width, height (m); wheelbase / length; wheel radius (m); ground clearance (m).
SPEC = {
    "hatchback": ((3.8, 4.3), (1.70, 1.80), (1.40, 1.50), (0.60, 0.64), (0.29, 0.33), (0.13, 0.16)),
    "sedan": ((4.5, 5.0), (1.78, 1.88), (1.40, 1.50), (0.57, 0.60), (0.31, 0.35), (0.13, 0.16)),
    "wagon": ((4.6, 4.95), (1.80, 1.88), (1.45, 1.55), (0.57, 0.60), (0.31, 0.35), (0.14, 0.17)),
    "suv": ((4.4, 5.0), (1.82, 2.00), (1.60, 1.80), (0.57, 0.61), (0.34, 0.40), (0.18, 0.23)),
    "pickup": ((5.3, 5.9), (1.90, 2.05), (1.75, 1.95), (0.60, 0.64), (0.38, 0.42), (0.22, 0.27)),
    "van": ((4.8, 5.3), (1.90, 2.00), (1.75, 2.00), (0.58, 0.62), (0.32, 0.36), (0.15, 0.18)),
}


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """sha256 of the raw vertex and face buffers."""
    return hashlib.sha256(mesh.vertices.tobytes() + mesh.faces.tobytes()).hexdigest()


@pytest.fixture(scope="module")
def vehicles() -> dict[str, tuple[str, trimesh.Trimesh, VehicleParams]]:
    """One vehicle per body type: indices 0..5 of seed 0."""
    out = {}
    for index in range(len(BODY_TYPES)):
        iid, mesh, params = procedural_vehicle(index)
        out[params.body_type] = (iid, mesh, params)
    return out


def axle_positions(p: VehicleParams) -> tuple[float, float]:
    """Output-frame x of the rear and front axles (bounding box centred on x = 0)."""
    x_front = 0.5 * p.length - p.front_overhang
    return x_front - p.wheelbase, x_front


# ------------------------------------------------------------------------------------------
# Parameters and naming
# ------------------------------------------------------------------------------------------


def test_body_types() -> None:
    assert BODY_TYPES == ("sedan", "hatchback", "wagon", "suv", "pickup", "van")


def test_instance_ids() -> None:
    assert procedural_instance_id(0) == "sedan-0000"
    assert procedural_instance_id(13) == "hatchback-0013"
    assert procedural_instance_id(4, seed=3) == "pickup-s3-0004"
    iid, mesh, params = procedural_vehicle(5, seed=2)
    assert iid == "van-s2-0005" and params.body_type == "van"
    assert isinstance(mesh, trimesh.Trimesh)


@pytest.mark.parametrize("seed", [0, 7])
def test_params_in_range_and_deterministic(seed: int) -> None:
    for index in range(30):
        p = sample_vehicle_params(index, seed)
        assert p == sample_vehicle_params(index, seed)
        assert p.body_type == BODY_TYPES[index % len(BODY_TYPES)]
        (length, width, height, wb, wheel, clearance) = SPEC[p.body_type]
        values = (p.length, p.width, p.height, p.wheelbase / p.length, p.wheel_radius, p.ground_clearance)
        for value, (lo, hi), name in zip(
            values, (length, width, height, wb, wheel, clearance), ("length", "width", "height", "wb", "r", "gc")
        ):
            assert lo - 1e-9 <= value <= hi + 1e-9, (index, name, value)
        assert 0.15 < p.wheel_width < 0.32
        assert p.roof_length > 0.5
        assert 10.0 < p.windscreen_rake_deg < 50.0 and 10.0 < p.rear_window_rake_deg < 90.0
        assert p.ground_clearance < p.belt_height < p.height
        for field in dataclasses.fields(p):
            assert getattr(p, field.name) is not None
    assert sample_vehicle_params(3, seed) != sample_vehicle_params(3, seed + 1)


def test_params_validation() -> None:
    p = sample_vehicle_params(0)
    with pytest.raises(ValueError):
        dataclasses.replace(p, body_type="limousine")
    with pytest.raises(ValueError):
        dataclasses.replace(p, length=-1.0)
    with pytest.raises(ValueError):
        build_vehicle_mesh(dataclasses.replace(p, bonnet_length=3.5))  # no room for a roof


# ------------------------------------------------------------------------------------------
# Mesh validity, per body type
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_mesh_is_closed_manifold_volume(vehicles, body_type: str) -> None:
    _, mesh, _ = vehicles[body_type]
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.is_volume
    assert mesh.volume > 0.0  # outward-facing normals
    assert mesh.body_count == 1  # tyres are tied to the body by axle stubs
    # every edge is shared by exactly two faces (manifold)
    edges = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_mesh_has_no_degenerate_faces(vehicles, body_type: str) -> None:
    _, mesh, _ = vehicles[body_type]
    assert mesh.nondegenerate_faces().all()
    tri = mesh.triangles
    longest = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2).max(axis=1)
    heights = 2.0 * mesh.area_faces / longest
    assert heights.min() > 1e-6
    assert len(np.unique(np.sort(mesh.faces, axis=1), axis=0)) == len(mesh.faces)
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_triangle_budget(vehicles, body_type: str) -> None:
    _, mesh, _ = vehicles[body_type]
    assert 5_000 <= len(mesh.faces) <= 40_000
    assert 12_000 <= len(mesh.faces) <= 30_000  # the design target (~20k)


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_frame_and_dimensions(vehicles, body_type: str) -> None:
    _, mesh, p = vehicles[body_type]
    lo, hi = mesh.bounds
    extent = hi - lo
    np.testing.assert_allclose(extent, [p.length, p.width, p.height], rtol=0.02)
    assert abs(lo[0] + hi[0]) < 1e-9 and abs(lo[1] + hi[1]) < 1e-9  # centred in x and y
    assert lo[2] == pytest.approx(0.0, abs=1e-9)  # tyres touch the ground plane


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_front_is_at_positive_x(vehicles, body_type: str) -> None:
    """The bonnet (front) is at +x: halfway along the bonnet the body is no higher than the cowl."""
    _, mesh, p = vehicles[body_type]
    v = mesh.vertices
    x_bonnet = 0.5 * p.length - 0.5 * p.bonnet_length
    band = v[np.abs(v[:, 0] - x_bonnet) < 0.05]
    assert band[:, 2].max() < p.bonnet_height_rear + 0.01
    assert band[:, 2].max() < p.height - 0.25


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_wheels_on_ground_in_arches(vehicles, body_type: str) -> None:
    _, mesh, p = vehicles[body_type]
    v = mesh.vertices
    x_rear, x_front = axle_positions(p)
    r = p.wheel_radius

    # Ground contact only at the four tyre bottoms.
    contact = v[v[:, 2] < 1e-9]
    assert len(contact) >= 4
    near_axle = np.minimum(np.abs(contact[:, 0] - x_rear), np.abs(contact[:, 0] - x_front))
    assert near_axle.max() < 1e-6
    quadrants = {(bool(c[0] > 0), bool(c[1] > 0)) for c in contact}
    assert len(quadrants) == 4
    assert np.all(np.abs(contact[:, 1]) > 0.5 * p.width - p.wheel_width - 0.1)

    # Flat underbody at the ground clearance along the centre line.
    strip = v[(np.abs(v[:, 1]) < 0.3) & (v[:, 0] > x_rear) & (v[:, 0] < x_front)]
    assert strip[:, 2].min() == pytest.approx(p.ground_clearance, abs=1e-6)

    # Arch gap above each tyre is empty, body above the arch and tyre tread are solid.
    y_tyre = 0.5 * p.width - 0.04 - 0.5 * p.wheel_width
    points, expected = [], []
    for xa in (x_rear, x_front):
        for s in (1.0, -1.0):
            points += [
                (xa, s * (0.5 * p.width - 0.03), 2 * r + 0.5 * p.arch_clearance),  # arch gap
                (xa, s * (0.5 * p.width - 0.10), 2 * r + p.arch_clearance + 0.04),  # wing above the arch
                (xa, s * y_tyre, 1.85 * r),  # tyre tread
                (xa + r + 0.5 * p.arch_clearance, s * (0.5 * p.width - 0.03), r),  # well, ahead of the tyre
                (xa, s * (0.5 * p.width - 0.03), 0.5 * p.ground_clearance),  # below the axle: open
            ]
            expected += [False, True, True, False, False]
    assert mesh.contains(np.array(points)).tolist() == expected


def test_pickup_has_open_cargo_bed(vehicles) -> None:
    _, mesh, p = vehicles["pickup"]
    x_bed = -0.5 * p.length + 0.5 * p.boot_length
    zs = np.linspace(p.bed_floor_height + 0.02, p.height + 0.1, 25)
    above_floor = np.column_stack([np.full_like(zs, x_bed), np.zeros_like(zs), zs])
    assert not mesh.contains(above_floor).any()  # cavity open to the sky
    mid = 0.5 * (p.bed_floor_height + p.boot_height)
    solid = np.array(
        [
            (x_bed, 0.0, p.bed_floor_height - 0.03),  # floor
            (x_bed, 0.5 * p.width - 0.03, mid),  # left wall
            (x_bed, -(0.5 * p.width - 0.03), mid),  # right wall
            (-0.5 * p.length + 0.02, 0.0, mid),  # tailgate
        ]
    )
    assert mesh.contains(solid).all()
    # The cab behind the windscreen is closed and full height.
    x_cab = -0.5 * p.length + p.boot_length + 0.3
    assert mesh.contains(np.array([(x_cab, 0.0, p.height - 0.1)])).all()


# ------------------------------------------------------------------------------------------
# Body types are distinct
# ------------------------------------------------------------------------------------------


def _rear_height_ratio(mesh: trimesh.Trimesh, p: VehicleParams) -> float:
    """Highest point over the rearmost 12 % of the length, relative to the overall height."""
    v = mesh.vertices
    return float(v[v[:, 0] < v[:, 0].min() + 0.12 * p.length][:, 2].max() / p.height)


def test_body_types_are_distinct(vehicles) -> None:
    params = [sample_vehicle_params(i) for i in range(60)]

    def mean(body_type: str, fn) -> float:
        return float(np.mean([fn(p) for p in params if p.body_type == body_type]))

    ratio = {t: mean(t, lambda p: p.height / p.length) for t in BODY_TYPES}
    assert ratio["van"] > ratio["sedan"] and ratio["suv"] > ratio["sedan"]
    height = {t: mean(t, lambda p: p.height) for t in BODY_TYPES}
    assert min(height["van"], height["suv"], height["pickup"]) > max(height["sedan"], height["wagon"], height["hatchback"])
    length = {t: mean(t, lambda p: p.length) for t in BODY_TYPES}
    assert max(length, key=length.get) == "pickup"
    assert min(length, key=length.get) == "hatchback"
    clearance = {t: mean(t, lambda p: p.ground_clearance) for t in BODY_TYPES}
    assert clearance["suv"] > clearance["sedan"] + 0.03
    bonnet = {t: mean(t, lambda p: p.bonnet_length) for t in BODY_TYPES}
    assert min(bonnet, key=bonnet.get) == "van"
    rake = {t: mean(t, lambda p: p.windscreen_rake_deg) for t in BODY_TYPES}
    assert max(rake, key=rake.get) == "van"
    roof = {t: mean(t, lambda p: p.roof_length) for t in BODY_TYPES}
    assert roof["wagon"] > roof["hatchback"] > roof["sedan"]
    assert roof["van"] > roof["wagon"]

    # Geometry: sedan (boot) and pickup (bed) are low at the rear, the others are tall there.
    rear = {t: _rear_height_ratio(vehicles[t][1], vehicles[t][2]) for t in BODY_TYPES}
    assert rear["sedan"] < 0.8 and rear["pickup"] < 0.8
    for t in ("hatchback", "wagon", "suv", "van"):
        assert rear[t] > 0.9, (t, rear[t])


# ------------------------------------------------------------------------------------------
# Determinism and speed
# ------------------------------------------------------------------------------------------


def test_rebuild_is_byte_identical(vehicles) -> None:
    for body_type, (_, mesh, params) in vehicles.items():
        assert mesh_digest(build_vehicle_mesh(params)) == mesh_digest(mesh), body_type
    _, a, _ = procedural_vehicle(9, seed=4)
    _, b, _ = procedural_vehicle(9, seed=4)
    assert mesh_digest(a) == mesh_digest(b)
    _, c, _ = procedural_vehicle(9, seed=5)
    assert mesh_digest(c) != mesh_digest(a)


@pytest.mark.parametrize("math", ["default", "baseline"])
def test_fresh_process_gives_same_bytes(vehicles, math) -> None:
    """A new process gives the same bytes; so does one with numpy's optional vector math switched off
    (its AVX512 kernels of power, exp, log, ..., and its AVX2 tanh, differ in the last bits from the
    baseline's, so generator code using them would give each CPU its own meshes: docs/reliability.md)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO_ROOT), os.environ.get("PYTHONPATH")]))}
    if math == "baseline":
        targets = _refresh_script().simd_targets()
        if not targets:
            pytest.skip("numpy runs only its baseline vector math on this CPU (or does not say): nothing to switch off")
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(targets)
    code = (
        "import hashlib, json\n"
        "from pcgen.meshes.procedural import procedural_vehicle\n"
        "out = {}\n"
        "for i in range(6):\n"
        "    _, m, p = procedural_vehicle(i)\n"
        "    out[p.body_type] = hashlib.sha256(m.vertices.tobytes() + m.faces.tobytes()).hexdigest()\n"
        "print(json.dumps(out))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    fresh = json.loads(result.stdout.strip().splitlines()[-1])
    assert fresh == {t: mesh_digest(vehicles[t][1]) for t in BODY_TYPES}


def _refresh_script():
    """``scripts/refresh_mesh_digests.py`` as a module (one definition of the table's key and digests)."""
    spec = importlib.util.spec_from_file_location("refresh_mesh_digests", REPO_ROOT / "scripts" / "refresh_mesh_digests.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_golden_mesh_digests(vehicles) -> None:
    """The mesh bytes equal the committed digests of the installed manifold3d / numpy (major.minor).

    A boolean back end or math library that emits other bytes fails here, naming the versions;
    the meshes' guarantees are the other tests' job, this one says *that* the bytes moved.
    """
    script = _refresh_script()
    table = json.loads(script.GOLDEN.read_text())
    key = script.digest_key()
    ours = {iid: mesh_digest(mesh) for iid, mesh, _ in vehicles.values()}
    for seed, index in table["cases"]:
        if seed != 0 or index >= len(BODY_TYPES):
            iid, mesh, _ = procedural_vehicle(index, seed=seed)
            ours[iid] = mesh_digest(mesh)
    refresh = "check the meshes (pytest tests/test_procedural.py), then run `.venv/bin/python scripts/refresh_mesh_digests.py` and commit tests/golden/procedural_mesh_digests.json"
    recorded = table["digests"].get(key)
    assert recorded is not None, (
        f"no golden mesh digests for {key!r} (installed: {script.installed_versions()}); "
        f"recorded: {sorted(table['digests'])}. The lock (requirements/lock.txt) pins a recorded set; "
        f"if this version is intended, {refresh}"
    )
    changed = sorted(iid for iid in recorded if ours.get(iid) != recorded[iid])
    assert not changed, (
        f"procedural mesh bytes changed for {changed} under {key!r} (installed: {script.installed_versions()}). "
        f"A dependency (manifold3d's booleans, numpy's math) or the generator changed the meshes; if intended, {refresh}"
    )
    assert set(recorded) == set(ours), (sorted(recorded), sorted(ours))
