"""How far each LiDAR-like pair's up directions can be trusted: ground flatness against up error.

    python benchmarks/investigations/ground_flatness.py ../shared/data/pairs.csv runs/synth_test/pairs.csv runs/synth_new/pairs.csv
    python benchmarks/investigations/ground_flatness.py runs/synth60/pairs.csv --plane-voxels 1.5 --plane-voxels 4

For every LiDAR-like pair (object, RGB-D and CAD cases skipped): each cloud's tilt (``estimate_up``
from its own z), its ``ground_flatness`` (l3 / l2 of its lowest 20 % of downsampled points) and the
up error: the angle between the source's up mapped by the ground-truth rotation and the target's up.
The bootstrap runs as the pipeline's does (``tilt_rule="lrf"``, so the clouds are not levelled first).
Prints a Markdown table (BENCHMARKS.md, "Tilted sensors") and the up errors' median and tail.

``--plane-voxels T`` (repeatable) also measures the up error of a variant measured and not kept (BENCHMARKS.md,
"Tried and not kept"): each iteration of ``estimate_up`` takes the dominant plane of the lowest points (256
deterministic triples, inliers within T voxels, normals within 30 deg of the current up, refitted on the
inliers) instead of the plane fitted to all of them.
"""
from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from bufferx.bootstrap import ground_flatness, run_bootstrap, tilt_deg
from bufferx.bootstrap.gravity import up_start, ups_decide
from bufferx.config import BufferXConfig
from bufferx.datasets import get_dataset, load_cloud
from bufferx.geometry import pca
from bufferx.inputs import prepare_pair

SKIPPED = ("obj_", "rgbd", "object", "cad", "low_overlap")
PLANE_TRIPLES = 256
PLANE_MAX_TURN_DEG = 30.0


def dominant_plane_up(points: np.ndarray, start: np.ndarray, voxel: float, tolerance_voxels: float,
                      lowest_share: float = 0.2, iterations: int = 3) -> np.ndarray:
    """The variant of ``estimate_up`` (module docstring): points (N, 3) downsampled, start (3,) -> up (3,)."""
    up = start / np.linalg.norm(start)
    up = up if up[2] >= 0 else -up
    rng = np.random.default_rng(0)
    for _ in range(iterations):
        keep = max(3, math.ceil(lowest_share * len(points)))
        lowest = points[np.sort(np.argpartition(points @ up, keep - 1)[:keep])]
        a, b, c = (lowest[i] for i in rng.integers(0, len(lowest), size=(3, PLANE_TRIPLES)))
        normals = np.cross(b - a, c - a)
        length = np.linalg.norm(normals, axis=1)
        usable = length > 0
        normals[usable] /= length[usable, None]
        normals *= np.where(normals @ up < 0, -1.0, 1.0)[:, None]
        usable &= normals @ up >= math.cos(math.radians(PLANE_MAX_TURN_DEG))
        if not usable.any():
            break
        n, a = normals[usable], a[usable]
        distance = np.abs(n @ lowest.T - np.sum(n * a, axis=1)[:, None])
        inliers = lowest[distance[int(np.argmax((distance <= tolerance_voxels * voxel).sum(axis=1)))]
                         <= tolerance_voxels * voxel]
        _, axes = pca(inliers)
        up = axes[:, 2] if axes[:, 2] @ up >= 0 else -axes[:, 2]
    return up / np.linalg.norm(up)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def summary(name: str, errors: list[float]) -> str:
    e = np.asarray(errors)
    return (f"{name}: {len(e)} pairs, up error median {np.median(e):.2f} deg, over 2 deg {int((e > 2).sum())}, "
            f"over 5 deg {int((e > 5).sum())}, largest {e.max():.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", nargs="+", help="pairs CSVs")
    parser.add_argument("--plane-voxels", type=float, action="append", default=[],
                        help="also the dominant-plane variant with inliers within this many voxels (repeatable)")
    args = parser.parse_args()
    cfg = BufferXConfig()
    bootstrap_cfg = dataclasses.replace(cfg.bootstrap, tilt_rule="lrf")
    variants = [f"dominant plane, {t:g} voxels" for t in args.plane_voxels]
    print("| pair | mode | tilt source / target (deg) | ground flatness source / target | up error (deg) |"
          + "".join(f" {v} |" for v in variants))
    print("|---|---|---|---|---|" + "---|" * len(variants))
    errors: dict[str, list[float]] = {"shipped": [], **{v: [] for v in variants}}
    for csv in args.csv:
        dataset = get_dataset("pairs", root=csv)
        for i in range(len(dataset)):
            pair = dataset[i]
            if any(k in pair.case_id for k in SKIPPED):
                continue
            rng = np.random.default_rng(0)
            prepared = prepare_pair(load_cloud(pair.source), load_cloud(pair.target), cfg.input, rng)
            boot = run_bootstrap(prepared.source, prepared.target, bootstrap_cfg, rng, prepared.sensor_origin)
            up_s, up_t = boot.up["source"], boot.up["target"]
            R = pair.T_target_source_gt[:3, :3]
            error = angle_deg(R @ up_s, up_t)
            errors["shipped"].append(error)
            flat = [ground_flatness(down, boot.up[role], cfg.bootstrap.up_lowest_share)
                    for role, down in (("source", boot.source_down), ("target", boot.target_down))]
            cells = ""
            if variants:  # the shipped estimate's start, once per cloud for every tolerance
                disc_like = sum(shape.is_disc_like(bootstrap_cfg.sphericity_threshold)
                                for shape in boot.shapes.values())
                downs = (boot.source_down, boot.target_down)
                starts = [up_start(down, boot.shapes[role], bootstrap_cfg, ups_decide(disc_like, bootstrap_cfg))
                          for role, down in zip(("source", "target"), downs)]
            for tolerance, variant in zip(args.plane_voxels, variants):
                ups = [dominant_plane_up(down, start, boot.voxel_size, tolerance, cfg.bootstrap.up_lowest_share)
                       for down, start in zip(downs, starts)]
                errors[variant].append(angle_deg(R @ ups[0], ups[1]))
                cells += f" {errors[variant][-1]:.1f} |"
            print(f"| {pair.case_id} | {boot.mode} | {tilt_deg(up_s):.1f} / {tilt_deg(up_t):.1f} | "
                  f"{flat[0]:.4f} / {flat[1]:.4f} | {error:.1f} |{cells}")
    print()
    for name, values in errors.items():
        if values:
            print(summary(name, values))


if __name__ == "__main__":
    main()
