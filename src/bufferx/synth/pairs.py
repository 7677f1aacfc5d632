"""Overlapping scan pairs with exact ground truth from procedural scenes and simulated sensors.

For training and tests only (never real scans). Each cloud is expressed in its own
"cloud frame" C (a sensor frame, a level platform frame for the nodding laser, or a
randomly re-rotated copy of one) whose world pose ``T_world_C`` is known exactly, so

    T_target_source = inv(T_world_target) @ T_world_source.

Everything is deterministic for ``seed``: attempt ``a`` of a pair draws from
``default_rng([seed, kind_code, a])`` and its scene from
``default_rng([seed, kind_code, a // ATTEMPTS_PER_SCENE])`` (``meta["scene_seed"]``),
so a pair's scene can be rebuilt with ``pair_scene(pair)``. Pairs whose overlap is
outside [MIN_OVERLAP, MAX_OVERLAP] or with a cloud under MIN_POINTS are redrawn.

Overlap: the share of (GT-aligned) source points with a target point within
``overlap_radius(target) = 2 * max(v, s)``: v is the BUFFER-X bootstrap voxel of the
target (docs/ALGORITHM.md section 1.1: 0.010/0.015 * sqrt(extent along the smallest PCA axis), about
2.5 cm for RGB-D fragments) and s the target's median nearest-neighbour spacing, so the
radius is "two voxels" and still scale- and density-relative for sparse LiDAR scans.
"""
from __future__ import annotations

import csv
import dataclasses
import json
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from ..bootstrap import analyse_shape, voxel_size_from_shape
from ..config import BootstrapConfig
from ..errors import ConfigError
from ..geometry import invert_transform, make_transform, random_rotation, rotation_z, transform_points
from . import sensors as S
from .identifiability import Identifiability, identifiability, object_axes
from .scenes import Scene, make_scene, rotation_x, rotation_y

PAIR_KINDS = ("rgbd", "indoor_lidar", "outdoor_lidar", "solid_state", "object", "hetero", "rig", "handheld", "cad")
# the kinds of ``bufferx synth`` sets: PAIR_KINDS (training and calibration draw from those alone) and the
# low-overlap kind (3DLoMatch-like, 10-30 % overlap)
SET_KINDS = PAIR_KINDS + ("low_overlap",)
DOMAINS = {
    "rgbd": "synthetic_rgbd",
    "indoor_lidar": "synthetic_indoor_lidar",
    "outdoor_lidar": "synthetic_outdoor_lidar",
    "solid_state": "synthetic_solid_state_lidar",
    "object": "synthetic_object",
    "hetero": "synthetic_hetero_lidar",
    "rig": "synthetic_rig_lidar",
    "handheld": "synthetic_handheld_lidar",
    "cad": "synthetic_cad",
    "low_overlap": "synthetic_low_overlap",  # + "_rgbd" or "_object" by its scene (pair_domain)
}
_KIND_CODES = {kind: code for code, kind in enumerate(SET_KINDS)}
MIN_POINTS = 2000
MIN_POINTS_OF_KIND = {"cad": 400}  # ModelNet-style CAD samples are small by design (0.5-5k points)
# a rig's top LiDAR returns next to nothing of its own car (drivers drop near returns): the shared Croon top scan
# has no point within 2.5 m, KITTI's none within 1.35 m, the Hesai P64 1.2 % within 1.5 m; ray-cast, the roof
# was 33-42 % of the simulated top scan
RIG_TOP_MIN_RANGE = 2.5
MIN_OVERLAP = 0.10
MAX_OVERLAP = 0.95  # nearly identical views teach nothing; redraw them too
LOW_OVERLAP_RANGE = (0.10, 0.30)  # the overlap of a "low_overlap" pair (3DLoMatch: 10-30 %)
OVERLAP_RANGE_OF_KIND = {"low_overlap": LOW_OVERLAP_RANGE}
MAX_POINTS = 60_000
MAX_ATTEMPTS = 60
# a low-overlap pair is rejected far more often (its overlap window is narrow; object views that share little
# surface are often unidentifiable, and those skip the rest of their scene's attempts)
MAX_ATTEMPTS_OF_KIND = {"low_overlap": 400}
ATTEMPTS_PER_SCENE = 4
CSV_COLUMNS = ("case_id", "domain", "source", "target", "T_target_source", "gt_kind", "success_rte",
               "success_rre_deg", "note")


@dataclass(frozen=True, eq=False)
class SyntheticPair:
    """source (N, 3) and target (M, 3) float64, each in its own cloud frame; T_target_source (4, 4)
    maps source into target exactly; overlap: share of source points near the target after GT
    alignment (see module doc); meta: sensors, seed, scene kind and seed, poses, point caps."""

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    domain: str
    overlap: float
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Capture:
    points: np.ndarray  # (N, 3) in the cloud frame
    T_world_cloud: np.ndarray  # (4, 4)
    sensor: str


@dataclass(frozen=True)
class _Settings:
    noise: bool
    resolution: float  # ray-count factor for every sensor (1.0 = the documented defaults)


# --------------------------------------------------------------------------- overlap


