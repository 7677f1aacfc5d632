"""Time bufferx (default, lite) against fpfh-ransac and kiss-matcher in one process.

    python benchmarks/speed.py [--pairs CASE,CASE,...] [--repeats 3] [--csv ../shared/data/pairs.csv]

Methods alternate within each repeat (so machine load hits them alike); repeat k runs every
method with seed k; the figure per method and pair is the median over repeats, and ratios are against the peers of
the same run. Prints a Markdown table for BENCHMARKS.md and the process's peak RSS.
Runs unchanged on a GPU machine (bufferx uses CUDA when present; the peers stay on CPU).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import sys
from pathlib import Path

from bufferx.datasets import get_dataset, load_cloud
from bufferx.bench.methods import get_method, resolve_peer_voxel
from bufferx.bench.metrics import is_success, registration_errors

DEFAULT_CASES = (
    "rgbd_3dm_redkitchen_4_to_0",
    "outdoor_lidar_kitti00_000010_to_000000",
    "hetero_croon_real_173137_left_to_top",
)
METHODS = ("bufferx", "bufferx-lite", "fpfh-ransac", "kiss-matcher")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--pairs", default=",".join(DEFAULT_CASES), help="case ids, or 'all'")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    dataset = get_dataset("pairs", root=args.csv)
    wanted = None if args.pairs == "all" else set(args.pairs.split(","))
    pairs = [dataset[i] for i in range(len(dataset)) if wanted is None or dataset[i].case_id in wanted]
    methods = {name: get_method(name) for name in args.methods.split(",")}
    for method in methods.values():
        method.prepare()
    clouds = {p.case_id: (load_cloud(p.source), load_cloud(p.target)) for p in pairs}

    seconds: dict[tuple[str, str], list[float]] = {}
    success: dict[tuple[str, str], list[bool]] = {}
    import time

    for repeat in range(args.repeats):
        for pair in pairs:
            source, target = clouds[pair.case_id]
            voxel, _ = resolve_peer_voxel(pair.domain, target)
            order = list(methods.items())
            order = order[repeat % len(order):] + order[: repeat % len(order)]  # rotate who goes first
            for name, method in order:
                start = time.perf_counter()
                out = method.run(source, target, voxel_size=voxel, seed=repeat)  # seeds 0, 1, 2, ...
                elapsed = time.perf_counter() - start
                rte, rre = registration_errors(out.T_target_source, pair.T_target_source_gt)
                seconds.setdefault((pair.case_id, name), []).append(elapsed)
                success.setdefault((pair.case_id, name), []).append(is_success(rte, rre, pair.thresholds))
                print(f"repeat {repeat} {pair.case_id} {name}: {elapsed:.2f} s, rte {rte:.3f}, rre {rre:.2f}", file=sys.stderr)

    names = list(methods)
    print("| pair | " + " | ".join(f"{n} median s (success)" for n in names) + " | lite / kiss-matcher | default / fpfh-ransac |")
    print("|---|" + "---|" * (len(names) + 2))
    for pair in pairs:
        med = {n: statistics.median(seconds[(pair.case_id, n)]) for n in names}
        ok = {n: f"{sum(success[(pair.case_id, n)])}/{args.repeats}" for n in names}
        ratio_lite = med["bufferx-lite"] / med["kiss-matcher"] if {"bufferx-lite", "kiss-matcher"} <= med.keys() else float("nan")
        ratio_default = med["bufferx"] / med["fpfh-ransac"] if {"bufferx", "fpfh-ransac"} <= med.keys() else float("nan")
        cells = " | ".join(f"{med[n]:.2f} ({ok[n]})" for n in names)
        print(f"| {pair.case_id} | {cells} | {ratio_lite:.2f} | {ratio_default:.2f} |")
    if len(pairs) > 1 and {"bufferx", "fpfh-ransac"} <= set(names):
        # the default against FPFH + RANSAC: its median time over the pairs against FPFH + RANSAC's
        per_method = {n: statistics.median(statistics.median(seconds[(p.case_id, n)]) for p in pairs) for n in names}
        ratios = [statistics.median(seconds[(p.case_id, "bufferx")]) / statistics.median(seconds[(p.case_id, "fpfh-ransac")])
                  for p in pairs]
        print("\nmedian over the pairs: " + ", ".join(f"{n} {v:.2f} s" for n, v in per_method.items()))
        print(f"default / fpfh-ransac: ratio of the medians {per_method['bufferx'] / per_method['fpfh-ransac']:.2f}, "
              f"median of the per-pair ratios {statistics.median(ratios):.2f}")
        if "bufferx-no-cascade" in names:
            print(f"default / bufferx-no-cascade (the compact screening off): ratio of the medians "
                  f"{per_method['bufferx'] / per_method['bufferx-no-cascade']:.2f}")
        for n in names:  # the worst pair against the median one
            per_pair = [statistics.median(seconds[(p.case_id, n)]) for p in pairs]
            print(f"{n}: slowest pair {max(per_pair):.2f} s = {max(per_pair) / statistics.median(per_pair):.2f}x the median")
        if "bufferx-all-scales" in names:
            print(f"default / bufferx-all-scales (the early exit off): ratio of the medians "
                  f"{per_method['bufferx'] / per_method['bufferx-all-scales']:.2f}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS of the process: {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
