"""Synthetic labelled LiDAR scenes for the extraction tests, built with pcgen's own ray caster.

A procedural vehicle stands on a ground plane, scanned by the noise-free KITTI sensor model from
the origin of the sensor frame (metres). Two writers put the same kind of scene on disk: as a KITTI
tracking sequence (labels in a rectified camera frame reached through a deliberately tilted,
offset calibration) and in the generic tracks format (upright boxes in sensor coordinates).

Box placements are computed here from first principles (the devkit's ``computeBox3D`` for KITTI),
independently of :mod:`pcgen.extract`, so the tests check its conventions rather than repeat them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pcgen.lidar import resolve_lidar
from pcgen.meshes.normalize import CANONICAL_AXES
from pcgen.meshes.procedural import procedural_instance_id
from pcgen.meshes.sources import MeshItem, load_mesh
from pcgen.raycast import make_caster
from pcgen.scan import scan_sweep

SENSOR_HEIGHT_M = 1.73
"""Height of the sensor above the ground plane (KITTI's Velodyne), metres."""
GROUND_REACH_M = 4.0
"""The ground patch reaches this far beyond each vehicle's footprint."""


@dataclass(frozen=True)
class Vehicle:
    """A normalised procedural mesh and its metric box."""

    name: str
    vertices: np.ndarray
    """(V, 3) float64 canonical frame (length spans [-1, 1])."""
    faces: np.ndarray
    metres_per_unit: float
    size_m: tuple[float, float, float]
    """(length, width, height) of its bounding box, metres."""


def procedural_vehicle(index: int) -> Vehicle:
    iid = procedural_instance_id(index)
    loaded = load_mesh(MeshItem(iid, f"procedural:{index}:0", CANONICAL_AXES, 0.0))
    mesh = loaded.mesh
    extent = (mesh.bounds[1] - mesh.bounds[0]) * mesh.metres_per_unit
    return Vehicle(iid, mesh.vertices, mesh.faces, mesh.metres_per_unit, tuple(float(v) for v in extent))


def box_metres(vehicle: Vehicle) -> np.ndarray:
    """(V, 3) vertices in the box frame (metres, origin the box centre)."""
    return vehicle.vertices * vehicle.metres_per_unit


def ground_quad(vehicle: Vehicle) -> np.ndarray:
    """(4, 3) corners of a ground patch under the vehicle, box frame (the box bottom plane)."""
    l, w, h = vehicle.size_m
    ax, ay = l / 2 + GROUND_REACH_M, w / 2 + GROUND_REACH_M
    return np.array([[-ax, -ay, -h / 2], [ax, -ay, -h / 2], [ax, ay, -h / 2], [-ax, ay, -h / 2]])


@dataclass
class Scan:
    """One frame: the full scan (vehicles + ground) and the vehicles-only scan (the expected vehicle points)."""

    points: np.ndarray
    """(N, 3) float32 sensor frame."""
    intensity: np.ndarray
    """(N,) float32."""
    vehicle_points: np.ndarray
    """(K, 3) float32: the returns of the same beams with the ground removed from the scene."""
    vehicle_intensity: np.ndarray
    """(K,) float32 their intensities."""


def scan_frame(placed: list[tuple[Vehicle, Callable[[np.ndarray], np.ndarray]]], ground: np.ndarray,
               obstacles: tuple[tuple[np.ndarray, np.ndarray], ...] = ()) -> Scan:
    """Scan vehicles placed by ``to_sensor(points_box (N, 3)) -> (N, 3)`` standing on the ground quad
    ``ground`` ((4, 3) corners, sensor frame; one plane under every vehicle), with ``obstacles``
    (vertices (V, 3) sensor frame, faces (F, 3)) in the full scan only."""
    lidar = resolve_lidar("kitti").without_noise()
    verts, faces = [], []
    offset = 0
    for vehicle, to_sensor in placed:
        verts.append(to_sensor(box_metres(vehicle)))
        faces.append(vehicle.faces + offset)
        offset += len(vehicle.vertices)
    car_v, car_f = np.concatenate(verts), np.concatenate(faces)
    all_v = np.concatenate([car_v, ground])
    all_f = np.concatenate([car_f, np.array([[0, 1, 2], [0, 2, 3]]) + len(car_v)])
    for v, f in obstacles:
        all_v, all_f = np.concatenate([all_v, v]), np.concatenate([all_f, f + len(all_v)])
    origin = np.zeros(3)

    def cast(v: np.ndarray, f: np.ndarray):
        bounds = np.stack([v.min(axis=0), v.max(axis=0)])
        return scan_sweep(make_caster(v, f, "open3d"), lidar, origin, 0.0, 1.0, None, bounds)

    full = cast(all_v, all_f)
    cars = cast(car_v, car_f)
    return Scan(points=full.points, intensity=full.intensity, vehicle_points=cars.points, vehicle_intensity=cars.intensity)


def write_bin(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.concatenate([points, intensity[:, None]], axis=1).astype("<f4").tofile(path)


# -- KITTI ----------------------------------------------------------------------------------------
def _rot(axis: str, deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def tilted_calibration(scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A non-trivial ``(R_rect (3, 3), Tr_velo_to_cam (3, 4))``: axes swap, a few degrees of tilt (times
    ``scale``), an offset."""
    velo_to_cam_axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tilt = _rot("x", 2.0 * scale) @ _rot("y", -3.0 * scale) @ _rot("z", 1.5 * scale)
    tr = np.concatenate([velo_to_cam_axes @ tilt, np.array([[0.27], [-0.08], [-0.31]])], axis=1)
    r_rect = _rot("x", 0.8 * scale) @ _rot("y", -0.5 * scale)
    return r_rect, tr


def rect_from_velo(r_rect: np.ndarray, tr: np.ndarray) -> np.ndarray:
    a, b = np.eye(4), np.eye(4)
    a[:3, :3] = r_rect
    b[:3, :] = tr
    return a @ b


def write_kitti_calib(path: Path, r_rect: np.ndarray, tr: np.ndarray, tracking_keys: bool = True) -> None:
    """A calibration file; tracking spelling ``R_rect``/``Tr_velo_cam`` (no colon) or object spelling."""
    p = np.array([[721.5, 0.0, 609.6, 0.0], [0.0, 721.5, 172.9, 0.0], [0.0, 0.0, 1.0, 0.0]])
    fmt = lambda a: " ".join(f"{v:.12e}" for v in np.ravel(a))  # noqa: E731
    lines = [f"P{k}: {fmt(p)}" for k in range(4)]
    if tracking_keys:
        lines += [f"R_rect {fmt(r_rect)}", f"Tr_velo_cam {fmt(tr)}", f"Tr_imu_velo {fmt(np.eye(3, 4))}"]
    else:
        lines += [f"R0_rect: {fmt(r_rect)}", f"Tr_velo_to_cam: {fmt(tr)}", f"Tr_imu_to_velo: {fmt(np.eye(3, 4))}"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


@dataclass(frozen=True)
class KittiBox:
    """A label: h w l, bottom-centre location (rectified camera), rotation_y."""

    h: float
    w: float
    l: float
    location: tuple[float, float, float]
    ry: float


def ground_y_rect(rect_velo: np.ndarray) -> float:
    """The ground plane ``y = const`` of the rectified camera frame, ``SENSOR_HEIGHT_M`` below the LiDAR."""
    return float(rect_velo[1, 3] + SENSOR_HEIGHT_M)


def kitti_box(vehicle: Vehicle, centre_velo: np.ndarray, ry: float, rect_velo: np.ndarray) -> KittiBox:
    """The label of ``vehicle`` standing on the ground plane below ``centre_velo`` (upright in the camera frame)."""
    l, w, h = vehicle.size_m
    c = rect_velo[:3, :3] @ centre_velo + rect_velo[:3, 3]
    return KittiBox(h, w, l, (float(c[0]), ground_y_rect(rect_velo), float(c[2])), ry)


def devkit_box_to_rect(box: KittiBox, points_box: np.ndarray) -> np.ndarray:
    """Box-frame points (x heading, y left, z up, origin the box centre) to the rectified camera frame.

    The devkit's object coordinates are x = length axis, y down with the box in [-h, 0], z = width
    axis; ``corners = R_y(ry) @ [x; y; z] + location`` with ``R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``.
    Right-handedness makes its z the vehicle's left: x_obj = x, y_obj = -(z + h/2), z_obj = y.
    """
    obj = np.stack([points_box[:, 0], -(points_box[:, 2] + box.h / 2), points_box[:, 1]], axis=1)
    c, s = np.cos(box.ry), np.sin(box.ry)
    r_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return obj @ r_y.T + np.asarray(box.location)


def rect_to_box(box: KittiBox, points_rect: np.ndarray) -> np.ndarray:
    """The inverse of :func:`devkit_box_to_rect`."""
    c, s = np.cos(box.ry), np.sin(box.ry)
    r_y = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    obj = (points_rect - np.asarray(box.location)) @ r_y
    return np.stack([obj[:, 0], obj[:, 2], -obj[:, 1] - box.h / 2], axis=1)


def label_line(frame: int, track: int, kind: str, box: KittiBox) -> str:
    x, y, z = box.location
    return (f"{frame} {track} {kind} 0 0 -1.5 100.0 150.0 300.0 250.0 "
            f"{box.h:.6f} {box.w:.6f} {box.l:.6f} {x:.6f} {y:.6f} {z:.6f} {box.ry:.6f}")


@dataclass
class KittiScene:
    """What a written KITTI tracking scene holds, for the tests to check against."""

    root: Path
    vehicles: dict[int, Vehicle]
    """track id -> vehicle."""
    boxes: dict[tuple[int, int], KittiBox] = field(default_factory=dict)
    """(track, frame) -> label as written (rounded to the file's 6 decimals)."""
    scans: dict[int, Scan] = field(default_factory=dict)
    rect_velo: np.ndarray = field(default_factory=lambda: np.eye(4))


def _parse_box(line: str) -> KittiBox:
    f = line.split()
    h, w, l, x, y, z, ry = (float(v) for v in f[10:17])
    return KittiBox(h, w, l, (x, y, z), ry)


def write_kitti_tracking(root: Path, seq: str = "0000", frames: int = 4) -> KittiScene:
    """A tracking sequence: a sedan (track 0) and a van (track 1) moving over ``frames`` frames, plus
    a pedestrian box (track 2, not a vehicle), a DontCare line and a tilted calibration."""
    r_rect, tr = tilted_calibration()
    rect_velo = rect_from_velo(r_rect, tr)
    velo_rect = np.linalg.inv(rect_velo)
    write_kitti_calib(root / "calib" / f"{seq}.txt", r_rect, tr, tracking_keys=True)
    vehicles = {0: procedural_vehicle(0), 1: procedural_vehicle(5)}
    scene = KittiScene(root=root, vehicles=vehicles, rect_velo=rect_velo)
    lines = []
    for k in range(frames):
        placed, corners = [], []
        starts = {0: (np.array([9.0, 3.5, 0.0]), 0.4), 1: (np.array([11.0, -5.0, 0.0]), -2.0)}
        for tid, vehicle in vehicles.items():
            centre, ry = starts[tid]
            centre = centre + np.array([0.6 * k, 0.3 * k, -SENSOR_HEIGHT_M + vehicle.size_m[2] / 2])
            line = label_line(k, tid, "Car" if tid == 0 else "Van", kitti_box(vehicle, centre, ry + 0.05 * k, rect_velo))
            box = _parse_box(line)  # place the mesh with the label exactly as written
            scene.boxes[(tid, k)] = box
            lines.append(line)
            placed.append((vehicle, lambda p, box=box: devkit_box_to_rect(box, p) @ velo_rect[:3, :3].T + velo_rect[:3, 3]))
            corners.append(box.location)
        lines.append(f"{k} 2 Pedestrian 0 0 0.2 10.0 10.0 20.0 20.0 1.7 0.6 0.8 2.0 1.6 6.0 0.1")
        lines.append(f"{k} -1 DontCare -1 -1 -10.0 5.0 5.0 9.0 9.0 -1 -1 -1 -1000 -1000 -1000 -10")
        lo, hi = np.min(corners, axis=0) - GROUND_REACH_M - 3.0, np.max(corners, axis=0) + GROUND_REACH_M + 3.0
        y = ground_y_rect(rect_velo)
        ground_rect = np.array([[lo[0], y, lo[2]], [hi[0], y, lo[2]], [hi[0], y, hi[2]], [lo[0], y, hi[2]]])
        scan = scan_frame(placed, ground_rect @ velo_rect[:3, :3].T + velo_rect[:3, 3])
        scene.scans[k] = scan
        write_bin(root / "velodyne" / seq / f"{k:06d}.bin", scan.points, scan.intensity)
    (root / "label_02").mkdir(parents=True, exist_ok=True)
    (root / "label_02" / f"{seq}.txt").write_text("\n".join(lines) + "\n")
    return scene


# -- generic tracks -------------------------------------------------------------------------------
def rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class TracksScene:
    root: Path
    vehicle: Vehicle
    boxes: dict[str, tuple[np.ndarray, float]] = field(default_factory=dict)
    """frame -> (centre (3,), yaw) of track "car-7"."""
    world_from_sensor: dict[str, np.ndarray] = field(default_factory=dict)
    scans: dict[str, Scan] = field(default_factory=dict)


def write_pcd(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    n = len(points)
    header = (f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    path.write_bytes(header.encode() + np.concatenate([points, intensity[:, None]], axis=1).astype("<f4").tobytes())


def write_ply(path: Path, points: np.ndarray, intensity: np.ndarray) -> None:
    n = len(points)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
              "property float z\nproperty float intensity\nend_header\n")
    path.write_bytes(header.encode() + np.concatenate([points, intensity[:, None]], axis=1).astype("<f4").tobytes())


def write_tracks(root: Path, suffixes=(".bin", ".npy", ".pcd", ".ply"), poses: bool = True) -> TracksScene:
    """One vehicle (track ``car-7``) over one frame per suffix, plus a pedestrian row, in the tracks format."""
    vehicle = procedural_vehicle(1)
    scene = TracksScene(root=root, vehicle=vehicle)
    (root / "frames").mkdir(parents=True, exist_ok=True)
    rows = ["frame,track_id,category,x,y,z,length,width,height,yaw,score"]
    pose_rows = ["frame," + ",".join(f"m{i}{j}" for i in range(4) for j in range(4))]
    l, w, h = vehicle.size_m
    for k, suffix in enumerate(suffixes):
        frame = f"{k:04d}"
        centre = np.array([8.0 + 0.8 * k, -3.0 + 0.6 * k, -SENSOR_HEIGHT_M + h / 2])
        yaw = 0.3 + 0.15 * k
        scene.boxes[frame] = (centre, yaw)
        to_sensor = lambda p, c=centre, y=yaw: p @ rz(y).T + c  # noqa: E731
        scan = scan_frame([(vehicle, to_sensor)], to_sensor(ground_quad(vehicle)))
        scene.scans[frame] = scan
        path = root / "frames" / f"{frame}{suffix}"
        if suffix == ".bin":
            write_bin(path, scan.points, scan.intensity)
        elif suffix == ".npy":
            np.save(path, np.concatenate([scan.points, scan.intensity[:, None]], axis=1))
        elif suffix == ".pcd":
            write_pcd(path, scan.points, scan.intensity)
        else:
            write_ply(path, scan.points, scan.intensity)
        values = ",".join(repr(float(v)) for v in (*centre, l, w, h, yaw))
        rows.append(f"{frame},car-7,car,{values},0.9")
        rows.append(f"{frame},ped-1,pedestrian,3.0,1.0,-0.9,0.8,0.6,1.7,0.0,0.5")
        world = np.eye(4)
        world[:3, :3] = rz(0.1 * k + 1.0)
        world[:3, 3] = (100.0 + 5.0 * k, -40.0 + 2.0 * k, 3.0)
        scene.world_from_sensor[frame] = world
        pose_rows.append(frame + "," + ",".join(repr(float(v)) for v in world.ravel()))
    (root / "boxes.csv").write_text("\n".join(rows) + "\n")
    if poses:
        (root / "poses.csv").write_text("\n".join(pose_rows) + "\n")
    return scene


# -- an occluded KITTI tracking sequence ------------------------------------------------------------
def box_mesh(centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) outward faces of the axis-aligned box ``centre +- half``."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return np.asarray(centre, np.float64) + signs * np.asarray(half, np.float64), faces


POST_CENTRE = np.array([6.0, 1.2, -SENSOR_HEIGHT_M + 1.1])
"""Centre of the occluding post (sensor frame, metres): 0.5 x 0.5 x 2.2 m on the ground, in front of track 0."""
POST_HALF = np.array([0.25, 0.25, 1.1])


@dataclass
class OccludedScene:
    """A KITTI tracking scene in which a post (no label) stands between the sensor and track 0."""

    kitti: KittiScene
    post: tuple[np.ndarray, np.ndarray]
    """(vertices (8, 3) sensor frame, faces (12, 3)) of the post (the same in every frame)."""
    to_sensor: dict[tuple[int, int], Callable[[np.ndarray], np.ndarray]] = field(default_factory=dict)
    """(track, frame) -> box frame (metres) to sensor frame, as the scan placed the mesh."""


def write_occluded_kitti_tracking(root: Path, seq: str = "0000", frames: int = 3, tilt: float = 0.1) -> OccludedScene:
    """Track 0 (a sedan about 12 m ahead) partly hidden by an unlabelled post 6 m ahead, track 1 (a van
    to the right) in the open; the calibration of :func:`write_kitti_tracking` with its tilt times ``tilt``
    (0.1: about 0.4 deg, KITTI's order; the full 3.6 deg would put the real lower beam block, 0.51 deg
    apart, over the replay's upper one, 0.34 deg apart, and leave every third replayed beam there
    between two real rings)."""
    r_rect, tr = tilted_calibration(tilt)
    rect_velo = rect_from_velo(r_rect, tr)
    velo_rect = np.linalg.inv(rect_velo)
    write_kitti_calib(root / "calib" / f"{seq}.txt", r_rect, tr, tracking_keys=True)
    vehicles = {0: procedural_vehicle(0), 1: procedural_vehicle(5)}
    scene = OccludedScene(KittiScene(root=root, vehicles=vehicles, rect_velo=rect_velo), box_mesh(POST_CENTRE, POST_HALF))
    lines = []
    for k in range(frames):
        placed = []
        starts = {0: (np.array([12.0, 2.0, 0.0]), 1.2), 1: (np.array([10.0, -6.0, 0.0]), -0.3)}
        for tid, vehicle in vehicles.items():
            centre, ry = starts[tid]
            centre = centre + np.array([0.3 * k, 0.1 * k, -SENSOR_HEIGHT_M + vehicle.size_m[2] / 2])
            line = label_line(k, tid, "Car" if tid == 0 else "Van", kitti_box(vehicle, centre, ry + 0.02 * k, rect_velo))
            box = _parse_box(line)
            scene.kitti.boxes[(tid, k)] = box
            lines.append(line)
            to_sensor = lambda p, box=box: devkit_box_to_rect(box, p) @ velo_rect[:3, :3].T + velo_rect[:3, 3]  # noqa: E731
            scene.to_sensor[(tid, k)] = to_sensor
            placed.append((vehicle, to_sensor))
        y = ground_y_rect(rect_velo)
        lo, hi = np.array([-30.0, 0.0, -30.0]), np.array([30.0, 0.0, 40.0])
        ground_rect = np.array([[lo[0], y, lo[2]], [hi[0], y, lo[2]], [hi[0], y, hi[2]], [lo[0], y, hi[2]]])
        scan = scan_frame(placed, ground_rect @ velo_rect[:3, :3].T + velo_rect[:3, 3], obstacles=(scene.post,))
        scene.kitti.scans[k] = scan
        write_bin(root / "velodyne" / seq / f"{k:06d}.bin", scan.points, scan.intensity)
    (root / "label_02").mkdir(parents=True, exist_ok=True)
    (root / "label_02" / f"{seq}.txt").write_text("\n".join(lines) + "\n")
    return scene


def sensor_from_box(to_sensor: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(4, 4) the affine map ``to_sensor`` (box frame metres -> sensor frame) as a matrix."""
    b = to_sensor(np.zeros((1, 3)))[0]
    out = np.eye(4)
    out[:3, :3] = np.stack([to_sensor(np.eye(3)[i:i + 1])[0] - b for i in range(3)], axis=1)
    out[:3, 3] = b
    return out
