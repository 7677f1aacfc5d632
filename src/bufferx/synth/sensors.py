"""Simulated range sensors: ray casting against an ``open3d.t.geometry.RaycastingScene``.

Each sensor is a small frozen dataclass with
``scan(scene, T_world_sensor (4, 4), rng) -> (N, 3) float64 points in the sensor frame``.
``noise=False`` switches off range noise (dropouts stay: they only remove points), so
the returned points lie exactly on the mesh up to float32 ray-casting precision.

Sensor frames: LiDARs use x forward, y left, z up. Cameras (``DepthCamera``,
``ObjectScanner``) use the optical frame: z forward, x right, y down.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from ..errors import ConfigError, require
from ..geometry import invert_transform, rotation_z, transform_points

o3d = require("open3d", "synth", "simulated sensors")

# columns of the optical frame written in the body frame (x forward, y left, z up)
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


# --------------------------------------------------------------------------- ray casting


class MeshRaycastingScene(o3d.t.geometry.RaycastingScene):
    """A ``RaycastingScene`` of one triangle mesh that also keeps the float64 triangle planes,
    so ``cast`` can re-intersect each hit with its triangle's plane in float64: Embree's
    float32 ranges are off by up to ~1e-3 m at grazing incidence 30 m away, which would
    spoil "exact" ground truth checks."""

    def __init__(self, mesh: "o3d.geometry.TriangleMesh") -> None:
        super().__init__()
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        triangles = np.asarray(mesh.triangles)
        a, b, c = vertices[triangles[:, 0]], vertices[triangles[:, 1]], vertices[triangles[:, 2]]
        normals = np.cross(b - a, c - a)
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.where(length > 0, length, 1.0)
        self.triangle_normals = normals  # (F, 3) unit, outward
        self.triangle_offsets = np.einsum("ij,ij->i", normals, a)  # (F,) plane: n . x = offset
        self.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))


@dataclass(frozen=True)
class RayHits:
    """Result of casting R rays: range t (R,) (inf where nothing was hit) and cos of incidence (R,)."""

    t: np.ndarray
    cos_incidence: np.ndarray


def cast(scene: "o3d.t.geometry.RaycastingScene", T_world_sensor: np.ndarray, directions: np.ndarray,
         origin_sensor: np.ndarray | None = None) -> RayHits:
    """Cast rays given as unit (R, 3) directions in the sensor frame from the sensor origin
    (or ``origin_sensor`` (3,)), return ranges along them and |cos| of the incidence angle."""
    T = np.asarray(T_world_sensor, dtype=np.float64)
    origin = T[:3, 3] if origin_sensor is None else transform_points(T, np.asarray(origin_sensor)[None])[0]
    directions_world = directions @ T[:3, :3].T
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = directions_world
    answer = scene.cast_rays(o3d.core.Tensor(rays))
    t = answer["t_hit"].numpy().astype(np.float64)
    normals = answer["primitive_normals"].numpy().astype(np.float64)
    cos = np.abs(np.einsum("ij,ij->i", normals, directions_world))
    if isinstance(scene, MeshRaycastingScene):
        t = _refine_ranges(scene, answer["primitive_ids"].numpy(), origin, directions_world, t)
    return RayHits(t=t, cos_incidence=cos)


def _refine_ranges(scene: MeshRaycastingScene, ids: np.ndarray, origin: np.ndarray, directions: np.ndarray,
                   t: np.ndarray) -> np.ndarray:
    """Float64 ray-plane intersection of each hit with its triangle (not at extreme grazing incidence)."""
    hit = np.flatnonzero(np.isfinite(t))
    n = scene.triangle_normals[ids[hit]]
    denominator = np.einsum("ij,ij->i", n, directions[hit])
    exact = np.abs(denominator) > 1e-3
    refined = t.copy()
    rows = hit[exact]
    refined[rows] = (scene.triangle_offsets[ids[rows]] - n[exact] @ origin) / denominator[exact]
    return refined


def _keep_mask(hits: RayHits, min_range: float, max_range: float, dropout: float, rng: np.random.Generator,
               grazing_cos: float = 0.0) -> np.ndarray:
    """Valid returns: in range, not randomly dropped, and (optionally) not at grazing incidence.

    Below ``grazing_cos`` the return probability falls linearly to zero (weak reflection)."""
    keep = np.isfinite(hits.t) & (hits.t >= min_range) & (hits.t <= max_range)
    keep &= rng.random(len(hits.t)) >= dropout
    if grazing_cos > 0:
        keep &= rng.random(len(hits.t)) < np.clip(hits.cos_incidence / grazing_cos, 0.0, 1.0)
    return keep


def _check_positive(name: str, **values: float) -> None:
    for key, value in values.items():
        if not value > 0:
            raise ConfigError(f"{name}.{key} must be positive, got {value!r}")


# --------------------------------------------------------------------------- pinhole helpers


def pinhole_directions(width: int, height: int, fov_h_deg: float, fov_v_deg: float) -> np.ndarray:
    """Unit ray directions (height*width, 3) in the optical frame, row-major from the top-left pixel."""
    fx = (width / 2) / np.tan(np.radians(fov_h_deg) / 2)
    fy = (height / 2) / np.tan(np.radians(fov_v_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u.ravel() - width / 2) / fx, (v.ravel() - height / 2) / fy, np.ones(width * height)], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _hole_mask(rng: np.random.Generator, width: int, height: int, hole_rate: float, cell: int = 16) -> np.ndarray:
    """(height*width,) True where a blob-shaped hole removes pixels (coarse cells, upsampled)."""
    if hole_rate <= 0:
        return np.zeros(width * height, dtype=bool)
    coarse = rng.random((height // cell + 2, width // cell + 2)) < hole_rate
    # random sub-cell shift so holes do not sit on a fixed grid
    dy, dx = rng.integers(0, cell, size=2)
    rows = (np.arange(height) + dy) // cell
    cols = (np.arange(width) + dx) // cell
    return coarse[rows[:, None], cols[None, :]].ravel()


@dataclass(frozen=True)
class DepthCamera:
    """Kinect-like depth camera: pinhole, range 0.3-4.5 m, depth noise sigma = k z^2, holes, dropouts.

    Default 320 x 240 rays (640 x 480 subsampled by 2), fov 58 x 45 deg."""

    width: int = 320
    height: int = 240
    fov_h_deg: float = 58.0
    fov_v_deg: float = 45.0
    min_range: float = 0.3
    max_range: float = 4.5
    noise_k: float = 0.0025  # sigma_z = noise_k * z^2 (z in metres)
    dropout: float = 0.02
    hole_rate: float = 0.03  # share of 16x16-pixel cells that return nothing
    grazing_cos: float = 0.1  # no depth at grazing incidence
    noise: bool = True
    name: str = "depth_camera"

    def __post_init__(self) -> None:
        _check_positive("DepthCamera", width=self.width, height=self.height, fov_h_deg=self.fov_h_deg,
                        fov_v_deg=self.fov_v_deg, max_range=self.max_range)

    @property
    def rays_per_scan(self) -> int:
        return self.width * self.height

    def scan(self, scene, T_world_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One depth image as (N, 3) points in the optical frame (z = depth)."""
        d = pinhole_directions(self.width, self.height, self.fov_h_deg, self.fov_v_deg)
        hits = cast(scene, T_world_sensor, d)
        keep = _keep_mask(hits, self.min_range, self.max_range, self.dropout, rng, self.grazing_cos)
        keep &= ~_hole_mask(rng, self.width, self.height, self.hole_rate)
        t, d = hits.t[keep], d[keep]
        if self.noise:
            z = t * d[:, 2]
            t = t + self.noise_k * z * z * rng.normal(size=len(t)) / d[:, 2]  # noise on depth z, along the ray
        keep_depth = t * d[:, 2] >= self.min_range
        return d[keep_depth] * t[keep_depth, None]


