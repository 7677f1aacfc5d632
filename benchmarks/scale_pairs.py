"""``scale="estimate"`` on pairs at different scales (docs/ALGORITHM.md section 19).

    python benchmarks/scale_pairs.py --pairs ../shared/data/pairs.csv --out runs/scale/bench.json \
        [--parts shared,equal,synth] [--seed 0] [--synth-n 6] [--synth-dir runs/scale/synth]

shared: the object, CAD and RGB-D pairs of the CSV (domains object_scan, object_cad, indoor_rgbd_3dmatch),
each source scaled by a factor log-uniform in [1/4, 4] and moved by a random rotation and a shift of about
20 % of its extent (seeded per pair), registered with ``scale="estimate"``; right when the scale is within
2 % and the rotation / translation within the pair's thresholds (bench/metrics.py; the translation, a length
in the target frame, against the target-frame threshold). equal: the same motions at scale 1: the scale must
come back within 1 %. synth: ``bufferx synth --scaled`` pairs (a photogrammetry-like source against a scan),
bufferx against FPFH + RANSAC given the source rescaled by the true scale (the oracle), and as given, and
against the rigid bufferx pipeline given the oracle scale (what the scale estimate costs).

Each registration is stored as it ends (the JSON is rewritten atomically), so a killed run resumes.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import bufferx
from bufferx.bench.methods import get_method, resolve_peer_voxel
from bufferx.bench.metrics import registration_errors
from bufferx.datasets.pairs_csv import read_pairs_csv
from bufferx.geometry import random_rotation
from bufferx.io import atomic_write, read_points
from bufferx.similarity import similarity_parts

DOMAINS = ("object_scan", "object_cad", "indoor_rgbd_3dmatch")
MAX_SCALE = 4.0
SCALE_TOLERANCE = {"shared": 0.02, "equal": 0.01, "synth": 0.02}


def similarity_errors(T_est: np.ndarray, T_gt: np.ndarray) -> dict:
    """Scale error (relative), RTE (target units) and RRE (degrees) of two similarities (4, 4)."""
    s_est, R_est, t_est = similarity_parts(T_est)
    s_gt, R_gt, t_gt = similarity_parts(T_gt)
    rigid = lambda R, t: np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])  # noqa: E731
    rte, rre = registration_errors(rigid(R_est, t_est), rigid(R_gt, t_gt))
    return {"scale_est": s_est, "scale_gt": s_gt, "scale_error": s_est / s_gt - 1.0, "rte": rte, "rre": rre}


def moved_scaled(points: np.ndarray, rng: np.random.Generator, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """points (N, 3) -> (scale R points + t, M (4, 4) = [scale R | t])."""
    M = np.eye(4)
    M[:3, :3] = scale * random_rotation(rng)
    M[:3, 3] = rng.normal(size=3) * 0.2 * float(np.linalg.norm(np.ptp(points, axis=0))) * scale
    return points @ M[:3, :3].T + M[:3, 3], M


def run_bufferx(pipe, source, target) -> tuple[np.ndarray, dict]:
    start = time.perf_counter()
    result = pipe.register(source, target, seed=0)
    est = result.scale_estimate
    return result.T_target_source, {
        "seconds": time.perf_counter() - start, "success_flag": bool(result.success),
        "confidence": float(result.confidence), "mode": result.mode,
        "prior": None if est is None else est.prior,
        "passes": None if est is None else [p.to_dict() for p in est.passes]}


def judged(record: dict, thresholds: tuple[float, float], part: str) -> dict:
    rte_max, rre_max = thresholds
    record["right"] = bool(abs(record["scale_error"]) <= SCALE_TOLERANCE[part] and record["rte"] < rte_max
                           and record["rre"] < rre_max)
    return record


def shared_parts(rows, done: dict, save, pipe, seed: int, parts: list[str]) -> None:
    for part in [p for p in ("shared", "equal") if p in parts]:
        for index, row in enumerate(rows):
            key = f"{part}/{row.case_id}/bufferx"
            if key in done:
                continue
            rng = np.random.default_rng([seed, index])
            factor = float(np.exp(rng.uniform(-np.log(MAX_SCALE), np.log(MAX_SCALE))))
            source = read_points(row.source)
            target = read_points(row.target)
            moved, M = moved_scaled(source, rng, factor if part == "shared" else 1.0)
            T_gt = row.T_target_source_gt @ np.linalg.inv(M)
            T, extra = run_bufferx(pipe, moved, target)
            record = {**similarity_errors(T, T_gt), **extra, "factor": factor if part == "shared" else 1.0}
            if extra["prior"] is not None:
                record["prior_error"] = extra["prior"] / record["scale_gt"] - 1.0
            save(key, judged(record, row.thresholds, part))


def synth_part(done: dict, save, pipe, seed: int, n: int, folder: Path) -> None:
    from bufferx.synth.scaled import write_scaled_pairs

    rigid = bufferx.BufferX()

    csv_path = write_scaled_pairs(folder, n, seed=seed)
    rows = read_pairs_csv(csv_path)
    scales = {r["case_id"]: float(r["scale"]) for r in _csv_dicts(csv_path)}
    peer = get_method("fpfh-ransac")
    reason = peer.unavailable_reason()
    if reason is None:
        peer.prepare()
    for row in rows:
        source, target = read_points(row.source), read_points(row.target)
        s_gt = scales[row.case_id]
        T_gt = row.T_target_source_gt @ np.diag([s_gt, s_gt, s_gt, 1.0])
        key = f"synth/{row.case_id}/bufferx"
        if key not in done:
            T, extra = run_bufferx(pipe, source, target)
            record = {**similarity_errors(T, T_gt), **extra}
            record["prior_error"] = extra["prior"] / s_gt - 1.0
            save(key, judged(record, row.thresholds, "synth"))
        key = f"synth/{row.case_id}/bufferx-fixed-oracle-scale"  # the rigid pipeline given the true scale
        if key not in done:
            T, extra = run_bufferx(rigid, source * s_gt, target)
            save(key, judged({**similarity_errors(T @ np.diag([s_gt, s_gt, s_gt, 1.0]), T_gt), **extra},
                             row.thresholds, "synth"))
        if reason is not None:
            continue
        voxel, _ = resolve_peer_voxel(row.domain, target)
        for name, given in (("fpfh-ransac-oracle-scale", source * s_gt), ("fpfh-ransac", source)):
            key = f"synth/{row.case_id}/{name}"
            if key in done:
                continue
            start = time.perf_counter()
            out = peer.run(given, target, voxel_size=voxel, seed=0)
            T = out.T_target_source @ (np.diag([s_gt, s_gt, s_gt, 1.0]) if given is not source else np.eye(4))
            record = {**similarity_errors(T, T_gt), "seconds": time.perf_counter() - start, "peer_voxel": voxel}
            save(key, judged(record, row.thresholds, "synth"))


def _csv_dicts(path: Path) -> list[dict]:
    import csv

    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def summary(done: dict) -> str:
    lines = []
    groups: dict[tuple[str, str], list[dict]] = {}
    for key, record in done.items():
        if key.startswith("_"):
            continue
        part, _, method = key.split("/")
        groups.setdefault((part, method), []).append(record)
    for (part, method), records in sorted(groups.items()):
        right = sum(r["right"] for r in records)
        errors = np.abs([r["scale_error"] for r in records]) * 100
        prior = [abs(r["prior_error"]) * 100 for r in records if r.get("prior_error") is not None]
        seconds = np.median([r["seconds"] for r in records])
        line = (f"{part:7s} {method:26s} right {right} / {len(records)}  |scale error| % median {np.median(errors):.2f}"
                f" max {errors.max():.2f}  median s {seconds:.1f}")
        if prior:
            line += f"  |prior error| % median {np.median(prior):.1f} max {max(prior):.1f}"
        lines.append(line)
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default="../shared/data/pairs.csv")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--parts", default="shared,equal,synth")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--synth-n", type=int, default=6)
    ap.add_argument("--synth-dir", type=Path, default=Path("runs/scale/synth"))
    args = ap.parse_args()
    parts = args.parts.split(",")
    done = json.loads(args.out.read_text()) if args.out.exists() else {}
    done["_machine"] = {"cpu": platform.processor() or platform.machine(), "bufferx": bufferx.__file__}

    def save(key: str, record: dict) -> None:
        done[key] = record
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(args.out, json.dumps(done, indent=1, default=float))
        print(key, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in record.items() if k != "passes"},
              flush=True)

    pipe = bufferx.BufferX(bufferx.BufferXConfig().replace(scale="estimate"))
    rows = [r for r in read_pairs_csv(args.pairs) if r.domain in DOMAINS]
    shared_parts(rows, done, save, pipe, args.seed, parts)
    if "synth" in parts:
        synth_part(done, save, pipe, args.seed, args.synth_n, args.synth_dir)
    print(summary(done))


if __name__ == "__main__":
    main()
