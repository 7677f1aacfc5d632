"""Seconds per stage of one registration, at 1 and 2 threads, and each stage's parallel fraction.

    python benchmarks/stages.py [--csv runs/moved/seed0/pairs.csv] [--presets default,lite] [--repeats 3]
    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 python benchmarks/stages.py ...   # the AVX2 path

The pipeline's own ``result.timings`` per stage, median over repeats (seeds 0, 1, ...), with the thread
count pinned (``network.num_threads``: torch or ONNX Runtime, and numba). The binning is timed apart from
the network (it runs inside the encoder, fused with the first point layer): this script wraps
``patches.spherical_point_features_array`` to time it, which changes no result. Groups as the speed budgets
read them: patches + binning; matching + yaw + consensus + solver (+ the evidence, "confidence");
verification. Parallel fraction f per stage from Amdahl's law with two threads: t2 / t1 = 1 - f / 2.
Prints Markdown tables for BENCHMARKS.md ("Speed", "Threads and memory").
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from bufferx import patches
from bufferx.config import get_preset
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.pipeline import BufferX

DEFAULT_CASES = ("rgbd_3dm_redkitchen_4_to_0", "outdoor_lidar_kitti00_000010_to_000000",
                 "hetero_croon_real_173137_left_to_top")
GROUPS = {
    "input": ("input",),
    "bootstrap": ("bootstrap",),
    "patches + binning": ("keypoints", "patches", "binning"),
    "network": ("network",),
    "matching to solver": ("matching", "yaw", "consensus", "solver", "confidence"),
    "verification": ("verify",),
    "total": ("total",),
}
_binning_seconds = [0.0]


def _timed_binning():
    """Wrap the binning so its seconds can be told from the network's: both runtimes' encoders call
    ``patches.spherical_point_features_array`` (torch's through ``spherical_point_features``)."""
    real = patches.spherical_point_features_array

    def timed(*args, **kwargs):
        start = time.perf_counter()
        try:
            return real(*args, **kwargs)
        finally:
            _binning_seconds[0] += time.perf_counter() - start

    patches.spherical_point_features_array = timed


def stage_seconds(pipeline: BufferX, source, target, seed: int) -> dict[str, float]:
    _binning_seconds[0] = 0.0
    timings = dict(pipeline.register(source, target, seed=seed).timings)
    timings["binning"] = _binning_seconds[0]
    timings["network"] = timings.get("descriptor", 0.0) - _binning_seconds[0]
    return {group: sum(timings.get(key, 0.0) for key in keys) for group, keys in GROUPS.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--pairs", default=",".join(DEFAULT_CASES))
    parser.add_argument("--presets", default="default,lite")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    _timed_binning()
    dataset = PairsCsv(args.csv)
    wanted = args.pairs.split(",")
    pairs = [dataset[i] for i in range(len(dataset)) if dataset[i].case_id in wanted]
    clouds = {p.case_id: (load_cloud(p.source), load_cloud(p.target)) for p in pairs}
    threads = [int(t) for t in args.threads.split(",")]
    table: dict[tuple[str, str, int], dict[str, float]] = {}
    for preset in args.presets.split(","):
        pipelines = {n: BufferX(get_preset(preset).replace(network={"num_threads": n})).load() for n in threads}
        for pair in pairs:
            source, target = clouds[pair.case_id]
            for n, pipeline in pipelines.items():
                pipeline.register(source, target, seed=0)  # warm: first-call costs are not a stage's
            runs: dict[int, list[dict[str, float]]] = {n: [] for n in threads}
            for repeat in range(args.repeats):
                for n, pipeline in pipelines.items():  # thread counts alternate, so load hits them alike
                    runs[n].append(stage_seconds(pipeline, source, target, repeat))
            for n in threads:
                table[(preset, pair.case_id, n)] = {g: statistics.median(r[g] for r in runs[n]) for g in GROUPS}
    print("| preset | pair | threads | " + " | ".join(GROUPS) + " |")
    print("|---|---|---|" + "---|" * len(GROUPS))
    for (preset, case, n), row in table.items():
        print(f"| {preset} | {case} | {n} | " + " | ".join(f"{row[g]:.3f}" for g in GROUPS) + " |")
    if {1, 2} <= set(threads):
        print("\nparallel fraction f (t2 / t1 = 1 - f / 2), per stage group:")
        print("| preset | pair | " + " | ".join(GROUPS) + " |")
        print("|---|---|" + "---|" * len(GROUPS))
        for preset in args.presets.split(","):
            for pair in pairs:
                one, two = table[(preset, pair.case_id, 1)], table[(preset, pair.case_id, 2)]
                cells = [f"{2 * (1 - two[g] / one[g]):.2f}" if one[g] > 0 else "-" for g in GROUPS]
                print(f"| {preset} | {pair.case_id} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
