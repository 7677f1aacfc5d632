"""Before/after table of ICP refinement from one ``bufferx-icp`` benchmark run (Markdown, for the docs).

    bufferx benchmark pairs ../shared/data/pairs.csv --methods bufferx-icp --workers 1 --out runs/shared-icp
    python benchmarks/investigations/icp_effect.py runs/shared-icp [--pairs ../shared/data/pairs.csv]

The global pose (before) is the one the pipeline kept in ``extra.refinement.T_target_source_global``;
with the same seed it is the pose the plain ``bufferx`` method returns. Success uses each pair's
thresholds (RTE < tau_t and RRE < tau_r).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("run", type=Path, help="benchmark results folder holding details.jsonl")
    parser.add_argument("--pairs", type=Path, default=Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "pairs.csv")
    parser.add_argument("--method", default="bufferx-icp")
    args = parser.parse_args()

    from bufferx.tools.batch import read_pairs_csv
    from bufferx.geometry import transform_errors

    truth = {p.case_id: p for p in read_pairs_csv(args.pairs)}
    details = [json.loads(line) for line in (args.run / "details.jsonl").read_text().splitlines() if line.strip()]
    print("| pair | RTE before -> after | RRE (deg) before -> after | ok before -> after | fitness before -> after | ICP s |")
    print("|---|---|---|---|---|---|")
    ok_before = ok_after = better = 0
    counted = 0
    for record in details:
        if record.get("method") != args.method or record["case_id"] not in truth:
            continue
        refinement = (record.get("extra") or {}).get("refinement")
        pair = truth[record["case_id"]]
        if refinement is None or record.get("T_target_source") is None:
            print(f"| {record['case_id']} | - | - | - | - | - |")
            continue
        T_after = np.array(record["T_target_source"])
        T_before = np.array(refinement["T_target_source_global"])
        rte0, rre0 = transform_errors(T_before, pair.T_target_source_gt)
        rte1, rre1 = transform_errors(T_after, pair.T_target_source_gt)
        tau_t, tau_r = pair.thresholds
        s0, s1 = rte0 < tau_t and rre0 < tau_r, rte1 < tau_t and rre1 < tau_r
        ok_before += s0
        ok_after += s1
        better += rte1 <= rte0 and rre1 <= rre0
        counted += 1
        seconds = (record.get("extra") or {}).get("timings", {}).get("refine", float("nan"))
        print(f"| {record['case_id']} | {rte0:.4f} -> {rte1:.4f} | {rre0:.2f} -> {rre1:.2f} | "
              f"{'yes' if s0 else 'no'} -> {'yes' if s1 else 'no'} | {refinement['fitness_before']:.3f} -> "
              f"{refinement['fitness']:.3f}{'' if refinement['accepted'] else ' (rejected)'} | {seconds:.2f} |")
    print(f"| **total** | | | **{ok_before}/{counted} -> {ok_after}/{counted}** | | |")
    print(f"\nboth errors lower or equal after ICP on {better} of {counted} pairs")


if __name__ == "__main__":
    main()
