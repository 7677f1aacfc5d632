"""The pose checks of one registration on one shared target surface, against a fresh surface per check.

    python benchmarks/investigations/shared_surface.py [--csv runs/moved/seed0/pairs.csv]
        [--case rgbd_3dm_redkitchen_4_to_0] [--preset lite] [--repeats 15]

Registers the pair once and records every ``check_pose`` call the pipeline made (lite on 3DMatch 4 -> 0: its
screen's and its full first scale's; the default when a screen is not kept: the screen's, the first scale's
and the pooled one's). Then replays those calls, alternating in one process: each on a fresh
``TargetSurface`` of the target points (a k-d tree and the normals each check asks for), and all on one
surface, as the pipeline does (``BufferX._target_surface``). Prints the median seconds of each way, their
ratio, and whether every check came out the same (it must).
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

import bufferx.pipeline as pipeline_module
from bufferx.config import get_preset
from bufferx.datasets import get_dataset
from bufferx.verification import TargetSurface, check_pose


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default="runs/moved/seed0/pairs.csv")
    parser.add_argument("--case", default="rgbd_3dm_redkitchen_4_to_0")
    parser.add_argument("--preset", default="lite")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    dataset = get_dataset("pairs", root=args.csv)
    pair = next(dataset[i] for i in range(len(dataset)) if dataset[i].case_id == args.case)

    calls = []

    def recording(source_down, target, T, T_rival, voxel, cfg):
        points = target.points if isinstance(target, TargetSurface) else target
        calls.append((source_down, points, T, T_rival, voxel, cfg))
        return check_pose(source_down, target, T, T_rival, voxel, cfg)

    pipeline_module.check_pose = recording
    pipeline_module.BufferX(get_preset(args.preset)).register(pair.source, pair.target, seed=0)
    pipeline_module.check_pose = check_pose
    targets = {id(c[1]) for c in calls}
    print(f"{args.case}, {args.preset}: {len(calls)} pose checks on {len(targets)} target(s) of "
          f"{', '.join(str(len(c[1])) for c in calls[:1])} points")

    def fresh():
        return [check_pose(s, t, T, R, v, cfg) for s, t, T, R, v, cfg in calls]

    def shared():
        surfaces: dict[int, TargetSurface] = {}
        out = []
        for s, t, T, R, v, cfg in calls:
            if id(t) not in surfaces:
                surfaces[id(t)] = TargetSurface(t, cfg.normal_neighbours)
            surface = surfaces[id(t)]
            out.append(check_pose(s, surface, T, R, v, cfg))
        return out

    seconds = {"fresh": [], "shared": []}
    same = True
    for _ in range(args.repeats):
        results = {}
        for name, way in (("fresh", fresh), ("shared", shared)):
            start = time.perf_counter()
            results[name] = way()
            seconds[name].append(time.perf_counter() - start)
        for a, b in zip(results["fresh"], results["shared"]):
            same &= (a.overlap, a.rival_overlap, a.rival_distinct, a.rival_advantage) == \
                (b.overlap, b.rival_overlap, b.rival_distinct, b.rival_advantage)
            if a.verification is not None:
                same &= bool(np.array_equal(a.verification.T_target_source, b.verification.T_target_source))
    f, s = statistics.median(seconds["fresh"]), statistics.median(seconds["shared"])
    print(f"| checks | fresh surface per check | one shared surface | ratio | same checks |\n|---|---|---|---|---|\n"
          f"| {len(calls)} | {f:.3f} s | {s:.3f} s | {f / s:.2f}x | {'yes' if same else 'NO'} |")


if __name__ == "__main__":
    main()
