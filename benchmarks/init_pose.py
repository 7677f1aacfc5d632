"""Registration from a known rough pose (``init=`` / ``--init``; docs/ALGORITHM.md section 18): speed and honesty.

    python benchmarks/init_pose.py [--csv ../shared/data/pairs.csv] [--repeats 5] [--seeds 4]
        [--out runs/init_pose.jsonl] [--skip-sweep]

1. Speed: the KITTI pair 10 -> 0 from a pose 4 deg and 1.3 m off, the 3DMatch pair 4 -> 0 from 4 deg and
   0.10 m, the bunny 000 -> 045 from 4 deg and 5 mm. Per repeat the global registration and the one from the
   initial pose alternate (the machine's load hits both alike); the figures are medians over repeats, the ratio
   init / global of the medians; RTE / RRE of each against the ground truth (bench/metrics.py).
2. The sweep: every shared pair from random initial poses (rotation about a random axis, translation along a
   random direction) in offset bins scaled to the pair: BIN_DEGREES with a translation of BIN_RADIUS_SHARES of
   the downsampled source's RMS radius; ``--seeds`` poses per bin and pair. Each goes through
   ``BufferX.register(init=...)``; counted per bin: recovered locally (right, local path), fell back (the global
   registration ran; right / wrong / judged), and wrong but judged a success on the local path (must be 0).
   One JSON line per registration in ``--out``; a rerun skips what is there (resumable).
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from bufferx import BufferX, BufferXConfig
from bufferx.bench.machine import cpu_description
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.datasets import get_dataset, load_cloud
from bufferx.initial_pose import local_voxel
from bufferx.inputs import prepare_pair
from bufferx.sampling import voxel_downsample

SPEED_CASES = (  # (case id, rotation deg, translation in the pair's units)
    ("outdoor_lidar_kitti00_000010_to_000000", 4.0, 1.3),
    ("rgbd_3dm_redkitchen_4_to_0", 4.0, 0.10),
    ("obj_stanford_bun000_to_bun045", 4.0, 0.005),
)
BIN_DEGREES = (2.0, 5.0, 10.0, 20.0, 40.0)
BIN_RADIUS_SHARES = (0.02, 0.05, 0.1, 0.2, 0.4)


def offset_pose(T_gt: np.ndarray, degrees: float, translation: float, rng: np.random.Generator) -> np.ndarray:
    """T_gt (4, 4) with its rotation turned by ``degrees`` about a random axis and its translation moved by
    ``translation`` along a random direction: RRE = degrees, RTE = translation exactly."""
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    T = np.array(T_gt, dtype=np.float64)
    T[:3, :3] = Rotation.from_rotvec(axis * math.radians(degrees)).as_matrix() @ T[:3, :3]
    T[:3, 3] += translation * direction
    return T


def _score(result, pair) -> dict:
    rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
    return {"rte": rte, "rre": rre, "right": bool(is_success(rte, rre, pair.thresholds)), "success": result.success}


def speed(pairs: dict, pipeline: BufferX, repeats: int) -> list[str]:
    lines = ["| pair | initial offset | global s | init s | init / global | global RTE / RRE | init RTE / RRE | "
             "init path |", "|---|---|---|---|---|---|---|---|"]
    for case, degrees, translation in SPEED_CASES:
        pair = pairs[case]
        source, target = load_cloud(pair.source), load_cloud(pair.target)
        T_init = offset_pose(pair.T_target_source_gt, degrees, translation, np.random.default_rng(0))
        pipeline.register(source, target)  # warm: networks loaded, first-call costs paid
        pipeline.register(source, target, init=T_init)
        times: dict[str, list[float]] = {"global": [], "init": []}
        last = {}
        for _ in range(repeats):
            for name, init in (("global", None), ("init", T_init)):
                start = time.perf_counter()
                last[name] = pipeline.register(source, target, init=init)
                times[name].append(time.perf_counter() - start)
        g, i = statistics.median(times["global"]), statistics.median(times["init"])
        sg, si = _score(last["global"], pair), _score(last["init"], pair)
        lines.append(f"| {case} | {degrees:g} deg, {translation:g} | {g:.3f} | {i:.3f} | {i / g:.2f} | "
                     f"{sg['rte']:.3f} / {sg['rre']:.2f} | {si['rte']:.3f} / {si['rre']:.2f} | "
                     f"{last['init'].initial_pose.path} |")
        print(lines[-1], flush=True)
    return lines


def rms_radius(source: np.ndarray, target: np.ndarray, cfg: BufferXConfig) -> float:
    """The pair's scale (input units): the RMS radius of the source downsampled at the local path's voxel."""
    prepared = prepare_pair(source, target, cfg.input, np.random.default_rng(0))
    down = voxel_downsample(prepared.source, local_voxel(prepared, cfg, np.random.default_rng(0)))
    return math.sqrt(float(np.mean(np.sum((down - down.mean(axis=0)) ** 2, axis=1)))) / prepared.scale


def sweep(pairs: dict, pipeline: BufferX, seeds: int, out: Path) -> list[str]:
    records = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    done = {(r["case_id"], r["bin"], r["seed"]) for r in records}
    with out.open("a") as sink:
        for case, pair in pairs.items():
            if all((case, b, s) in done for b in range(len(BIN_DEGREES)) for s in range(seeds)):
                continue
            source, target = load_cloud(pair.source), load_cloud(pair.target)
            radius = rms_radius(source, target, pipeline.config)
            for b, (degrees, share) in enumerate(zip(BIN_DEGREES, BIN_RADIUS_SHARES)):
                for s in range(seeds):
                    if (case, b, s) in done:
                        continue
                    T_init = offset_pose(pair.T_target_source_gt, degrees, share * radius,
                                         np.random.default_rng(1000 * b + s))
                    start = time.perf_counter()
                    result = pipeline.register(source, target, init=T_init)
                    record = {"case_id": case, "bin": b, "seed": s, "seconds": time.perf_counter() - start,
                              "path": result.initial_pose.path, "local_success": result.initial_pose.local_success,
                              "local_reason": result.initial_pose.local_failure_reason, **_score(result, pair)}
                    sink.write(json.dumps(record) + "\n")
                    sink.flush()
                    records.append(record)
            print(f"swept {case}", flush=True)
    lines = ["| offset bin | registrations | recovered locally | wrong but judged a success locally | fell back | "
             "fell back: right | fell back: wrong but judged a success | median s local / fallback |",
             "|---|---|---|---|---|---|---|---|"]
    for b, (degrees, share) in enumerate(zip(BIN_DEGREES, BIN_RADIUS_SHARES)):
        rs = [r for r in records if r["bin"] == b]
        local = [r for r in rs if r["path"] == "local"]
        back = [r for r in rs if r["path"] == "global"]
        med = lambda group: f"{statistics.median(r['seconds'] for r in group):.2f}" if group else "-"  # noqa: E731
        lines.append(f"| {degrees:g} deg, {share:g} r | {len(rs)} | {sum(r['right'] for r in local)} | "
                     f"{sum(not r['right'] for r in local)} | {len(back)} | {sum(r['right'] for r in back)} | "
                     f"{sum(r['success'] and not r['right'] for r in back)} | {med(local)} / {med(back)} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seeds", type=int, default=4, help="initial poses per offset bin and pair")
    parser.add_argument("--out", type=Path, default=Path("runs/init_pose.jsonl"))
    parser.add_argument("--skip-sweep", action="store_true")
    parser.add_argument("--skip-speed", action="store_true")
    args = parser.parse_args(argv)
    dataset = get_dataset("pairs", root=args.csv)
    pairs = {dataset[i].case_id: dataset[i] for i in range(len(dataset))}
    pipeline = BufferX(BufferXConfig()).load()
    print(f"CPU: {cpu_description()}")
    if not args.skip_speed:
        print("\n".join(speed(pairs, pipeline, args.repeats)))
    if not args.skip_sweep:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        print("\n".join(sweep(pairs, pipeline, args.seeds, args.out)))


if __name__ == "__main__":
    main()
