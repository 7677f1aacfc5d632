"""Multi-scan alignment (``bufferx.align``) on real scan sets, against chained pairwise registration.

    python benchmarks/align_sets.py --sets bunny [--preset lite] [--out runs/align_sets]

Sets (../shared/data/clouds):

* ``bunny``: the 10 Stanford bunny scans, each moved by a random rigid motion (seeded). Ground truth: the
  bun.conf of the original release is not in ../shared, so the 6 ring scans (bun000 ... bun315) take
  theirs from the chained pairs.csv ground truth (bun000 -> bun045 -> ... -> bun315); chin, ear_back,
  top2, top3 are aligned too but have no ground truth (reported as such).
* ``redkitchen``: the 3DMatch 7-scenes-redkitchen fragments cloud_bin_0, 1, 4 (pairs.csv ground truth).
* ``kitti07``: the 5 KITTI 07 frames of gtsam_points_kitti07 (no ground truth in ../shared: the two
  methods are compared with each other only).

Pose error of a scan: rotation error (deg) and the error of its centre's position (frame-independent;
as a share of the object's / scene's bounding-box diagonal). Target: within 15 deg and 5 %.
"Chained pairwise": scan i+1 registered to scan i, composed along the order (the same registrations,
read from the alignment's edges.csv, so it costs nothing extra).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CLOUDS = DATA / "clouds"


def _pairs_gt() -> dict[tuple[str, str], np.ndarray]:
    out = {}
    with (DATA / "pairs.csv").open() as handle:
        for row in csv.DictReader(handle):
            if row["T_target_source"].strip():
                out[(row["source"], row["target"])] = np.array([float(v) for v in row["T_target_source"].split()]).reshape(4, 4)
    return out


def bunny_set(seed: int):
    from bufferx.geometry import make_transform, random_rotation
    from bufferx.io import read_points

    gt = _pairs_gt()
    ring = ["bun000", "bun045", "bun090", "bun180", "bun270", "bun315"]
    others = ["chin", "ear_back", "top2", "top3"]
    base = "clouds/stanford_bunny_scans/"
    poses = {"bun000": np.eye(4)}  # T_bun000_scan
    for a, b in zip(ring, ring[1:]):  # pairs.csv: a -> b, T_b_a; so T_0_b = T_0_a @ inv(T_b_a)
        poses[b] = poses[a] @ np.linalg.inv(gt[(base + a + ".ply", base + b + ".ply")])
    rng = np.random.default_rng(seed)
    scans, truth, names = [], [], []
    for name in ring + others:
        points = read_points(CLOUDS / "stanford_bunny_scans" / f"{name}.ply")
        M = make_transform(random_rotation(rng), rng.uniform(-0.2, 0.2, 3))  # moved: x' = M x
        scans.append(points @ M[:3, :3].T + M[:3, 3])
        truth.append(poses[name] @ np.linalg.inv(M) if name in poses else None)
        names.append(name)
    return names, scans, truth


def redkitchen_set():
    from bufferx.io import read_points

    gt = _pairs_gt()
    files = ["clouds/teaser_fpfh/cloud_bin_0.ply", "clouds/smoothnet_demo/cloud_bin_1.ply", "clouds/teaser_fpfh/cloud_bin_4.ply"]
    truth = [np.eye(4), gt[(files[1], files[0])], gt[(files[2], files[0])]]
    return [Path(f).stem for f in files], [read_points(DATA / f) for f in files], truth


def kitti07_set():
    from bufferx.io import read_points

    files = sorted((CLOUDS / "gtsam_points_kitti07").glob("*_points.ply"))
    return [f.stem for f in files], [read_points(f) for f in files], [None] * len(files)


def pose_errors(T_est, T_gt, points):
    """(rotation deg, centre position error) of a pose."""
    from bufferx.geometry import rotation_error_deg

    c = points.mean(axis=0)
    shift = np.linalg.norm((T_est[:3, :3] @ c + T_est[:3, 3]) - (T_gt[:3, :3] @ c + T_gt[:3, 3]))
    return rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]), float(shift)


def chained(result, n):
    """Poses from scan i+1 -> i edges composed along the order (None after a missing link)."""
    edges = {(e.source, e.target): e.T_target_source for e in result.edges if e.origin == "registered"}
    poses = [np.eye(4)]
    for i in range(1, n):
        T = edges.get((i, i - 1))
        poses.append(None if T is None or poses[-1] is None or not np.isfinite(T).all() else poses[-1] @ T)
    return poses


def run_set(name, names, scans, truth, args):
    from bufferx.tools.align import align

    diagonal = float(np.linalg.norm(np.ptp(np.concatenate([s for s in scans]), axis=0)))  # moved: use GT world below
    start = time.perf_counter()
    result = align(scans, names=names, out=Path(args.out) / name, preset=args.preset, seed=args.seed,
                   workers=args.workers, progress=True)
    seconds = time.perf_counter() - start
    ref_gt = truth[0]
    world = [points @ T[:3, :3].T + T[:3, 3] for points, T in zip(scans, truth) if T is not None]
    if world:
        diagonal = float(np.linalg.norm(np.ptp(np.concatenate(world), axis=0)))
    chain = chained(result, len(scans))
    rows = []
    for i, scan_name in enumerate(names):
        row = {"scan": scan_name, "aligned": i in result.poses}
        if truth[i] is not None and ref_gt is not None:
            T_gt = np.linalg.inv(ref_gt) @ truth[i]
            for label, T in (("align", result.poses.get(i)), ("chained", chain[i])):
                if T is None:
                    row[label] = None
                    continue
                rot, shift = pose_errors(T, T_gt, scans[i])
                row[label] = {"rre_deg": round(rot, 3), "centre_err_share": round(shift / diagonal, 4),
                              "ok": bool(rot < 15 and shift < 0.05 * diagonal)}
        elif chain[i] is not None and i in result.poses:
            rot, shift = pose_errors(result.poses[i], chain[i], scans[i])
            row["align_vs_chained"] = {"rre_deg": round(rot, 3), "centre_diff_share": round(shift / diagonal, 4)}
        rows.append(row)
    summary = {"set": name, "scans": len(scans), "seconds": round(seconds, 1),
               "seconds_per_scan": round(seconds / len(scans), 2), "diagonal": diagonal,
               "align_ok": sum(1 for r in rows if isinstance(r.get("align"), dict) and r["align"]["ok"]),
               "chained_ok": sum(1 for r in rows if isinstance(r.get("chained"), dict) and r["chained"]["ok"]),
               "with_gt": sum(1 for r in rows if "align" in r), "unaligned": [names[i] for i in result.unaligned],
               "edges_used": sum(e.used for e in result.edges), "edges": len(result.edges),
               "feature_cache": result.feature_cache, "timings": result.timings, "per_scan": rows}
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sets", default="bunny", help="comma-separated: bunny, redkitchen, kitti07")
    parser.add_argument("--preset", default="lite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "runs" / "align_sets"))
    args = parser.parse_args(argv)
    loaders = {"bunny": lambda: bunny_set(args.seed), "redkitchen": redkitchen_set, "kitti07": kitti07_set}
    results = []
    for name in args.sets.split(","):
        summary = run_set(name, *loaders[name](), args)
        results.append(summary)
        sys.stdout.write(json.dumps(summary) + "\n")
        sys.stdout.flush()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
