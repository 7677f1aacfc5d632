"""Kidnapped-robot localisation on the shared KITTI seq-00 frames: a submap found in a map with no prior.

    python benchmarks/localize_kitti.py [--preset default|lite] [--submap-radius 30] [--refine icp] [--json OUT.json]

The shared data hold seven KITTI frames (0, 3, 5, 10, 12, 14, 15) but ground-truth poses only for
frames 10 and 12 relative to 0 (pairs.csv, SemanticKITTI poses). So the map is frame 000000 plus
frame 000012 moved into frame 0 by its ground truth, and the submap is frame 000010 — a frame
the map was not built from, taken 7.5 m from frame 0 — cropped to ``--submap-radius`` metres
around its sensor, in its own frame. Ground truth: T_map_submap = T_0_10 from pairs.csv.
Prints the tiles, the winner, the pose error (RTE, RRE) and the time.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DATA, help="the shared data folder (pairs.csv, clouds/)")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--submap-radius", type=float, default=30.0, help="metres kept around the submap's sensor")
    parser.add_argument("--tile-factor", type=float, default=1.5)
    parser.add_argument("--overlap", type=float, default=0.5)
    parser.add_argument("--refine", default="icp", help="icp or none (ICP on the winning tile only)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures as JSON (atomic)")
    args = parser.parse_args()

    from bufferx.tools.batch import read_pairs_csv
    from bufferx.geometry import transform_errors, transform_points
    from bufferx.io import atomic_write, read_points
    from bufferx.tools.localize import localize

    pairs = {p.case_id: p for p in read_pairs_csv(args.data / "pairs.csv")}
    p10 = pairs["outdoor_lidar_kitti00_000010_to_000000"]
    p12 = pairs["outdoor_lidar_kitti00_000012_to_000000"]
    frame0 = read_points(p10.target)
    frame12 = read_points(p12.source)
    frame10 = read_points(p10.source)
    map_points = np.concatenate([frame0, transform_points(p12.T_target_source_gt, frame12)])
    submap = frame10[np.linalg.norm(frame10[:, :2], axis=1) < args.submap_radius]
    T_map_submap_gt = p10.T_target_source_gt
    extent = np.ptp(map_points[:, :2], axis=0)
    print(f"map: frames 000000 + 000012 (GT), {len(map_points):,} points, {extent[0]:.0f} x {extent[1]:.0f} m; "
          f"submap: frame 000010 within {args.submap_radius:g} m, {len(submap):,} points")

    start = time.perf_counter()
    result = localize(submap, map_points, preset=args.preset, seed=args.seed, tile_factor=args.tile_factor,
                      overlap=args.overlap, refine=None if args.refine == "none" else args.refine,
                      progress=lambda done, total, label: print(f"  {label} done ({done}/{total}, "
                                                                f"{time.perf_counter() - start:.0f} s)", flush=True))
    seconds = time.perf_counter() - start
    rte, rre = transform_errors(result.T_map_submap, T_map_submap_gt)
    rte_global, rre_global = transform_errors(result.registration.T_target_source, T_map_submap_gt)

    print(f"\ntiles of {result.tile_size:.1f} m (submap diameter {result.submap_diameter:.1f} m, "
          f"x{args.tile_factor}, overlap {args.overlap}):")
    print("| tile | centre x, y (m) | points | inliers | RTE (m) | RRE (deg) | s | note |")
    print("|---|---|---|---|---|---|---|---|")
    for tile in result.tiles:
        if tile.T_map_submap is not None:
            t_rte, t_rre = transform_errors(tile.T_map_submap, T_map_submap_gt)
            errors = f"{t_rte:.2f} | {t_rre:.2f}"
        else:
            errors = "- | -"
        note = tile.skipped or tile.error or ("**winner**" if tile.index == result.best_tile else "")
        print(f"| {tile.index} | {tile.center_xy[0]:.1f}, {tile.center_xy[1]:.1f} | {tile.num_points:,} | "
              f"{tile.num_inliers if tile.skipped is None else '-'} | {errors} | {tile.seconds:.1f} | {note} |")
    figures = {
        "preset": args.preset, "submap_radius_m": args.submap_radius, "map_points": int(len(map_points)),
        "submap_points": int(len(submap)), "tiles": len(result.tiles),
        "tiles_registered": sum(t.skipped is None for t in result.tiles), "best_tile": result.best_tile,
        "success": result.success, "num_inliers": result.num_inliers, "runner_up_inliers": result.runner_up_inliers,
        "rte_m": rte, "rre_deg": rre, "rte_global_m": rte_global, "rre_global_deg": rre_global,
        "seconds": seconds, "timings": result.timings,
    }
    print(f"\nwinner tile {result.best_tile}: {result.num_inliers} inliers (runner-up elsewhere "
          f"{result.runner_up_inliers}), success {result.success}")
    print(f"pose error vs GT: global RTE {rte_global:.3f} m, RRE {rre_global:.3f} deg"
          + (f"; after ICP RTE {rte:.3f} m, RRE {rre:.3f} deg" if result.refinement is not None else ""))
    print(f"time: {seconds:.1f} s in all ({result.timings.get('tiles', 0.0):.1f} s registering tiles)")
    if args.json is not None:
        atomic_write(args.json, json.dumps(figures, indent=2) + "\n")
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())
