"""Speed of the simulator: ray-casting throughput per sensor and seconds per pair by kind.

    PYTHONPATH=src python benchmarks/investigations/synth_speed.py --pairs 10

Prints rays/s per sensor (one scan = directions + cast + float64 refinement + noise),
then for each pair kind: seconds per pair, point counts, overlap spread and attempts.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from bufferx.geometry import make_transform
from bufferx.synth import pairs as P
from bufferx.synth import sensors as S
from bufferx.synth.scenes import make_scene


def _time_scan(sensor, scene, T, repeats: int) -> tuple[float, int]:
    rng = np.random.default_rng(0)
    sensor.scan(scene, T, rng)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        points = sensor.scan(scene, T, rng)
    elapsed = (time.perf_counter() - start) / repeats
    return sensor.rays_per_scan / elapsed, len(points)


def sensor_speed(repeats: int) -> None:
    rng = np.random.default_rng(0)
    room, street, obj = (make_scene(k, rng) for k in ("room", "street", "object"))
    scenes = {"room": room.raycasting_scene(), "street": street.raycasting_scene(), "object": obj.raycasting_scene()}
    print(f"triangles: room {len(room.mesh.triangles)}, street {len(street.mesh.triangles)}, "
          f"object {len(obj.mesh.triangles)}")
    room_pose = make_transform(P.body_rotation(0.3), [*(room.stand_min + room.stand_max) / 2, 1.2])
    x0 = float((street.stand_min[0] + street.stand_max[0]) / 2)
    street_pose = make_transform(np.eye(3), [x0, 0.0, float(street.floor_height(x0)) + 1.8])
    cases = [
        ("DepthCamera 320x240", S.DepthCamera(), "room", room_pose @ make_transform(S.R_BODY_OPTICAL, np.zeros(3))),
        ("VLP-16 16x1800", S.VLP16, "street", street_pose),
        ("HDL-32 32x1800", S.HDL32, "street", street_pose),
        ("HDL-64 64x2048", S.HDL64, "street", street_pose),
        ("OS-128 128x1024", S.OS128, "street", street_pose),
        ("tilting laser 60x1080", S.TILTING_LASER, "room", room_pose @ P._TILT_MOUNT),
        ("Livox Avia 48k", S.LIVOX_AVIA, "street", street_pose),
        ("Livox Mid-40 30k", S.LIVOX_MID40, "street", street_pose),
        ("ObjectScanner 256x256", S.ObjectScanner(fov_deg=2 * np.degrees(np.arctan(0.75 * obj.size / 0.8))),
         "object", S.turntable_poses(0.8, 20.0, [0.0])[0]),
    ]
    print(f"{'sensor':24s} {'scene':7s} {'rays/scan':>10s} {'points':>8s} {'Mrays/s':>8s}")
    for name, sensor, scene_name, T in cases:
        rays_per_s, n = _time_scan(sensor, scenes[scene_name], T, repeats)
        print(f"{name:24s} {scene_name:7s} {sensor.rays_per_scan:10d} {n:8d} {rays_per_s / 1e6:8.2f}")


def pair_speed(n: int, seed: int) -> None:
    print(f"\n{'kind':14s} {'s/pair':>7s} {'median':>7s} {'src pts':>8s} {'tgt pts':>8s} "
          f"{'overlap p10/p50/p90':>20s} {'attempts':>8s}  sensors")
    for kind in P.PAIR_KINDS:
        times, points, overlaps, attempts, sensors = [], [], [], [], set()
        for i in range(n):
            start = time.perf_counter()
            pair = P.make_pair(seed * 1000 + i, kind)
            times.append(time.perf_counter() - start)
            points.append((len(pair.source), len(pair.target)))
            overlaps.append(pair.overlap)
            attempts.append(pair.meta["attempt"] + 1)
            sensors.add(f"{pair.meta['source_sensor']}>{pair.meta['target_sensor']}")
        pts = np.array(points)
        q = np.percentile(overlaps, [10, 50, 90])
        print(f"{kind:14s} {np.mean(times):7.2f} {np.median(times):7.2f} {pts[:, 0].mean():8.0f} {pts[:, 1].mean():8.0f} "
              f"{q[0]:6.2f}/{q[1]:.2f}/{q[2]:.2f}      {np.mean(attempts):8.1f}  {len(sensors)} combos")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=10, help="pairs per kind")
    parser.add_argument("--repeats", type=int, default=3, help="scans per sensor timing")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sensor_speed(args.repeats)
    pair_speed(args.pairs, args.seed)


if __name__ == "__main__":
    main()
