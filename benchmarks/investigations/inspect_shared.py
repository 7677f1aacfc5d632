"""Print the bootstrap estimates (``bufferx inspect``) for every pair of a pairs.csv as Markdown.

    python benchmarks/investigations/inspect_shared.py ../shared/data/pairs.csv > docs/INSPECT.md
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

from bufferx.tools.inspection import inspect_pair


def main(csv_path: str) -> None:
    root = Path(csv_path).resolve().parent
    print("# `bufferx inspect` on the shared pairs\n")
    print("Default configuration, seed 0; produced by `python benchmarks/investigations/inspect_shared.py ../shared/data/pairs.csv`.")
    print("Sphericity = l3/l1 of a 10 % sample; |v3.z| = alignment of the smallest principal axis with z;")
    print("radii are in metres (global / middle / local); points are raw / after voxel downsampling.\n")
    print("| case | domain | points src / tgt | downsampled src / tgt | sphericity src / tgt | abs(v3.z) src / tgt | voxel (m) | radii g / m / l (m) | mode |")
    print("|---|---|---|---|---|---|---|---|---|")
    with open(csv_path, newline="") as handle:
        for row in csv.DictReader(handle):
            report = inspect_pair(str(root / row["source"]), str(root / row["target"]))
            s, t = report["clouds"]["source"], report["clouds"]["target"]
            radii = " / ".join(f"{v:.3f}" for v in report["radii"].values())
            print(f"| {row['case_id']} | {row['domain']} | {s['points']:,} / {t['points']:,} | "
                  f"{s['points_downsampled']:,} / {t['points_downsampled']:,} | {s['sphericity']:.3f} / {t['sphericity']:.3f} | "
                  f"{s['abs_cos_v3_z']:.3f} / {t['abs_cos_v3_z']:.3f} | {report['voxel_size']:.4f} | {radii} | {report['mode']} |")
            sys.stdout.flush()


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/pairs.csv")
