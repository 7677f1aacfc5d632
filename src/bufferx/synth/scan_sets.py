"""Simulated multi-scan sets: several scans of one scene along a trajectory, with exact poses.

For ``bufferx align`` tests and benchmarks (never real scans). Each scan is in its own sensor frame;
``T_world_scan[i]`` maps scan i's points into the scene's world frame exactly, so the alignment's
poses relative to scan 0 are ``inv(T_world_scan[0]) @ T_world_scan[i]``.

Kinds:

* ``object``: a turntable laser scanner around one object, ``step_deg`` (40) between scans,
  elevation drifting a little (the pair kind "object" of ``synth.pairs``, N views).
* ``street``: a spinning LiDAR on a car driving along the road, ``step_m`` (4 m) between scans
  (the pair kind "outdoor_lidar", N stops on one drive). A drive longer than the street (100-200 m)
  goes on round the street's circuit (below) lap after lap, so long sets revisit every place.
* ``loop``: the same car once round a closed circuit of the street: out in one lane, a U-turn at the
  street's end, back in the other lane, a U-turn onto the start; ``n`` scans evenly spaced (about
  ``step_m`` apart; the legs shortened for a small ``n``), so the last scan meets the first one and
  only a loop closure joins them directly.

Deterministic for (seed, kind, n, step, noise, resolution, max_points).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..geometry import invert_transform, make_transform
from . import sensors as S
from .pairs import _cap, _scaled_lidar, _Settings, _vehicle_pose, is_free, object_scanner
from .scenes import make_scene

__all__ = ["SCAN_SET_KINDS", "ScanSet", "make_scan_set", "write_scan_set"]

SCAN_SET_KINDS = ("object", "street", "loop")


@dataclass(frozen=True, eq=False)
class ScanSet:
    """scans: list of (N_i, 3) float64 in their sensor frames; T_world_scan: (n, 4, 4)."""

    scans: list[np.ndarray]
    T_world_scan: np.ndarray
    kind: str
    meta: dict = field(default_factory=dict)

    def relative_poses(self, reference: int = 0) -> np.ndarray:
        """(n, 4, 4) poses in the reference scan's frame: what ``align`` should find."""
        W = invert_transform(self.T_world_scan[reference])
        return np.stack([W @ T for T in self.T_world_scan])


def make_scan_set(seed: int = 0, kind: str = "object", n: int = 4, *, step_deg: float = 40.0, step_m: float = 4.0,
                  noise: bool = True, resolution: float = 1.0, max_points: int = 60_000) -> ScanSet:
    """``n`` scans of one simulated scene along a trajectory (module docstring)."""
    if kind not in SCAN_SET_KINDS:
        raise ConfigError(f"scan set kind {kind!r} unknown; choose from {', '.join(SCAN_SET_KINDS)}")
    if n < 2:
        raise ConfigError(f"a scan set needs at least 2 scans, got {n}")
    settings = _Settings(noise=bool(noise), resolution=float(resolution))
    for attempt in range(20):
        rng = np.random.default_rng([int(seed), SCAN_SET_KINDS.index(kind), attempt])
        info = make_scene("object" if kind == "object" else "street", rng)
        scene = info.raycasting_scene()
        drive = {"object": _object_views, "street": _street_drive, "loop": _loop_drive}[kind]
        poses, sensor = drive(info, scene, rng, settings, n, step_deg, step_m)
        if poses is None:
            continue
        scans = [_cap(sensor.scan(scene, T, rng), max_points, rng) for T in poses]
        if min(len(s) for s in scans) < 500:
            continue
        meta = {"seed": int(seed), "kind": kind, "n": n, "attempt": attempt, "sensor": sensor.name,
                "step_deg": step_deg, "step_m": step_m, "noise": noise, "resolution": resolution,
                "scene_size": float(info.size)}
        return ScanSet([np.asarray(s, dtype=np.float64) for s in scans], np.stack(poses), kind, meta)
    raise RuntimeError(f"make_scan_set(seed={seed}, kind={kind!r}, n={n}): no acceptable set in 20 attempts")


def _object_views(info, scene, rng, settings, n, step_deg, step_m):
    scanner, distance = object_scanner(info, rng, settings)
    start = rng.uniform(0, 360)
    poses = []
    for k in range(n):
        elevation = 15.0 + 12.0 * np.sin(0.9 * k) + rng.normal(0, 2)
        poses.append(S.turntable_poses(distance, elevation, [start + k * step_deg])[0])
    return poses, scanner


def _car_lidar(settings):
    """The street sets' sensor and its mount on the car (T_vehicle_sensor)."""
    return (_scaled_lidar(S.SPINNING_PRESETS["HDL-32"], settings, max_range=60.0),
            make_transform(np.eye(3), [0.0, 0.0, 1.8]))