def short_trajectory(T_world_start: np.ndarray, rng: np.random.Generator, num_views: int = 5,
                     path_length: float = 0.8, max_turn_deg: float = 40.0,
                     max_pitch_deg: float = 8.0) -> np.ndarray:
    """Hand-held camera path (num_views, 4, 4) starting at ``T_world_start`` (optical frame):
    a smooth horizontal curve of ``path_length`` metres, heading turning by up to
    ``max_turn_deg`` in total, small pitch wobble. Pose 0 is the start."""
    heading = rng.uniform(0, 2 * np.pi)
    bend = rng.uniform(-1.0, 1.0)
    s = np.linspace(0.0, 1.0, num_views)
    step_dirs = heading + bend * s
    steps = np.stack([np.cos(step_dirs), np.sin(step_dirs), rng.normal(0, 0.1, num_views)], 1)
    steps[0] = 0.0
    steps *= path_length / max(num_views - 1, 1)
    positions = T_world_start[:3, 3] + np.cumsum(steps, axis=0)
    yaws = np.radians(max_turn_deg) * rng.uniform(-1.0, 1.0) * s
    pitches = np.radians(max_pitch_deg) * np.sin(np.pi * s * rng.uniform(0.5, 2.0)) * rng.uniform(-1, 1)
    poses = np.repeat(np.eye(4)[None], num_views, axis=0)
    for i in range(num_views):
        c, sn = np.cos(pitches[i]), np.sin(pitches[i])
        R_pitch = np.array([[1.0, 0, 0], [0, c, -sn], [0, sn, c]])  # about the optical x (right) axis
        poses[i, :3, :3] = rotation_z(yaws[i]) @ T_world_start[:3, :3] @ R_pitch
        poses[i, :3, 3] = positions[i]
    return poses


