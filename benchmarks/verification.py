"""What the local verification (bufferx.verification, config.verify) does to the returned pose.

    python benchmarks/verification.py --csv ../shared/data/pairs.csv --csv runs/synth_test/pairs.csv \\
        --presets default,lite --out runs/verification.jsonl

One registration per pair and preset (the preset with ``verify.apply = False``, so the result is the
global pose), then the shipped verification and each variant in ``VARIANTS`` run on the same
downsampled clouds from that global pose (as the pipeline does: strided source sample, whole
target). Every pose is scored against the ground truth. One JSON line per (pair, preset), resumable;
then a Markdown table per variant: success of the global vs the verified pose, right -> wrong and
wrong -> right changes, poses worsened by more than 1 degree, median rotation / translation errors of
the poses right either way, median seconds of one verification.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

import bufferx
from bufferx.datasets import get_dataset, load_cloud
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.config import VerificationConfig
from bufferx.geometry import translate_frames
from bufferx.io import atomic_write
from bufferx.sampling import voxel_downsample
from bufferx.verification import TargetSurface, strided_sample, verify_pose

VARIANTS = {
    "shipped: cut-offs 3, 2, 1.5 v, Cauchy scale = cut-off / 2": VerificationConfig(),
    "cut-offs 6, 3, 2, 1.5 v": VerificationConfig(distances_voxels=(6.0, 3.0, 2.0, 1.5)),
    "cut-offs 4, 2, 1 v": VerificationConfig(distances_voxels=(4.0, 2.0, 1.0)),
    "shipped, 1,000-point sample": VerificationConfig(max_points=1000),
}


def _score(T: np.ndarray, pair) -> dict:
    rte, rre = registration_errors(T, pair.T_target_source_gt)
    return {"rte": rte, "rre": rre, "success": bool(is_success(rte, rre, pair.thresholds))}


def run_one(pair, preset: str, pipelines: dict) -> dict:
    if preset not in pipelines:
        cfg = bufferx.get_preset(preset).replace(verify={"apply": False})
        pipelines[preset] = bufferx.BufferX(cfg).load()
    source, target = load_cloud(pair.source), load_cloud(pair.target)
    result = pipelines[preset].register(source, target)
    record = {"case_id": pair.case_id, "domain": pair.domain, "preset": preset, "global": _score(result.T_target_source, pair)}
    # the pipeline's working frame: both clouds minus the target's centroid, downsampled at its voxel
    offset = target.mean(axis=0)
    voxel = result.voxel_size
    surface = TargetSurface(voxel_downsample(target - offset, voxel))
    T_work = translate_frames(result.T_target_source, -offset)
    for name, cfg in VARIANTS.items():
        sample = strided_sample(voxel_downsample(source - offset, voxel), cfg.max_points)
        start = time.perf_counter()
        out = verify_pose(sample, surface, T_work, voxel, cfg)
        seconds = time.perf_counter() - start
        record[name] = {**_score(translate_frames(out.T_target_source, offset), pair), "seconds": seconds,
                        "accepted": out.accepted}
    return record


def table(records: list[dict]) -> str:
    lines = ["| variant | registrations | global pose right | verified pose right | right -> wrong | wrong -> right | "
             "worse by > 1 deg | median RRE global / verified (deg) | median RTE global / verified | median s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in VARIANTS:
        rs = [r for r in records if name in r]
        if not rs:
            continue
        both = [r for r in rs if r["global"]["success"] and r[name]["success"]]
        med = lambda key, which: statistics.median(r[which][key] for r in both) if both else float("nan")  # noqa: E731
        lines.append(
            f"| {name} | {len(rs)} | {sum(r['global']['success'] for r in rs)} | {sum(r[name]['success'] for r in rs)} | "
            f"{sum(r['global']['success'] and not r[name]['success'] for r in rs)} | "
            f"{sum(r[name]['success'] and not r['global']['success'] for r in rs)} | "
            f"{sum(r[name]['rre'] > r['global']['rre'] + 1.0 for r in rs if r['global']['success'])} | "
            f"{med('rre', 'global'):.2f} / {med('rre', name):.2f} | {med('rte', 'global'):.3f} / {med('rte', name):.3f} | "
            f"{statistics.median(r[name]['seconds'] for r in rs):.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", action="append", required=True, help="pairs CSV (repeatable)")
    parser.add_argument("--presets", type=lambda s: [p for p in s.split(",") if p], default=["default", "lite"])
    parser.add_argument("--out", type=Path, default=Path("runs/verification.jsonl"))
    args = parser.parse_args(argv)
    records = [json.loads(line) for line in args.out.read_text().splitlines()] if args.out.exists() else []
    done = {(r["case_id"], r["preset"]) for r in records}
    pipelines: dict = {}
    shipped = next(iter(VARIANTS))
    for csv_path in args.csv:
        dataset = get_dataset("pairs", root=csv_path)
        for i in range(len(dataset)):
            pair = dataset[i]
            for preset in args.presets:
                if (pair.case_id, preset) in done:
                    continue
                record = run_one(pair, preset, pipelines)
                records.append(record)
                atomic_write(args.out, "".join(json.dumps(r) + "\n" for r in records))
                g, v = record["global"], record[shipped]
                print(f"{pair.case_id} {preset}: global {g['rre']:.2f} deg {'right' if g['success'] else 'wrong'} -> "
                      f"verified {v['rre']:.2f} deg {'right' if v['success'] else 'wrong'}", flush=True)
    print(table(records))


if __name__ == "__main__":
    main()