def overlap_radius(target: np.ndarray, rng: np.random.Generator | None = None) -> float:
    """2 * max(bootstrap voxel of the target, median nearest-neighbour spacing of the target), metres."""
    rng = np.random.default_rng(0) if rng is None else rng
    voxel = voxel_size_from_shape(analyse_shape(target, 0.1, rng, name="target"), BootstrapConfig())
    queries = target[rng.choice(len(target), size=min(2000, len(target)), replace=False)]
    spacing = float(np.median(cKDTree(target).query(queries, k=2)[0][:, 1]))
    return 2.0 * max(voxel, spacing)


def overlap_fraction(source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
                     radius: float | None = None) -> float:
    """Share of source points (N, 3) within ``radius`` of a target point (M, 3) after mapping
    them by T_target_source; radius defaults to ``overlap_radius(target)``."""
    radius = overlap_radius(target) if radius is None else radius
    mapped = transform_points(T_target_source, source)
    distance, _ = cKDTree(target).query(mapped, k=1, distance_upper_bound=radius)
    return float(np.mean(np.isfinite(distance)))


# --------------------------------------------------------------------------- poses


def body_rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """World rotation (3, 3) of a body frame (x forward, y left, z up); positive pitch looks up."""
    return rotation_z(yaw) @ rotation_y(-pitch) @ rotation_x(roll)


def _inside_solid(scene, position: np.ndarray) -> bool:
    """True if rays from ``position`` mostly hit triangles from behind (primitives face outward)."""
    golden = np.pi * (3 - np.sqrt(5))
    k = np.arange(14) + 0.5
    z = 1 - 2 * k / 14
    d = np.stack([np.sqrt(1 - z * z) * np.cos(golden * k), np.sqrt(1 - z * z) * np.sin(golden * k), z], 1)
    rays = np.hstack([np.broadcast_to(position, d.shape), d]).astype(np.float32)
    answer = scene.cast_rays(S.o3d.core.Tensor(rays))
    hit = np.isfinite(answer["t_hit"].numpy())
    back = np.einsum("ij,ij->i", answer["primitive_normals"].numpy(), d) > 0
    return bool(hit.any() and back[hit].mean() >= 0.5)


def is_free(scene, position: np.ndarray, clearance: float) -> bool:
    """A sensor may stand at ``position`` (3,): at least ``clearance`` from any surface and not inside a solid."""
    p = np.asarray(position, dtype=np.float32)[None]
    if float(scene.compute_distance(S.o3d.core.Tensor(p)).numpy()[0]) < clearance:
        return False
    return not _inside_solid(scene, np.asarray(position, dtype=np.float64))


def _stand_point(scene_info: Scene, rng: np.random.Generator, height: float) -> np.ndarray:
    xy = rng.uniform(scene_info.stand_min, scene_info.stand_max)
    return np.array([xy[0], xy[1], float(scene_info.floor_height(xy[0])) + height])


def _clip_stand(scene_info: Scene, xy: np.ndarray, height: float) -> np.ndarray:
    xy = np.clip(xy, scene_info.stand_min, scene_info.stand_max)
    return np.array([xy[0], xy[1], float(scene_info.floor_height(xy[0])) + height])


def _road_pitch(scene_info: Scene, x: float, heading: float) -> float:
    """Pitch of a vehicle on the road at x driving with this heading (follows the road slope)."""
    dz = float(scene_info.floor_height(x + 1.0) - scene_info.floor_height(x - 1.0)) / 2.0
    return float(np.arctan(dz * np.cos(heading)))


# --------------------------------------------------------------------------- sensors at a resolution


def _scaled_lidar(lidar: S.SpinningLidar, settings: _Settings, **changes) -> S.SpinningLidar:
    columns = max(64, int(round(lidar.columns * settings.resolution)))
    return dataclasses.replace(lidar, columns=columns, noise=settings.noise, **changes)


def _scaled_solid_state(lidar: S.SolidStateLidar, settings: _Settings, **changes) -> S.SolidStateLidar:
    return dataclasses.replace(lidar, points=max(2000, int(round(lidar.points * settings.resolution))),
                               noise=settings.noise, **changes)


def _pixels(width: int, height: int, settings: _Settings) -> dict:
    f = np.sqrt(settings.resolution)
    return {"width": max(16, int(round(width * f))), "height": max(16, int(round(height * f)))}


