"""What the cascade gives with its screens kept at the flag's own threshold (``early_exit.cascade_min_confidence =
None``) against a higher bar (``--bar``), on test sets whose full runs a pose snapshot holds.

    python benchmarks/investigations/screen_at_threshold.py --snapshot runs/eval/motions.json \
        --csv runs/moved/seed0/pairs.csv [--csv ...] --preset default [--out runs/screens/motions.json]

For every pair of the CSVs this runs the registration's screen alone (the bootstrap, then the compact screen of
the first scale with its verification and judgement: the attempt the pipeline keeps when the screen is kept,
the same pose and flag) and records its pose, rightness, success and confidence (``--out``, resumable). A
screen not kept leaves the pipeline's result bit for bit as without it, so with the snapshot of the full runs
(``benchmarks/pose_snapshot.py``, same keys, seed 0) the result at any bar is known exactly: the screen's when
it is a success at confidence >= the bar, else the snapshot's (taken at ``--bar``, so that row reproduces it).
Prints, for ``--bar`` and for the model's threshold: right, flagged, wrong flagged and the screens kept (wrong
among them).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import bufferx.pipeline as pipeline_module
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.config import get_preset
from bufferx.confidence import load_model
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.io import atomic_write


class _Screened(Exception):
    def __init__(self, result):
        super().__init__("the screen's attempt")
        self.result = result


def _screen_only(self, boot, prepared, models, seed, run):
    """``BufferX._register_from`` up to the screen's attempt, which it hands out instead of going on."""
    clouds = self._cloud_features(boot, prepared, models, seed, run)
    order = pipeline_module._scale_order(self.config)
    screened = self._attempt(boot, prepared, self._screen_models(), clouds, seed, run, order[:1], True)
    raise _Screened(screened.result)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--snapshot", type=Path, required=True)
    parser.add_argument("--csv", action="append", required=True)
    parser.add_argument("--preset", default="default")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--bar", type=float, default=0.95, help="the bar the snapshot's full runs kept screens at")
    args = parser.parse_args()
    snapshot = json.loads(args.snapshot.read_text())
    screens = json.loads(args.out.read_text()) if args.out and args.out.exists() else {}
    config = get_preset(args.preset)
    pipeline = pipeline_module.BufferX(config)
    if pipeline._screen_models() is None:
        parser.error(f"the {args.preset} preset has no screen")
    pipeline_module.BufferX._register_from = _screen_only
    for csv in args.csv:
        dataset = PairsCsv(csv)
        for i in range(len(dataset)):
            pair = dataset[i]
            key = f"{Path(csv).parent.name}/{pair.case_id}/{args.preset}"  # pose_snapshot's key
            if key in screens or key not in snapshot:
                continue
            try:
                pipeline.register(load_cloud(pair.source), load_cloud(pair.target), seed=0)
                raise RuntimeError(f"{key}: the registration ended before its screen")
            except _Screened as screened:
                result = screened.result
            rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
            screens[key] = {"right": bool(is_success(rte, rre, pair.thresholds)), "success": bool(result.success),
                            "confidence": float(result.confidence), "T": result.T_target_source.tolist()}
            if args.out:
                atomic_write(args.out, json.dumps(screens, indent=1))
    threshold = load_model().threshold
    bars = {"bar": args.bar, "the flag's threshold": threshold}
    print(f"| {args.preset} | registrations | right | flagged | wrong flagged | screens kept (wrong) |")
    print("|---|---|---|---|---|---|")
    for name, bar in bars.items():
        right = flagged = wrong_flagged = kept = kept_wrong = 0
        for key, screen in screens.items():
            full = snapshot[key]
            chosen = screen if screen["success"] and screen["confidence"] >= bar else full
            kept += chosen is screen
            kept_wrong += chosen is screen and not screen["right"]
            right += chosen["right"]
            flagged += chosen["success"]
            wrong_flagged += chosen["success"] and not chosen["right"]
        print(f"| {name} {bar:.3f} | {len(screens)} | {right} | {flagged} | {wrong_flagged} | {kept} ({kept_wrong}) |")


if __name__ == "__main__":
    main()