def _street_drive(info, scene, rng, settings, n, step_deg, step_m):
    lidar, mount = _car_lidar(settings)
    if (n - 1) * step_m > info.stand_max[0] - info.stand_min[0]:  # longer than the street: round its circuit
        circuit = _Circuit(info, info.stand_max[0] - info.stand_min[0])
        return _drive_along(info, scene, rng, circuit, np.arange(n) * step_m, mount), lidar
    heading = rng.normal(0, np.radians(2))
    lane = rng.uniform(info.stand_min[1], info.stand_max[1])
    length = (n - 1) * step_m
    x0 = rng.uniform(info.stand_min[0], max(info.stand_min[0], info.stand_max[0] - length))
    poses = []
    for k in range(n):
        xy = np.array([x0 + k * step_m, lane + rng.normal(0, 0.2)])
        T = _vehicle_pose(info, rng, xy, heading + rng.normal(0, np.radians(3))) @ mount
        if not is_free(scene, T[:3, 3], 0.5):
            return None, None
        poses.append(T)
    return poses, lidar


def _loop_drive(info, scene, rng, settings, n, step_deg, step_m):
    lidar, mount = _car_lidar(settings)
    circuit = _Circuit(info, 0.0)
    leg = min(info.stand_max[0] - info.stand_min[0], (n * step_m - circuit.perimeter) / 2.0)
    if leg < 2.0 * step_m:
        raise ConfigError(f"a loop of {n} scans {step_m:g} m apart is too short for the street's circuit "
                          f"({circuit.perimeter:.0f} m of U-turns alone); use more scans")
    circuit = _Circuit(info, leg)
    return _drive_along(info, scene, rng, circuit, np.arange(n) * circuit.perimeter / n, mount), lidar


class _Circuit:
    """A closed drive on the street (world xy): out along +x in the right lane over ``leg`` metres from the
    street's start, a U-turn, back along -x in the left lane, a U-turn onto the start. U-turn radius: the
    lanes' offset from the centre line (within the sensor's stand area)."""

    def __init__(self, info, leg: float) -> None:
        self.radius = max(1.0, 0.6 * float(info.stand_max[1]))
        self.x0, self.leg = float(info.stand_min[0]), float(leg)
        self.perimeter = 2.0 * self.leg + 2.0 * np.pi * self.radius

    def at(self, s: float) -> tuple[np.ndarray, float]:
        """Arc length s (metres, wrapping every lap) -> (xy (2,), heading rad)."""
        s, r, leg, half = s % self.perimeter, self.radius, self.leg, np.pi * self.radius
        if s < leg:
            return np.array([self.x0 + s, -r]), 0.0
        if s < leg + half:
            a = (s - leg) / r  # round (x0 + leg, 0) from the right lane to the left one
            return np.array([self.x0 + leg + r * np.sin(a), -r * np.cos(a)]), a
        if s < 2 * leg + half:
            return np.array([self.x0 + leg - (s - leg - half), r]), np.pi
        a = (s - 2 * leg - half) / r  # round (x0, 0) back to the start
        return np.array([self.x0 - r * np.sin(a), r * np.cos(a)]), np.pi + a


def _drive_along(info, scene, rng, circuit: _Circuit, arc: np.ndarray, mount: np.ndarray):
    """Sensor poses T_world_sensor at the arc lengths of the circuit (a little lateral and yaw noise);
    None when one of them is not free (a car in the lane)."""
    poses = []
    for s in arc:
        xy, heading = circuit.at(float(s))
        xy = xy + np.array([-np.sin(heading), np.cos(heading)]) * rng.normal(0, 0.2)
        T = _vehicle_pose(info, rng, xy, heading + rng.normal(0, np.radians(3))) @ mount
        if not is_free(scene, T[:3, 3], 0.5):
            return None
        poses.append(T)
    return poses


def write_scan_set(out: str | Path, scan_set: ScanSet) -> Path:
    """clouds/scan_000.ply ... plus poses.csv (``scan,T_world_scan``: the ground truth, align's format, in the
    first scan's frame) and scan_set.json; returns the poses.csv path."""
    from ..io import atomic_write, write_points

    out = Path(out)
    (out / "clouds").mkdir(parents=True, exist_ok=True)
    rows = ["scan,T_world_scan"]
    for k, (points, T) in enumerate(zip(scan_set.scans, scan_set.relative_poses(0))):
        name = f"clouds/scan_{k:03d}.ply"
        write_points(out / name, points)
        rows.append(name + "," + " ".join(repr(float(v)) for v in T.ravel()))
    atomic_write(out / "poses.csv", "\n".join(rows) + "\n")
    atomic_write(out / "scan_set.json", json.dumps(scan_set.meta, indent=1))
    return out / "poses.csv"