def voxel_keep_one(points: np.ndarray, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """Indices keeping one random original point per occupied voxel (points stay on the surface,
    unlike centroids). points (N, 3) -> (K,) sorted indices."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]  # one int64 per voxel: fast 1-D unique
    order = rng.permutation(len(points))
    _, first = np.unique(keys[order], return_index=True)
    return np.sort(order[first])


def fused_views(camera: DepthCamera, scene, T_world_views: Sequence[np.ndarray] | np.ndarray,
                rng: np.random.Generator, voxel: float = 0.01) -> np.ndarray:
    """Fuse depth images taken at poses (V, 4, 4) into one fragment in the FIRST view's frame
    (like a 3DMatch fragment), thinned to one point per ``voxel`` cube. -> (N, 3)."""
    T_first_world = invert_transform(np.asarray(T_world_views[0]))
    clouds = [transform_points(T_first_world @ T, camera.scan(scene, T, rng)) for T in T_world_views]
    points = np.concatenate(clouds)
    return points[voxel_keep_one(points, voxel, rng)]


# --------------------------------------------------------------------------- LiDARs


@dataclass(frozen=True)
class SpinningLidar:
    """Multi-beam spinning LiDAR: ``beams`` elevation angles evenly spread over
    [fov_down_deg, fov_up_deg], ``columns`` azimuths per revolution (random start angle
    per scan), Gaussian range noise, random dropouts. Frame: x forward, y left, z up."""

    beams: int = 64
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    columns: int = 2048
    min_range: float = 0.8
    max_range: float = 100.0
    range_sigma: float = 0.02
    dropout: float = 0.05
    noise: bool = True
    name: str = "HDL-64"

    def __post_init__(self) -> None:
        _check_positive("SpinningLidar", beams=self.beams, columns=self.columns, max_range=self.max_range)
        if not self.fov_up_deg > self.fov_down_deg:
            raise ConfigError(f"SpinningLidar fov_up_deg ({self.fov_up_deg}) must exceed fov_down_deg "
                              f"({self.fov_down_deg})")

    @property
    def rays_per_scan(self) -> int:
        return self.beams * self.columns

    def elevations(self) -> np.ndarray:
        """(beams,) beam elevation angles in radians."""
        return np.radians(np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams))

    def directions(self, rng: np.random.Generator) -> np.ndarray:
        """Unit directions (beams*columns, 3), azimuth grid shifted by a random fraction of a column."""
        azimuth = (rng.random() + np.arange(self.columns)) * (2 * np.pi / self.columns)
        el, az = np.meshgrid(self.elevations(), azimuth, indexing="ij")
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)

    def scan(self, scene, T_world_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = self.directions(rng)
        hits = cast(scene, T_world_sensor, d)
        keep = _keep_mask(hits, self.min_range, self.max_range, self.dropout, rng)
        t = hits.t[keep]
        if self.noise:
            t = t + self.range_sigma * rng.normal(size=len(t))
        return d[keep] * t[:, None]


# Presets (vertical FOV per model; horizontal resolution 0.18-0.35 deg)
VLP16 = SpinningLidar(beams=16, fov_up_deg=15.0, fov_down_deg=-15.0, columns=1800, max_range=100.0,
                      range_sigma=0.03, name="VLP-16")
HDL32 = SpinningLidar(beams=32, fov_up_deg=10.67, fov_down_deg=-30.67, columns=1800, max_range=100.0,
                      range_sigma=0.02, name="HDL-32")
HDL64 = SpinningLidar(beams=64, fov_up_deg=2.0, fov_down_deg=-24.8, columns=2048, max_range=120.0,
                      range_sigma=0.02, name="HDL-64")
OS128 = SpinningLidar(beams=128, fov_up_deg=22.5, fov_down_deg=-22.5, columns=1024, max_range=120.0,
                      range_sigma=0.015, name="OS-128")
# nodding 2D laser (ETH-apartment-like); mount it with its spin axis horizontal
TILTING_LASER = SpinningLidar(beams=60, fov_up_deg=45.0, fov_down_deg=-45.0, columns=1080, min_range=0.3,
                              max_range=30.0, range_sigma=0.01, dropout=0.02, name="tilting-2D-laser")
# near-field blind-spot LiDAR (Hesai PandarQT-like: 104 deg vertical field, 0.1 m minimum range); the
# simulated rig mounts it at a corner of the car body, whose own surface it then sees
QT64 = SpinningLidar(beams=64, fov_up_deg=52.1, fov_down_deg=-52.1, columns=600, min_range=0.1, max_range=30.0,
                     range_sigma=0.02, dropout=0.03, name="QT-64")
SPINNING_PRESETS = {lidar.name: lidar for lidar in (VLP16, HDL32, HDL64, OS128, TILTING_LASER, QT64)}


def rosette_pattern(n: int, rng: np.random.Generator, petal_speed: float = 1.6180339887) -> np.ndarray:
    """Livox-like non-repetitive rosette: (n, 2) points in the unit disc, z(t) = (e^{it} + e^{-i a t}) / 2
    with an irrational ratio a and a random start time, so repeated scans fill the FOV.
    About 160 samples per 2*pi of t: coarser steps alias onto a few curves."""
    cycles = max(1.0, n / 160.0)
    t = rng.uniform(0, 1e4) + np.linspace(0.0, 2 * np.pi * cycles, n, endpoint=False)
    z = 0.5 * (np.exp(1j * t) + np.exp(-1j * petal_speed * t))
    return np.stack([z.real, z.imag], 1)


@dataclass(frozen=True)
class SolidStateLidar:
    """Limited-FOV LiDAR (Livox-like): ``points`` rays per scan over an elliptical FOV
    fov_h_deg x fov_v_deg, in a rosette or a uniform random pattern. Frame: x forward, z up."""

    fov_h_deg: float = 70.4
    fov_v_deg: float = 77.2
    points: int = 48000
    pattern: Literal["rosette", "random"] = "rosette"
    min_range: float = 1.0
    max_range: float = 120.0
    range_sigma: float = 0.02
    dropout: float = 0.03
    noise: bool = True
    name: str = "Livox-Avia"

    def __post_init__(self) -> None:
        _check_positive("SolidStateLidar", fov_h_deg=self.fov_h_deg, fov_v_deg=self.fov_v_deg, points=self.points)
        if self.pattern not in ("rosette", "random"):
            raise ConfigError(f"SolidStateLidar.pattern must be 'rosette' or 'random', got {self.pattern!r}")

    @property
    def rays_per_scan(self) -> int:
        return self.points

    def directions(self, rng: np.random.Generator) -> np.ndarray:
        if self.pattern == "rosette":
            uv = rosette_pattern(self.points, rng)
        else:  # uniform over the disc
            r, phi = np.sqrt(rng.random(self.points)), rng.uniform(0, 2 * np.pi, self.points)
            uv = np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
        az = uv[:, 0] * np.radians(self.fov_h_deg) / 2
        el = uv[:, 1] * np.radians(self.fov_v_deg) / 2
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)

    def scan(self, scene, T_world_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = self.directions(rng)
        hits = cast(scene, T_world_sensor, d)
        keep = _keep_mask(hits, self.min_range, self.max_range, self.dropout, rng)
        t = hits.t[keep]
        if self.noise:
            t = t + self.range_sigma * rng.normal(size=len(t))
        return d[keep] * t[:, None]


LIVOX_AVIA = SolidStateLidar(fov_h_deg=70.4, fov_v_deg=77.2, name="Livox-Avia")
LIVOX_MID40 = SolidStateLidar(fov_h_deg=38.4, fov_v_deg=38.4, points=30000, name="Livox-Mid-40")
SOLID_STATE_PRESETS = {lidar.name: lidar for lidar in (LIVOX_AVIA, LIVOX_MID40)}


# --------------------------------------------------------------------------- object scanner


@dataclass(frozen=True)
class ObjectScanner:
    """Laser-triangulation range scanner (turntable rigs, Cyberware-like): a pinhole camera
    plus a laser emitter ``baseline`` metres to its right; a surface point is measured only
    when both see it (triangulation shadows). Noise ~0.7 mm along the ray. Optical frame."""

    width: int = 256
    height: int = 256
    fov_deg: float = 30.0
    baseline: float = 0.1
    min_range: float = 0.1
    max_range: float = 3.0
    range_sigma: float = 0.0007
    dropout: float = 0.01
    grazing_cos: float = 0.15
    noise: bool = True
    name: str = "laser-scanner"

    def __post_init__(self) -> None:
        _check_positive("ObjectScanner", width=self.width, height=self.height, fov_deg=self.fov_deg)

    @property
    def rays_per_scan(self) -> int:
        return self.width * self.height

    def scan(self, scene, T_world_sensor: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        d = pinhole_directions(self.width, self.height, self.fov_deg, self.fov_deg)
        hits = cast(scene, T_world_sensor, d)
        keep = _keep_mask(hits, self.min_range, self.max_range, self.dropout, rng, self.grazing_cos)
        points = d[keep] * hits.t[keep, None]
        if self.baseline > 0 and len(points):
            laser = np.array([self.baseline, 0.0, 0.0])
            to_point = points - laser
            dist = np.linalg.norm(to_point, axis=1)
            shadow = cast(scene, T_world_sensor, to_point / dist[:, None], origin_sensor=laser)
            lit = shadow.t >= dist * (1 - 1e-4) - 1e-5
            points = points[lit]
        if self.noise:
            norms = np.linalg.norm(points, axis=1, keepdims=True)
            points = points * (1 + self.range_sigma * rng.normal(size=(len(points), 1)) / norms)
        return points


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_camera (4, 4) of an optical-frame camera at ``eye`` looking at ``target``
    (x right, y down, z forward); ``up`` must not be parallel to the view direction."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def turntable_poses(distance: float, elevation_deg: float, angles_deg: Sequence[float] | np.ndarray,
                    target: np.ndarray = np.zeros(3)) -> np.ndarray:
    """Scanner poses (V, 4, 4) on a circle around ``target``: turning the table by +a equals
    moving the scanner by -a around the z axis, so the object frame stays the world frame."""
    poses = []
    el = np.radians(elevation_deg)
    for a in np.radians(np.asarray(angles_deg, dtype=np.float64)):
        eye = np.asarray(target) + distance * np.array([np.cos(el) * np.cos(-a), np.cos(el) * np.sin(-a), np.sin(el)])
        poses.append(look_at(eye, target))
    return np.stack(poses)
