"""Compare configuration switches (the "[ours]" items against the reference behaviour) on a pairs CSV.

    python benchmarks/ablation.py --csv ../shared/data/pairs.csv \
        --variant default: --variant correlation-yaw:network.yaw_method=correlation

Each variant is NAME:key=value,key=value on top of the default preset (values parsed as JSON when
they parse, else strings). Prints success counts, median RTE/RRE over successes and median seconds
per variant, as Markdown.
"""
from __future__ import annotations

import argparse
import json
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
    for item in filter(None, assignments.split(",")):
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
    parser.add_argument("--csv", required=True)
    parser.add_argument("--variant", action="append", required=True)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--limit", type=int, default=None)
    args = parser.parse_args()
    dataset = get_dataset("pairs", root=args.csv)
    pairs = [dataset[i] for i in range(len(dataset) if args.limit is None else min(args.limit, len(dataset)))]
    clouds = [(load_cloud(p.source), load_cloud(p.target)) for p in pairs]
    print("| variant | success | median RTE | median RRE (deg) | median s |")
    print("|---|---|---|---|---|")
    for text in args.variant:
        name, overrides = parse_variant(text)
        pipeline = BufferX(get_preset(args.preset).replace(**overrides)).load()
        ok, rtes, rres, secs = 0, [], [], []
        for pair, (source, target) in zip(pairs, clouds):
            start = time.perf_counter()
            result = pipeline.register(source, target, seed=0)
            secs.append(time.perf_counter() - start)
            rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
            good = is_success(rte, rre, pair.thresholds)
            ok += good
            if good:
                rtes.append(rte)
                rres.append(rre)
            print(f"{name} {pair.case_id}: {'ok ' if good else 'FAIL'} rte {rte:.3f} rre {rre:.2f} "
                  f"inliers {result.num_inliers} {secs[-1]:.1f}s", file=sys.stderr)
        med = lambda xs: f"{statistics.median(xs):.3f}" if xs else "-"
        print(f"| {name} | {ok}/{len(pairs)} | {med(rtes)} | {med(rres)} | {statistics.median(secs):.1f} |")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
