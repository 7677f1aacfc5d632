"""Regenerate the real pair that ``bufferx demo`` ships (src/bufferx/data/demo_pair.npz) from ../shared.

    python scripts/make_demo_pair.py                       # defaults: the fast_gicp case of ../shared/data/pairs.csv
    python scripts/make_demo_pair.py --csv ../shared/data/pairs.csv --every 2

The pair: two consecutive outdoor LiDAR scans of koide3/fast_gicp (BSD-3; the notice is
src/bufferx/data/demo_pair_LICENSE.txt, shipped beside the file and printed by ``bufferx demo``),
with that case's reference T_target_source. Every ``--every``-th point in scan order is kept
(even thinning keeps the scan pattern), stored as float32 to keep the file under 1 MB.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bufferx.datasets.pairs_csv import read_pairs_csv
from bufferx.io import read_points

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "src" / "bufferx" / "data" / "demo_pair.npz"
CASE = "outdoor_lidar_fastgicp_251371071_to_251370668"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(ROOT.parent / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--case", default=CASE)
    parser.add_argument("--every", type=int, default=2, help="keep every N-th point of each scan (scan order)")
    args = parser.parse_args()
    row = next(r for r in read_pairs_csv(args.csv) if r.case_id == args.case)
    source = read_points(row.source)[:: args.every].astype(np.float32)
    target = read_points(row.target)[:: args.every].astype(np.float32)
    meta = {"case_id": row.case_id, "domain": row.domain, "gt_kind": row.gt_kind,
            "source_file": Path(row.source_text).name, "target_file": Path(row.target_text).name,
            "thin_every": args.every, "thresholds": list(row.thresholds) if row.thresholds else None,
            "origin": "koide3/fast_gicp data/ (https://github.com/koide3/fast_gicp)",
            "licence": "BSD-3-Clause, Copyright (c) 2020, SMRT-AIST (data/demo_pair_LICENSE.txt)",
            "note": "reference T_target_source = the repository's relative.txt (a registration estimate); "
                    "it maps source points into the target frame"}
    np.savez_compressed(OUT, source=source, target=target, T_target_source=row.T_target_source_gt,
                        meta=json.dumps(meta))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB): {len(source)} / {len(target)} points")


if __name__ == "__main__":
    main()
