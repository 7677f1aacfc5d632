"""Compare configuration switches (the "[ours]" items against the reference behaviour) on a pairs CSV.

    python benchmarks/ablation.py --csv ../shared/data/pairs.csv \
        --variant default: --variant correlation-yaw:network.yaw_method=correlation

Each variant is NAME:key=value,key=value on top of the preset (values parsed as JSON when they
parse, else strings). Prints per variant the success counts, how many wrong poses were flagged
``success``, median RTE/RRE over successes and median seconds, as Markdown. ``--out`` keeps one JSON
line per registration and skips those already there (a killed run resumes).
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path

from bufferx.datasets import get_dataset, load_cloud
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.config import get_preset
from bufferx.pipeline import BufferX


def parse_variant(text: str):
    name, _, assignments = text.partition(":")
    overrides: dict = {}
    for item in filter(None, re.split(r",(?![^\[]*\])", assignments)):  # commas inside [...] belong to a list
        key, _, raw = item.partition("=")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        section, _, field = key.partition(".")
        overrides.setdefault(section, {})[field] = value
    return name, overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", action="append", required=True, help="pairs CSV (repeat: pooled)")
    parser.add_argument("--case", action="append", default=None, help="keep cases containing this (repeat)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="JSON lines, one per registration; resumes")
    parser.add_argument("--timing", type=int, default=0, metavar="REPEATS",
                        help="only time: per pair, REPEATS rounds of every variant in turn (seeds 0..), medians")
    parser.add_argument("--variant", action="append", required=True)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args()
    pairs = []
    for csv in args.csv:
        dataset = get_dataset("pairs", root=csv)
        pairs += [(csv, dataset[i]) for i in range(len(dataset))]
    if args.case:
        pairs = [(csv, p) for csv, p in pairs if any(c in p.case_id for c in args.case)]
    pairs = pairs[: args.limit]
    if args.timing:
        return timing(pairs, [parse_variant(v) for v in args.variant], args.preset, args.timing)
    done = {}
    if args.out is not None and args.out.exists():
        for line in args.out.read_text().splitlines():
            row = json.loads(line)
            done[(row["variant"], row["csv"], row["case"], row["seed"])] = row
    print("| variant | success | wrong claimed | median RTE | median RRE (deg) | median s |")
    print("|---|---|---|---|---|---|")
    for text in args.variant:
        name, overrides = parse_variant(text)
        pipeline = BufferX(get_preset(args.preset).replace(**overrides)).load()
        ok, wrong_claimed, rtes, rres, secs = 0, 0, [], [], []
        for csv, pair in pairs:
            key = (name, csv, pair.case_id, args.seed)
            if key not in done:
                start = time.perf_counter()
                result = pipeline.register(load_cloud(pair.source), load_cloud(pair.target), seed=args.seed)
                rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
                done[key] = {"variant": name, "csv": csv, "case": pair.case_id, "seed": args.seed,
                             "rte": rte, "rre": rre, "good": bool(is_success(rte, rre, pair.thresholds)),
                             "success": bool(result.success), "inliers": result.num_inliers,
                             "confidence": result.confidence, "seconds": time.perf_counter() - start,
                             "overlap": result.evidence.overlap,
                             "rival_overlap": result.evidence.rival_overlap}
                if args.out is not None:
                    with args.out.open("a") as f:
                        f.write(json.dumps(done[key]) + "\n")
            row = done[key]
            secs.append(row["seconds"])
            ok += row["good"]
            wrong_claimed += row["success"] and not row["good"]
            if row["good"]:
                rtes.append(row["rte"])
                rres.append(row["rre"])
            print(f"{name} {pair.case_id}: {'ok ' if row['good'] else 'FAIL'} rte {row['rte']:.3f} "
                  f"rre {row['rre']:.2f} inliers {row['inliers']} conf {row['confidence']:.2f} "
                  f"{row['seconds']:.1f}s", file=sys.stderr)
        med = lambda xs: f"{statistics.median(xs):.3f}" if xs else "-"
        print(f"| {name} | {ok}/{len(pairs)} | {wrong_claimed} | {med(rtes)} | {med(rres)} | "
              f"{statistics.median(secs):.1f} |")
        sys.stdout.flush()


def timing(pairs, variants, preset: str, repeats: int) -> None:
    """Median seconds per pair and variant, the variants alternating within each round (one process)."""
    from bufferx.bench.machine import cpu_description

    pipelines = {name: BufferX(get_preset(preset).replace(**overrides)).load() for name, overrides in variants}
    names = list(pipelines)
    print(f"{cpu_description()}; preset {preset}; {repeats} rounds")
    print("| pair | " + " | ".join(f"{n} (s)" for n in names) + f" | {names[-1]} / {names[0]} |")
    print("|---|" + "---|" * (len(names) + 1))
    ratios = []
    for _, pair in pairs:
        source, target = load_cloud(pair.source), load_cloud(pair.target)
        seconds: dict[str, list[float]] = {n: [] for n in names}
        for round_index in range(repeats):
            for name in names:
                start = time.perf_counter()
                pipelines[name].register(source, target, seed=round_index)
                seconds[name].append(time.perf_counter() - start)
        medians = [statistics.median(seconds[n]) for n in names]
        ratios.append(medians[-1] / medians[0])
        print(f"| {pair.case_id} | " + " | ".join(f"{m:.2f}" for m in medians) + f" | {ratios[-1]:.2f} |")
        sys.stdout.flush()
    print(f"median ratio {statistics.median(ratios):.2f}")


if __name__ == "__main__":
    main()
