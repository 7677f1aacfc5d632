"""Choose BUFFER-X-Lite's first scale, early-exit threshold tau_N and keypoint count by figures.

    python benchmarks/investigations/lite_design.py --csv ../shared/data/pairs.csv --csv runs/synth_test/pairs.csv \\
        --keypoints 1500,750,400 --first middle,global --out runs/lite_design.jsonl

For every pair, keypoint count and first scale, runs the lite preset with early exit disabled
(all scales) and records, for the first scale alone and for all scales pooled: pose errors,
success by the pair's thresholds, the solver and consensus inlier counts and the time each
point took. One JSON line per run (resumable: finished runs are skipped). Then prints, per
setting and candidate tau_N, the success rate and median time that the early exit would give.
"""
from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np

import bufferx
from bufferx.datasets import get_dataset, load_cloud
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.config import get_preset


def run_one(pair, keypoints: int, first: str) -> dict:
    """The lite preset with an unreachable tau_N: the first scale is solved alone (its pose in
    ``result.trace[0]``), then all scales pooled (the result's global pose, before the verification)."""
    cfg = get_preset("lite").replace(
        keypoints={"num_keypoints": keypoints}, early_exit={"first_scale": first, "min_inliers": 10**9}
    )
    bx = bufferx.BufferX(cfg).load()
    source, target = load_cloud(pair.source), load_cloud(pair.target)
    result = bx.register(source, target)
    alone, last = result.trace[0], result.trace[-1]
    pooled_pose = result.verification.T_target_source_global if result.verification else result.T_target_source
    stages = [
        {"T": alone.T_target_source, "inliers": alone.num_solver_inliers, "consensus": alone.num_consensus,
         "correspondences": alone.num_matches, "seconds": alone.elapsed_s},
        {"T": np.asarray(pooled_pose), "inliers": result.num_inliers, "consensus": result.evidence.num_consensus,
         "correspondences": result.num_correspondences, "seconds": last.elapsed_s},
    ]
    record = {"case_id": pair.case_id, "domain": pair.domain, "keypoints": keypoints, "first": first, "stages": []}
    for stage in stages:
        rte, rre = registration_errors(stage.pop("T"), pair.T_target_source_gt)
        stage.update(rte=rte, rre=rre, success=bool(is_success(rte, rre, pair.thresholds)))
        record["stages"].append(stage)
    record["total_seconds"] = result.timings["total"]
    return record


def summarise(records: list[dict]) -> None:
    settings = sorted({(r["keypoints"], r["first"]) for r in records}, key=lambda s: (-s[0], s[1]))
    print("| keypoints | first scale | tau_N | success | exits early | median s | first scale only | all scales |")
    print("|---|---|---|---|---|---|---|---|")
    for keypoints, first in settings:
        rows = [r for r in records if r["keypoints"] == keypoints and r["first"] == first]
        first_only = sum(r["stages"][0]["success"] for r in rows)
        pooled = sum(r["stages"][-1]["success"] for r in rows)
        for tau in (10, 20, 30, 50):
            ok, exits, seconds = 0, 0, []
            for r in rows:
                use = r["stages"][0] if r["stages"][0]["inliers"] >= tau else r["stages"][-1]
                exits += use is r["stages"][0]
                ok += use["success"]
                seconds.append(use["seconds"])
            print(f"| {keypoints} | {first} | {tau} | {ok}/{len(rows)} | {exits} | {statistics.median(seconds):.2f} | "
                  f"{first_only}/{len(rows)} | {pooled}/{len(rows)} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", action="append", required=True)
    parser.add_argument("--keypoints", default="1500,750,400")
    parser.add_argument("--first", default="middle,global")
    parser.add_argument("--out", default="runs/lite_design.jsonl")
    parser.add_argument("--summary-only", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    records = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    done = {(r["case_id"], r["keypoints"], r["first"]) for r in records}
    if not args.summary_only:
        for csv_path in args.csv:
            dataset = get_dataset("pairs", root=csv_path)
            for index in range(len(dataset)):
                pair = dataset[index]
                for keypoints in (int(k) for k in args.keypoints.split(",")):
                    for first in args.first.split(","):
                        if (pair.case_id, keypoints, first) in done:
                            continue
                        record = run_one(pair, keypoints, first)
                        records.append(record)
                        with out.open("a") as handle:
                            handle.write(json.dumps(record) + "\n")
                        s0, s1 = record["stages"][0], record["stages"][-1]
                        print(f"{pair.case_id[:40]:40s} k={keypoints} {first:6s} first ok={s0['success']} inl={s0['inliers']} "
                              f"cons={s0['consensus']} {s0['seconds']:.1f}s | all ok={s1['success']} {s1['seconds']:.1f}s", flush=True)
    summarise(records)


if __name__ == "__main__":
    main()