def _pick(rng: np.random.Generator, options: dict):
    names = list(options)
    p = np.array([options[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _scan(sensor, scene, T_world_sensor: np.ndarray, rng: np.random.Generator,
          T_cloud_sensor: np.ndarray | None = None) -> _Capture:
    """Scan and express the points in the cloud frame (the sensor frame unless T_cloud_sensor is given)."""
    points = sensor.scan(scene, T_world_sensor, rng)
    if T_cloud_sensor is None:
        return _Capture(points, T_world_sensor, sensor.name)
    return _Capture(transform_points(T_cloud_sensor, points), T_world_sensor @ invert_transform(T_cloud_sensor),
                    sensor.name)


# --------------------------------------------------------------------------- kinds


def _rgbd(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Two fused depth-camera fragments in a room, 0-2 m apart, any change of heading."""
    return _fragments(info, scene, rng, settings, (0.0, 2.0), lambda: (
        rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else rng.normal(0, np.radians(35))))


def _fragments(info: Scene, scene, rng: np.random.Generator, settings: _Settings, step_range: tuple[float, float],
               turn: Callable[[], float]):
    """Two fused depth-camera fragments (five views each) in a room, their starts ``step_range`` metres apart
    (uniform), the second's heading turned by ``turn()`` radians from the first's."""
    camera = S.DepthCamera(noise=settings.noise, noise_k=rng.uniform(0.0015, 0.003), **_pixels(320, 240, settings))
    top = min(1.8, info.ceiling - 0.4)

    def camera_pose(position: np.ndarray, yaw: float) -> np.ndarray:
        R = body_rotation(yaw, np.radians(rng.uniform(-35, 5)), np.radians(rng.normal(0, 3))) @ S.R_BODY_OPTICAL
        return make_transform(R, position)

    start_src = _stand_point(info, rng, rng.uniform(1.0, top))
    yaw_src = rng.uniform(0, 2 * np.pi)
    step = rng.normal(size=2)
    step *= rng.uniform(*step_range) / np.linalg.norm(step)
    start_tgt = _clip_stand(info, start_src[:2] + step, rng.uniform(1.0, top))
    yaw_tgt = yaw_src + turn()
    views = []
    for start, yaw in ((start_src, yaw_src), (start_tgt, yaw_tgt)):
        trajectory = S.short_trajectory(camera_pose(start, yaw), rng, num_views=5,
                                        path_length=rng.uniform(0.4, 1.0), max_turn_deg=40.0)
        if not all(is_free(scene, T[:3, 3], 0.25) for T in trajectory):
            return None
        views.append(trajectory)
    captures = [_Capture(S.fused_views(camera, scene, v, rng, voxel=0.01), v[0], camera.name) for v in views]
    return captures[0], captures[1], "room"


_TILT_MOUNT = make_transform(rotation_x(np.pi / 2), np.zeros(3))  # nodding laser: spin axis horizontal


def _indoor_lidar(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Spinning LiDAR (robot height) or a nodding 2D laser (points in its level base frame), 0.5-4 m apart."""
    name = _pick(rng, {"VLP-16": 0.35, "HDL-32": 0.2, "OS-128": 0.15, "tilting-2D-laser": 0.3})
    lidar = _scaled_lidar(S.SPINNING_PRESETS[name], settings, min_range=0.3, max_range=30.0)
    tilting = name == "tilting-2D-laser"
    top = min(1.9, info.ceiling - 0.4)
    position_src = _stand_point(info, rng, rng.uniform(0.4, top))
    step = rng.normal(size=2)
    step *= rng.uniform(0.5, 4.0) / np.linalg.norm(step)
    position_tgt = _clip_stand(info, position_src[:2] + step, rng.uniform(0.4, top))
    captures = []
    for position in (position_src, position_tgt):
        if not is_free(scene, position, 0.3):
            return None
        # level platform with sub-degree tilt
        T_world_base = make_transform(body_rotation(rng.uniform(0, 2 * np.pi), np.radians(rng.normal(0, 0.5)),
                                                    np.radians(rng.normal(0, 0.5))), position)
        if tilting:
            captures.append(_scan(lidar, scene, T_world_base @ _TILT_MOUNT, rng, T_cloud_sensor=_TILT_MOUNT))
        else:
            captures.append(_scan(lidar, scene, T_world_base, rng))
    return captures[0], captures[1], "room"


def _vehicle_pose(info: Scene, rng: np.random.Generator, xy: np.ndarray, heading: float) -> np.ndarray:
    """T_world_vehicle (4, 4): on the road surface at xy, yawed by heading, pitched with the road."""
    position = _clip_stand(info, xy, 0.0)
    R = body_rotation(heading, _road_pitch(info, position[0], heading), np.radians(rng.normal(0, 0.3)))
    return make_transform(R, position)


def _outdoor_lidar(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Spinning LiDAR on a car roof (1.7-2.0 m), scans 2-15 m apart along the road with a small yaw;
    one in five is a revisit from the other direction / another lane."""
    name = _pick(rng, {"VLP-16": 0.2, "HDL-32": 0.25, "HDL-64": 0.35, "OS-128": 0.2})
    lidar = _scaled_lidar(S.SPINNING_PRESETS[name], settings, max_range=rng.uniform(80.0, 120.0))
    mount = make_transform(np.eye(3), [rng.uniform(-0.5, 0.5), 0.0, rng.uniform(1.7, 2.0)])
    heading_src = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, np.radians(3))
    xy_src = rng.uniform(info.stand_min, info.stand_max)
    distance = rng.uniform(2.0, 15.0) * (1 if rng.random() < 0.5 else -1)
    revisit = rng.random() < 0.2
    if revisit:
        heading_tgt = heading_src + np.pi + rng.normal(0, np.radians(15)) if rng.random() < 0.7 \
            else rng.uniform(0, 2 * np.pi)
        xy_tgt = np.array([xy_src[0] + distance, rng.uniform(info.stand_min[1], info.stand_max[1])])
    else:
        heading_tgt = heading_src + rng.normal(0, np.radians(5))
        xy_tgt = xy_src + np.array([distance, rng.normal(0, 0.3)])
    captures = []
    for xy, heading in ((xy_src, heading_src), (xy_tgt, heading_tgt)):
        T_world_sensor = _vehicle_pose(info, rng, xy, heading) @ mount
        if not is_free(scene, T_world_sensor[:3, 3], 0.5):
            return None
        captures.append(_scan(lidar, scene, T_world_sensor, rng))
    return captures[0], captures[1], "street"


def _solid_state(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Livox-like limited-FOV LiDAR; the second scan is yawed by 10-40 deg (Mid-40: 10-25) and moved a little."""
    name = _pick(rng, {"Livox-Avia": 0.6, "Livox-Mid-40": 0.4})
    max_yaw = 40.0 if name == "Livox-Avia" else 25.0
    yaw_change = np.radians(rng.uniform(10.0, max_yaw)) * (1 if rng.random() < 0.5 else -1)
    if info.kind == "street":
        lidar = _scaled_solid_state(S.SOLID_STATE_PRESETS[name], settings)
        heading = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, np.radians(10))
        height = rng.uniform(1.5, 2.0)
        position = _stand_point(info, rng, height)
        move = rng.uniform(0.0, 3.0) * np.array([np.cos(heading), np.sin(heading)])
        pitch = np.radians(rng.normal(0, 3))
    else:
        lidar = _scaled_solid_state(S.SOLID_STATE_PRESETS[name], settings, min_range=0.3, max_range=30.0)
        heading = rng.uniform(0, 2 * np.pi)
        height = rng.uniform(0.5, min(1.8, info.ceiling - 0.4))
        position = _stand_point(info, rng, height)
        move = rng.normal(size=2)
        move *= rng.uniform(0.0, 1.0) / np.linalg.norm(move)
        pitch = np.radians(rng.uniform(-20, 10))
    position_tgt = _clip_stand(info, position[:2] + move, height + rng.normal(0, 0.05))
    captures = []
    for p, yaw in ((position, heading), (position_tgt, heading + yaw_change)):
        if not is_free(scene, p, 0.3):
            return None
        T = make_transform(body_rotation(yaw, pitch + np.radians(rng.normal(0, 1)), np.radians(rng.normal(0, 1))), p)
        captures.append(_scan(lidar, scene, T, rng))
    return captures[0], captures[1], info.kind


def object_scanner(info: Scene, rng: np.random.Generator, settings: _Settings) -> tuple[S.ObjectScanner, float]:
    """A turntable laser scanner framing the object and its distance from it (also used by scan_sets)."""
    size = info.size
    distance = max(rng.uniform(0.5, 1.0), 1.3 * size)
    fov = float(np.clip(np.degrees(2 * np.arctan(0.75 * size / distance)), 5.0, 60.0))
    scanner = S.ObjectScanner(fov_deg=fov, baseline=0.15 * distance, range_sigma=rng.uniform(0.0005, 0.001),
                              noise=settings.noise, **_pixels(256, 256, settings))
    return scanner, distance


def _object(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Turntable laser scans of one object from two table angles 30-120 deg apart."""
    return _turntable(info, scene, rng, settings, (30.0, 120.0))


def _turntable(info: Scene, scene, rng: np.random.Generator, settings: _Settings, turn_range: tuple[float, float]):
    """Turntable laser scans of one object from two table angles ``turn_range`` degrees apart (either way)."""
    scanner, distance = object_scanner(info, rng, settings)
    start = rng.uniform(0, 360)
    turn = rng.uniform(*turn_range) * (1 if rng.random() < 0.5 else -1)
    elevation = rng.uniform(-10.0, 40.0)
    poses = S.turntable_poses(distance, elevation, [start, start + turn])
    captures = [_scan(scanner, scene, T, rng) for T in poses]
    return captures[0], captures[1], "object"


def _low_overlap(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """3DLoMatch-like: two views sharing little surface (the pair's overlap is kept in LOW_OVERLAP_RANGE): in a
    room, two fused depth-camera fragments 1-3 m apart turned 50-130 deg either way; of an object, two turntable
    scans 110-170 deg apart."""
    if info.kind == "object":
        return _turntable(info, scene, rng, settings, (110.0, 170.0))
    return _fragments(info, scene, rng, settings, (1.0, 3.0), lambda: (
        np.radians(rng.uniform(50.0, 130.0)) * (1 if rng.random() < 0.5 else -1)))


def _hetero(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """Two different LiDARs on one car at one time: a level top spinning LiDAR and either a side
    blind-spot spinning LiDAR tilted 30-60 deg outward, or a front solid-state LiDAR."""
    heading = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, np.radians(3))
    T_world_vehicle = _vehicle_pose(info, rng, rng.uniform(info.stand_min, info.stand_max), heading)
    top_name = _pick(rng, {"HDL-64": 0.5, "OS-128": 0.3, "HDL-32": 0.2})
    top = _scaled_lidar(S.SPINNING_PRESETS[top_name], settings)
    T_vehicle_top = make_transform(body_rotation(rng.normal(0, np.radians(2))), [0.0, 0.0, rng.uniform(1.8, 2.0)])
    if rng.random() < 0.6:
        side = 1 if rng.random() < 0.5 else -1
        other = _scaled_lidar(S.SPINNING_PRESETS[_pick(rng, {"VLP-16": 0.6, "HDL-32": 0.4})], settings)
        tilt = np.radians(rng.uniform(30.0, 60.0))
        R = rotation_x(-side * tilt) @ rotation_z(side * np.radians(rng.uniform(60.0, 120.0)))
        offset = [rng.uniform(0.5, 1.5), side * rng.uniform(0.85, 1.0), rng.uniform(1.2, 1.7)]
        T_vehicle_other = make_transform(R, offset)
    else:
        other = _scaled_solid_state(S.SOLID_STATE_PRESETS[_pick(rng, {"Livox-Avia": 0.6, "Livox-Mid-40": 0.4})],
                                    settings, min_range=0.5)
        if rng.random() < 0.6:
            yaw = rng.normal(0, np.radians(15))  # looking ahead
        else:
            yaw = rng.choice([-1, 1]) * np.radians(rng.uniform(45, 90))  # looking to a side
        T_vehicle_other = make_transform(body_rotation(yaw, -np.radians(rng.uniform(0, 10))),
                                         [rng.uniform(1.5, 2.2), rng.uniform(-0.6, 0.6), rng.uniform(0.6, 1.6)])
    captures = []
    for sensor, T_vehicle_sensor in ((top, T_vehicle_top), (other, T_vehicle_other)):
        T_world_sensor = T_world_vehicle @ T_vehicle_sensor
        if not is_free(scene, T_world_sensor[:3, 3], 0.4):
            return None
        captures.append(_scan(sensor, scene, T_world_sensor, rng))
    if rng.random() < 0.5:
        captures.reverse()
    return captures[0], captures[1], "street"


def _vehicle_body(T_world_vehicle: np.ndarray, length: float, width: float, height: float, clearance: float):
    """The car body as a closed box mesh (world frame): x forward, centred on the vehicle frame."""
    body = S.o3d.geometry.TriangleMesh.create_box(length, width, height - clearance)
    body.translate((-length / 2, -width / 2, clearance))
    return body.transform(T_world_vehicle)


def _rig(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """A multi-LiDAR rig at one instant: the level top LiDAR and a near-field blind-spot LiDAR (QT-64: 104 deg
    vertical field) at a corner of the car body, facing out and tilted 0-20 deg down; the body is in the
    scene, so the near-field scan holds a dense shell of returns from the car itself."""
    heading = (0.0 if rng.random() < 0.5 else np.pi) + rng.normal(0, np.radians(3))
    T_world_vehicle = _vehicle_pose(info, rng, rng.uniform(info.stand_min, info.stand_max), heading)
    length, width, height = rng.uniform(4.3, 4.9), rng.uniform(1.75, 1.95), rng.uniform(1.4, 1.7)
    body_meta = {"T_world_vehicle": T_world_vehicle.tolist(), "size": [length, width, height], "clearance": 0.25}
    top = _scaled_lidar(S.SPINNING_PRESETS[_pick(rng, {"HDL-64": 0.5, "OS-128": 0.3, "HDL-32": 0.2})], settings,
                        min_range=RIG_TOP_MIN_RANGE)
    T_vehicle_top = make_transform(body_rotation(rng.normal(0, np.radians(2))), [0.0, 0.0, height + rng.uniform(0.25, 0.4)])
    front, side = rng.choice([-1.0, 1.0]), rng.choice([-1.0, 1.0])
    corner = [front * (length / 2 - rng.uniform(0.2, 0.5)), side * (width / 2 + 0.05), rng.uniform(0.7, 1.2)]
    facing = side * np.radians(90.0) + front * np.radians(rng.uniform(0.0, 45.0)) * side
    R = body_rotation(facing, -np.radians(rng.uniform(0.0, 20.0)), np.radians(rng.normal(0, 2)))
    near = _scaled_lidar(S.QT64, settings)
    poses = {top: T_world_vehicle @ T_vehicle_top, near: T_world_vehicle @ make_transform(R, corner)}
    if not all(is_free(scene, T[:3, 3], 0.3) for T in poses.values()):  # the street's own surfaces
        return None
    # the ray-casting scene with the body is built only for a pose that passed (it draws nothing)
    body = _vehicle_body(T_world_vehicle, length, width, height, clearance=body_meta["clearance"])
    rig_scene = S.MeshRaycastingScene(info.mesh + body)
    captures = [_scan(sensor, rig_scene, T, rng) for sensor, T in poses.items()]
    if rng.random() < 0.5:
        captures.reverse()
    return captures[0], captures[1], "street", {"vehicle_body": body_meta}


def _handheld(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """A handheld spinning LiDAR (Ouster-like) carried at 1.1-1.6 m and held tilted 5-20 deg about a random
    horizontal axis, differently at each of two stops 1-5 m apart (a room or a street)."""
    lidar = _scaled_lidar(S.SPINNING_PRESETS[_pick(rng, {"OS-128": 0.6, "VLP-16": 0.2, "HDL-32": 0.2})], settings,
                          min_range=0.3, max_range=60.0 if info.kind == "street" else 30.0)
    height = rng.uniform(1.1, min(1.6, info.ceiling - 0.5))
    position = _stand_point(info, rng, height)
    step = rng.normal(size=2)
    step *= rng.uniform(1.0, 5.0) / np.linalg.norm(step)
    positions = (position, _clip_stand(info, position[:2] + step, height + rng.normal(0, 0.1)))
    captures = []
    heading = rng.uniform(0, 2 * np.pi)
    for p in positions:
        if not is_free(scene, p, 0.3):
            return None
        tilt, direction = np.radians(rng.uniform(5.0, 20.0)), rng.uniform(0, 2 * np.pi)
        R = body_rotation(heading + rng.normal(0, np.radians(30)), tilt * np.cos(direction), tilt * np.sin(direction))
        captures.append(_scan(lidar, scene, make_transform(R, p), rng))
    return captures[0], captures[1], info.kind


def sample_surface(mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` points (count, 3) uniform on a triangle mesh's surface (area-weighted triangles, uniform
    barycentric coordinates), drawn from ``rng`` (Open3D's own sampler does not take a seed)."""
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    chosen = rng.choice(len(area), size=count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[chosen] + u[:, None] * (b - a)[chosen] + v[:, None] * (c - a)[chosen]


def _cad(info: Scene, scene, rng: np.random.Generator, settings: _Settings):
    """ModelNet-style CAD samples: two independent samplings of the object's whole surface, 500-5,000 points
    each (times the resolution), each cut by a random plane to its 60-90 % nearer one side (partial, as in
    the partial-to-partial ModelNet protocol); no sensor, so no view point."""
    captures = []
    centre = np.asarray(info.mesh.get_axis_aligned_bounding_box().get_center())
    for _ in range(2):
        count = max(200, int(round(rng.uniform(500, 5000) * settings.resolution)))
        points = sample_surface(info.mesh, int(count / rng.uniform(0.6, 0.9)), rng)
        normal = random_rotation(rng)[:, 0]
        keep = np.argsort((points - centre) @ normal)[:count]
        points = points[np.sort(keep)]
        if settings.noise:
            points = points + rng.normal(0, 0.002 * info.size, points.shape)
        T_world_cloud = make_transform(np.eye(3), centre)
        captures.append(_Capture(points - centre, T_world_cloud, "CAD surface sample"))
    return captures[0], captures[1], "object"


_KIND_BUILDERS: dict[str, tuple[Callable, Callable[[np.random.Generator], str]]] = {
    "rgbd": (_rgbd, lambda rng: "room"),
    "indoor_lidar": (_indoor_lidar, lambda rng: "room"),
    "outdoor_lidar": (_outdoor_lidar, lambda rng: "street"),
    "solid_state": (_solid_state, lambda rng: "street" if rng.random() < 0.6 else "room"),
    "object": (_object, lambda rng: "object"),
    "hetero": (_hetero, lambda rng: "street"),
    "rig": (_rig, lambda rng: "street"),
    "handheld": (_handheld, lambda rng: "street" if rng.random() < 0.5 else "room"),
    "cad": (_cad, lambda rng: "object"),
    "low_overlap": (_low_overlap, lambda rng: "room" if rng.random() < 0.5 else "object"),
}
_FULL_ROTATION_KINDS = ("rgbd", "object", "cad", "low_overlap")  # mode A data: any orientation; LiDAR kinds keep gravity


# --------------------------------------------------------------------------- pairs


def _cap(points: np.ndarray, max_points: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= max_points:
        return points
    return points[np.sort(rng.choice(len(points), size=max_points, replace=False))]


def _source_rotation(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Random re-orientation M (4, 4) of the whole source frame (half of the pairs): SO(3) or yaw only."""
    if rng.random() < 0.5:
        return np.eye(4)
    R = random_rotation(rng) if kind in _FULL_ROTATION_KINDS else rotation_z(rng.uniform(0, 2 * np.pi))
    return make_transform(R, np.zeros(3))


def scene_seed(seed: int, kind: str, attempt: int) -> list[int]:
    """The seed sequence of the scene used by a given attempt (shared by ATTEMPTS_PER_SCENE attempts)."""
    return [int(seed), _KIND_CODES[kind], attempt // ATTEMPTS_PER_SCENE]


def pair_scene(pair: SyntheticPair) -> Scene:
    """Rebuild the scene a pair was scanned in (for checks against the exact surface)."""
    rng = np.random.default_rng(pair.meta["scene_seed"])
    scene_kind = _KIND_BUILDERS[pair.meta["kind"]][1](rng)
    info = make_scene(scene_kind, rng)
    body = pair.meta.get("vehicle_body")
    if body is None:
        return info
    return dataclasses.replace(info, mesh=info.mesh + _vehicle_body(np.asarray(body["T_world_vehicle"]), *body["size"],
                                                                     clearance=body["clearance"]))


def resolve_kind(seed: int, kind: str | None) -> str:
    """``kind`` checked, or (None) the kind PAIR_KINDS[seed % len(PAIR_KINDS)] so consecutive seeds cycle through all."""
    if kind is None:
        return PAIR_KINDS[int(seed) % len(PAIR_KINDS)]
    if kind not in _KIND_BUILDERS:
        raise ConfigError(f"synthetic pair kind {kind!r} is unknown; choose one of {', '.join(SET_KINDS)}")
    return kind


def pair_domain(kind: str, scene_kind: str) -> str:
    """The domain of a pair of ``kind`` scanned in a ``scene_kind`` scene: DOMAINS[kind], the low-overlap kind's
    with its scene ("synthetic_low_overlap_rgbd" in a room, "_object" of an object: the peers' voxel differs)."""
    if kind != "low_overlap":
        return DOMAINS[kind]
    return f"{DOMAINS[kind]}_{'object' if scene_kind == 'object' else 'rgbd'}"


def make_pair(seed: int, kind: str | None = None, *, noise: bool = True, resolution: float = 1.0,
              max_points: int = MAX_POINTS, identifiable_only: bool = False) -> SyntheticPair:
    """One overlapping pair with exact GT, deterministic for (seed, kind, noise, resolution, max_points,
    identifiable_only).

    kind: one of SET_KINDS (None: chosen from the seed among PAIR_KINDS). noise=False removes range/depth
    noise so points lie on the mesh. resolution scales every sensor's ray count (tests
    use ~0.2-0.3). Clouds are randomly subsampled to at most ``max_points``. identifiable_only: a pair of an
    object scene whose true pose the data cannot tell from a symmetric one (``identifiability.identifiability``)
    is redrawn, from the next scene (the next block of ATTEMPTS_PER_SCENE attempts: the same object would
    likely be as symmetric from another view); ``meta["identifiability"]`` holds the verdict of the pair kept.
    """
    kind = resolve_kind(seed, kind)
    if not resolution > 0:
        raise ConfigError(f"make_pair resolution must be positive, got {resolution!r}")
    if max_points < MIN_POINTS:
        raise ConfigError(f"make_pair max_points must be at least {MIN_POINTS}, got {max_points!r}")
    settings = _Settings(noise=bool(noise), resolution=float(resolution))
    build, scene_kind_of = _KIND_BUILDERS[kind]
    cached: tuple[list[int], Scene, object] | None = None
    rejected = {"pose": 0, "points": 0, "overlap": 0, **({"identifiability": 0} if identifiable_only else {})}
    low, high = OVERLAP_RANGE_OF_KIND.get(kind, (MIN_OVERLAP, MAX_OVERLAP))
    next_scene = 0  # attempts below this are skipped (an unidentifiable object's remaining attempts)
    max_attempts = MAX_ATTEMPTS_OF_KIND.get(kind, MAX_ATTEMPTS)
    for attempt in range(max_attempts):
        if attempt < next_scene:
            continue
        seeds = scene_seed(seed, kind, attempt)
        if cached is None or cached[0] != seeds:
            scene_rng = np.random.default_rng(seeds)
            info = make_scene(scene_kind_of(scene_rng), scene_rng)
            cached = (seeds, info, info.raycasting_scene())
        _, info, scene = cached
        rng = np.random.default_rng([int(seed), _KIND_CODES[kind], attempt, 1])
        built = build(info, scene, rng, settings)
        if built is None:
            rejected["pose"] += 1
            continue
        source, target, scene_kind, *extra = built  # extra: meta of the builder's own (the rig's car body)
        raw_counts = (len(source.points), len(target.points))
        source_points = _cap(source.points, max_points, rng)
        target_points = _cap(target.points, max_points, rng)
        if min(len(source_points), len(target_points)) < MIN_POINTS_OF_KIND.get(kind, MIN_POINTS):
            rejected["points"] += 1
            continue
        M = _source_rotation(kind, rng)
        source_points = transform_points(M, source_points)
        T_world_source = source.T_world_cloud @ invert_transform(M)
        T_target_source = invert_transform(target.T_world_cloud) @ T_world_source
        radius = overlap_radius(target_points, rng)
        overlap = overlap_fraction(source_points, target_points, T_target_source, radius)
        if not low <= overlap <= high:
            rejected["overlap"] += 1
            continue
        verdict = _object_identifiability(info, source_points, target_points, T_target_source, target.T_world_cloud,
                                          radius) if identifiable_only and info.kind == "object" else None
        if verdict is not None and not verdict.identifiable:
            rejected["identifiability"] += 1
            next_scene = (attempt // ATTEMPTS_PER_SCENE + 1) * ATTEMPTS_PER_SCENE
            continue
        meta = {
            "seed": int(seed),
            "kind": kind,
            "scene_kind": scene_kind,
            "scene_seed": seeds,
            "attempt": attempt,
            "rejected": rejected,
            "source_sensor": source.sensor,
            "target_sensor": target.sensor,
            "noise": settings.noise,
            "resolution": settings.resolution,
            "max_points": int(max_points),
            "raw_points": [int(c) for c in raw_counts],
            "overlap_radius": radius,
            "source_rotation": M.tolist(),
            "T_world_source": T_world_source.tolist(),
            "T_world_target": target.T_world_cloud.tolist(),
            **(extra[0] if extra else {}),
            **({} if verdict is None else {"identifiability": verdict.to_dict()}),
        }
        return SyntheticPair(source_points, np.array(target_points, dtype=np.float64), T_target_source,
                             pair_domain(kind, scene_kind), overlap, meta)
    raise RuntimeError(f"make_pair(seed={seed}, kind={kind!r}): no acceptable pair in {max_attempts} attempts "
                       f"(rejected: {rejected})")


# --------------------------------------------------------------------------- identifiability


IDENTIFIABILITY_SURFACE_POINTS = 20_000  # mesh surface samples the object's centre and axes are read from


def _object_identifiability(info: Scene, source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray,
                            T_world_target: np.ndarray, radius: float) -> Identifiability:
    """``identifiability.identifiability`` of an object pair: the object's centre and principal axes from its mesh
    (an even surface sample, its own fixed stream), in the target frame; the voxel half the overlap radius."""
    surface = sample_surface(info.mesh, IDENTIFIABILITY_SURFACE_POINTS, np.random.default_rng(0))
    centre, axes = object_axes(transform_points(invert_transform(T_world_target), surface))
    return identifiability(source, target, T_target_source, centre, axes, 0.5 * radius)


def pair_identifiability(pair: SyntheticPair) -> Identifiability | None:
    """The identifiability oracle's verdict on a simulated pair of an object scene; None for rooms and streets."""
    info = pair_scene(pair)
    if info.kind != "object":
        return None
    return _object_identifiability(info, pair.source, pair.target, pair.T_target_source,
                                   np.asarray(pair.meta["T_world_target"]), float(pair.meta["overlap_radius"]))


# --------------------------------------------------------------------------- writing a data set


def success_thresholds(pair: SyntheticPair) -> tuple[float, float]:
    """(RTE metres, RRE degrees) by the usual protocol: RGB-D 0.3 / 15, LiDAR 2 / 5,
    objects 5 % of the target's bounding-box diagonal / 15 (low-overlap pairs: by their scene)."""
    low_overlap_object = pair.meta["kind"] == "low_overlap" and pair.meta["scene_kind"] == "object"
    if pair.meta["kind"] in ("rgbd", "low_overlap") and not low_overlap_object:
        return 0.3, 15.0
    if pair.meta["kind"] in ("object", "cad") or low_overlap_object:
        diagonal = float(np.linalg.norm(pair.target.max(axis=0) - pair.target.min(axis=0)))
        return 0.05 * diagonal, 15.0
    return 2.0, 5.0


def _format_transform(T: np.ndarray) -> str:
    return " ".join(f"{value:.12g}" for value in np.asarray(T, dtype=np.float64).ravel())


def _note(pair: SyntheticPair) -> str:
    m = pair.meta
    return (f"synthetic {m['scene_kind']} scene, {m['source_sensor']} -> {m['target_sensor']}, "
            f"overlap {pair.overlap:.3f}, seed {m['seed']}, points {len(pair.source)}/{len(pair.target)} "
            f"(raw {m['raw_points'][0]}/{m['raw_points'][1]}, cap {m['max_points']})")


def _case_row(case_id: str, pair: SyntheticPair) -> dict:
    rte, rre = success_thresholds(pair)
    return {
        "case_id": case_id,
        "domain": pair.domain,
        "source": f"clouds/{case_id}/source.ply",
        "target": f"clouds/{case_id}/target.ply",
        "T_target_source": _format_transform(pair.T_target_source),
        "gt_kind": "synthetic_exact",
        "success_rte": f"{rte:.6g}",
        "success_rre_deg": f"{rre:g}",
        "note": _note(pair),
    }


def case_seed(seed: int, index: int) -> int:
    """Seed of case ``index`` of a data set made with ``seed`` (independent streams per case)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


def set_cases(n: int, kinds: Iterable[str] | None = None) -> list[tuple[str, int]]:
    """(kind, seed index) of each of the n cases of a set: the kinds take turns in order (default SET_KINDS).
    The seed index of a kind's k-th case is what it was in the same set without the low-overlap kind
    (k * (kinds other than it) + its place among them), so adding that kind leaves the other pairs as they were;
    the low-overlap kind's k-th case has seed index k (its own streams: its kind code differs)."""
    kinds = [resolve_kind(0, k) for k in (kinds or SET_KINDS)]
    others = [k for k in kinds if k != "low_overlap"]
    cases = []
    for index in range(n):
        place, turn = index % len(kinds), index // len(kinds)
        kind = kinds[place]
        seed_index = turn if kind == "low_overlap" else \
            turn * len(others) + sum(1 for k in kinds[:place] if k != "low_overlap")
        cases.append((kind, seed_index))
    return cases


def write_pairs(out_dir: Path, n: int, seed: int = 0, kinds: Iterable[str] | None = None,
                progress: bool = True, *, resolution: float = 1.0, max_points: int = MAX_POINTS) -> Path:
    """Write n pairs as ``clouds/<case_id>/source.ply|target.ply`` (float64 binary PLY) plus
    ``pairs.csv`` (the format of the shared evaluation data, gt_kind "synthetic_exact"; the note states each
    pair's overlap, ``case.json`` holds it with the pair's meta); kinds take turns in order (``set_cases``).
    Object pairs whose true pose cannot be told from the data are redrawn (``make_pair(identifiable_only=True)``).
    Resumable: a case folder with its ``case.json`` (written last) is kept as it is. Returns the CSV path."""
    from ..io import atomic_write, write_points

    if n < 0:
        raise ConfigError(f"write_pairs n must be >= 0, got {n!r}")
    cases = set_cases(n, kinds)
    out_dir = Path(out_dir)
    (out_dir / "clouds").mkdir(parents=True, exist_ok=True)
    rows = []

    def one_case(index: int) -> dict:
        kind, seed_index = cases[index]
        case_id = f"synth_s{seed}_{seed_index:05d}_{kind}"
        folder = out_dir / "clouds" / case_id
        record = folder / "case.json"
        if record.exists() and (folder / "source.ply").exists() and (folder / "target.ply").exists():
            return json.loads(record.read_text())["row"]
        pair = make_pair(case_seed(seed, seed_index), kind, resolution=resolution, max_points=max_points,
                         identifiable_only=True)
        folder.mkdir(parents=True, exist_ok=True)
        write_points(folder / "source.ply", pair.source, dtype=np.float64)
        write_points(folder / "target.ply", pair.target, dtype=np.float64)
        row = _case_row(case_id, pair)
        atomic_write(record, json.dumps({"row": row, "overlap": pair.overlap, "meta": pair.meta}))
        return row

    if progress:
        from rich.progress import Progress

        with Progress() as bar:
            task = bar.add_task("synthetic pairs", total=n)
            for index in range(n):
                rows.append(one_case(index))
                bar.advance(task)
    else:
        rows = [one_case(index) for index in range(n)]

    csv_path = out_dir / "pairs.csv"
    buffer = StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(csv_path, buffer.getvalue())
    return csv_path
