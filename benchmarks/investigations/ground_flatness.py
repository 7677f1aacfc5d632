"""How far each LiDAR-like pair's up directions can be trusted: ground flatness against up error.

    python benchmarks/investigations/ground_flatness.py ../shared/data/pairs.csv runs/synth_test/pairs.csv runs/synth_new/pairs.csv

For every LiDAR-like pair (object, RGB-D and CAD cases skipped): each cloud's tilt (``estimate_up``
from its own z), its ``ground_flatness`` (l3 / l2 of its lowest 20 % of downsampled points) and the
up error: the angle between the source's up mapped by the ground-truth rotation and the target's up.
The bootstrap runs as the pipeline's does (``tilt_rule="lrf"``, so the clouds are not levelled first).
Prints a Markdown table (BENCHMARKS.md, "Tilted sensors").
"""
from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from bufferx.bootstrap import ground_flatness, run_bootstrap, tilt_deg
from bufferx.config import BufferXConfig
from bufferx.datasets import get_dataset, load_cloud
from bufferx.inputs import prepare_pair

SKIPPED = ("obj_", "rgbd", "object", "cad")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", nargs="+", help="pairs CSVs")
    args = parser.parse_args()
    cfg = BufferXConfig()
    bootstrap_cfg = dataclasses.replace(cfg.bootstrap, tilt_rule="lrf")
    print("| pair | mode | tilt source / target (deg) | ground flatness source / target | up error (deg) |")
    print("|---|---|---|---|---|")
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
            mapped = pair.T_target_source_gt[:3, :3] @ up_s
            error = math.degrees(math.acos(min(1.0, abs(float(mapped @ up_t)))))
            flat = [ground_flatness(down, boot.up[role], cfg.bootstrap.up_lowest_share)
                    for role, down in (("source", boot.source_down), ("target", boot.target_down))]
            print(f"| {pair.case_id} | {boot.mode} | {tilt_deg(up_s):.1f} / {tilt_deg(up_t):.1f} | "
                  f"{flat[0]:.4f} / {flat[1]:.4f} | {error:.1f} |")


if __name__ == "__main__":
    main()
