"""Per-pair Markdown table from a benchmark's results.csv (for BENCHMARKS.md).

    python benchmarks/pairs_table.py runs/shared-bufferx/results.csv [--methods bufferx,bufferx-lite]
"""
from __future__ import annotations

import argparse
import csv


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("results")
    parser.add_argument("--methods", default=None)
    args = parser.parse_args()
    rows = list(csv.DictReader(open(args.results, newline="")))
    methods = args.methods.split(",") if args.methods else list(dict.fromkeys(r["method"] for r in rows))
    by_case: dict[str, dict[str, dict]] = {}
    domains: dict[str, str] = {}
    for row in rows:
        by_case.setdefault(row["case_id"], {})[row["method"]] = row
        domains[row["case_id"]] = row["domain"]
    print("| pair | domain | " + " | ".join(f"{m}: ok, RTE (m), RRE (deg), s" for m in methods) + " |")
    print("|---|---|" + "---|" * len(methods))
    totals = {m: 0 for m in methods}
    for case, results in by_case.items():
        cells = []
        for m in methods:
            r = results.get(m)
            if r is None:
                cells.append("-")
                continue
            ok = r["success"] == "1"
            totals[m] += ok
            if r["error"]:
                cells.append(f"error: {r['error'][:40]}")
            else:
                cells.append(f"{'yes' if ok else '**no**'}, {float(r['rte']):.4f}, {float(r['rre']):.2f}, {float(r['seconds']):.1f}")
        print(f"| {case} | {domains[case]} | " + " | ".join(cells) + " |")
    print(f"| **total** | | " + " | ".join(f"**{totals[m]}/{len(by_case)}**" for m in methods) + " |")


if __name__ == "__main__":
    main()
