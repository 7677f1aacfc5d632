"""Wall time of `bufferx register --json` per pair, against the pipeline's own time in that call.

    python benchmarks/cli_wall.py [--csv runs/moved/seed0/pairs.csv] [--presets default,lite] [--pairs all]
                                  [--entries console,main] [--repeats 1]

Each pair runs as a fresh command, as a user runs it (start-up, imports, weights and reading the files
included); the first call of the run is a warm-up (numba's kernel cache, the OS file cache) and is not
counted. Prints per preset the median and worst wall time, the median and worst ``timings.total`` of the
same calls, and the command line's extra time (wall minus ``timings.total``: its median and largest).
``--entries``: "console" is the ``bufferx`` executable's entry (``tools.cli.console``: the process ends once
its output is flushed), "main" the same command ending through the interpreter's teardown (``sys.exit(main())``);
with both, each call of one runs next to the same call of the other, so the two rows compare.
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


ENTRIES = {
    "console": "import sys; sys.argv[0] = 'bufferx'; from bufferx.tools.cli import console; console()",
    "main": "import sys; sys.argv[0] = 'bufferx'; from bufferx.tools.cli import main; sys.exit(main())",
}


def run_once(source: str, target: str, preset: str, entry: str = "console") -> tuple[float, float]:
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", ENTRIES[entry], "register", source, target, "--json",
                          "--preset", preset], capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    return wall, float(json.loads(out.stdout)["timings"]["total"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--presets", default="default,lite")
    parser.add_argument("--pairs", default="all", help="case ids, or 'all'")
    parser.add_argument("--entries", default="console", help="comma-separated: console, main")
    parser.add_argument("--repeats", type=int, default=1, help="calls per pair and entry")
    args = parser.parse_args()
    entries = args.entries.split(",")
    unknown = sorted(set(entries) - set(ENTRIES))
    if unknown or args.repeats < 1:
        parser.error(f"--entries takes {', '.join(ENTRIES)} (got {unknown}); --repeats at least 1")
    dataset = PairsCsv(args.csv)
    pairs = [dataset[i] for i in range(len(dataset)) if args.pairs == "all" or dataset[i].case_id in args.pairs.split(",")]
    print("| preset | entry | calls | wall median / worst s | in-process median / worst s | "
          "command-line extra median / largest s |")
    print("|---|---|---|---|---|---|")
    for preset in args.presets.split(","):
        run_once(str(pairs[0].source), str(pairs[0].target), preset)  # warm-up
        walls: dict[str, list[float]] = {entry: [] for entry in entries}
        totals: dict[str, list[float]] = {entry: [] for entry in entries}
        for pair in pairs:
            for _ in range(args.repeats):
                for entry in entries:
                    wall, total = run_once(str(pair.source), str(pair.target), preset, entry)
                    walls[entry].append(wall)
                    totals[entry].append(total)
                    print(f"{preset} {entry} {pair.case_id}: wall {wall:.2f} s, in-process {total:.2f} s",
                          file=sys.stderr)
        for entry in entries:
            w, t = walls[entry], totals[entry]
            extra = [a - b for a, b in zip(w, t)]
            print(f"| {preset} | {entry} | {len(w)} | {statistics.median(w):.2f} / {max(w):.2f} | "
                  f"{statistics.median(t):.2f} / {max(t):.2f} | {statistics.median(extra):.2f} / {max(extra):.2f} |")


if __name__ == "__main__":
    main()
