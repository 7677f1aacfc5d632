"""Wall time of `bufferx register --json` per pair, against the pipeline's own time in that call.

    python benchmarks/cli_wall.py [--csv runs/moved/seed0/pairs.csv] [--presets default,lite] [--pairs all]

Each pair runs as a fresh command, as a user runs it (start-up, imports, weights and reading the files
included); the first call of the run is a warm-up (numba's kernel cache, the OS file cache) and is not
counted. Prints per preset the median and worst wall time, the median and worst ``timings.total`` of the
same calls, and the command line's extra time (wall minus ``timings.total``: its median and largest).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bufferx.datasets import PairsCsv


def run_once(source: str, target: str, preset: str) -> tuple[float, float]:
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "bufferx.tools.cli", "register", source, target, "--json",
                          "--preset", preset], capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    return wall, float(json.loads(out.stdout)["timings"]["total"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--presets", default="default,lite")
    parser.add_argument("--pairs", default="all", help="case ids, or 'all'")
    args = parser.parse_args()
    dataset = PairsCsv(args.csv)
    pairs = [dataset[i] for i in range(len(dataset)) if args.pairs == "all" or dataset[i].case_id in args.pairs.split(",")]
    print("| preset | pairs | wall median / worst s | in-process median / worst s | command-line extra median / largest s |")
    print("|---|---|---|---|---|")
    for preset in args.presets.split(","):
        run_once(str(pairs[0].source), str(pairs[0].target), preset)  # warm-up
        walls, totals = [], []
        for pair in pairs:
            wall, total = run_once(str(pair.source), str(pair.target), preset)
            walls.append(wall)
            totals.append(total)
            print(f"{preset} {pair.case_id}: wall {wall:.2f} s, in-process {total:.2f} s", file=sys.stderr)
        extra = [w - t for w, t in zip(walls, totals)]
        print(f"| {preset} | {len(pairs)} | {statistics.median(walls):.2f} / {max(walls):.2f} | "
              f"{statistics.median(totals):.2f} / {max(totals):.2f} | {statistics.median(extra):.2f} / {max(extra):.2f} |")


if __name__ == "__main__":
    main()
