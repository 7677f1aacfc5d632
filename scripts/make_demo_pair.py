"""Regenerate the simulated pair that ``bufferx demo`` ships (src/bufferx/data/demo_pair.npz).

    python scripts/make_demo_pair.py --seed 11 --kind rgbd

The pair comes from bufferx.synth only (no third-party data in the package).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bufferx.synth.pairs import make_pair

OUT = Path(__file__).resolve().parents[1] / "src" / "bufferx" / "data" / "demo_pair.npz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--kind", default="rgbd")
    parser.add_argument("--max-points", type=int, default=30_000)
    args = parser.parse_args()
    pair = make_pair(args.seed, kind=args.kind, max_points=args.max_points)
    meta = {"seed": args.seed, "kind": args.kind, "domain": pair.domain, "overlap": pair.overlap,
            "note": "simulated by bufferx.synth; T_target_source maps source points into the target frame"}
    np.savez_compressed(
        OUT,
        source=pair.source.astype(np.float32),
        target=pair.target.astype(np.float32),
        T_target_source=pair.T_target_source,
        meta=json.dumps(meta),
    )
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB): {len(pair.source)} / {len(pair.target)} points, overlap {pair.overlap:.2f}")


if __name__ == "__main__":
    main()
