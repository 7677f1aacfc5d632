"""Record (or compare) the poses bufferx returns on pairs CSVs: the check for behaviour-preserving changes.

    python benchmarks/pose_snapshot.py --csv ../shared/data/pairs.csv --csv runs/synth_test/pairs.csv \
        --presets default,lite --out runs/snapshot-before.json
    python benchmarks/pose_snapshot.py ... --out runs/snapshot-after.json --compare runs/snapshot-before.json
    python benchmarks/pose_snapshot.py ... --set early_exit.cascade=false --out runs/snapshot-no-cascade.json

``--set SECTION.FIELD=VALUE`` (repeatable) changes the presets' configuration (the value read as JSON where it
parses, else as a string); the keys stay the presets' names, so such a run compares with a plain one.

Each registration is written as soon as it ends (the file is rewritten atomically), so a killed run
resumes where it stopped. Each is also scored right up to symmetry (``right_sym``, as ``bufferx benchmark``'s
``success_sym``); a file written without that field gets it from its poses, without registering again. The
comparison prints, per pair and preset, the largest absolute difference of the 4 x 4 pose, whether success and
the ground-truth verdict changed, and the totals.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import bufferx
from bufferx.config import get_preset
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.bench.metrics import fits_alike, is_success, registration_errors
from bufferx.io import atomic_write


def _key(csv: str, case: str, preset: str) -> str:
    return f"{Path(csv).parent.name}/{case}/{preset}"


def overrides(settings: list[str]) -> dict:
    """["early_exit.cascade=false", ...] -> {"early_exit": {"cascade": False}} (values as JSON where they parse)."""
    nested: dict = {}
    for setting in settings:
        path, sep, raw = setting.partition("=")
        if not sep or "." not in path:
            raise SystemExit(f"--set takes SECTION.FIELD=VALUE, got {setting!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        *sections, field = path.split(".")
        node = nested
        for section in sections:
            node = node.setdefault(section, {})
        node[field] = value
    return nested


def record(csvs: list[str], presets: list[str], out: Path, seed: int, changes: dict | None = None) -> dict:
    done = json.loads(out.read_text()) if out.exists() else {}
    configs = {preset: get_preset(preset).replace(**changes) if changes else None for preset in presets}
    for csv in csvs:
        dataset = PairsCsv(csv)
        for index in range(len(dataset)):
            pair = dataset[index]
            clouds = None
            for preset in presets:
                key = _key(csv, pair.case_id, preset)
                if key in done and "right_sym" in done[key]:
                    continue
                clouds = clouds or (load_cloud(pair.source), load_cloud(pair.target))
                if key in done:  # a file written before the field: scored from its pose, nothing registered
                    done[key]["right_sym"] = _right_sym(done[key]["right"], clouds, np.asarray(done[key]["T"]),
                                                        pair.T_target_source_gt)
                    atomic_write(out, json.dumps(done, indent=1))
                    continue
                result = bufferx.register(*clouds, preset=preset, config=configs[preset], seed=seed)
                rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
                right = is_success(rte, rre, pair.thresholds)
                done[key] = {"T": result.T_target_source.tolist(), "success": bool(result.success),
                             "right": bool(right), "confidence": float(result.confidence),
                             "right_sym": _right_sym(right, clouds, result.T_target_source, pair.T_target_source_gt),
                             "seconds": float(result.timings["total"]),
                             # the overlap pass's part of them (docs/ALGORITHM.md section 1.8; 0 when it did not run)
                             "overlap_pass_seconds": float(result.timings.get("overlap pass", 0.0)),
                             # the default's compact screen (early_exit.cascade) gave the pose
                             "cascade_kept": any(step.cascade and step.exited for step in result.trace)}
                atomic_write(out, json.dumps(done, indent=1))
                print(f"{key}: right={right} success={result.success} conf={result.confidence:.3f}", flush=True)
    for preset in presets:
        runs = [v for k, v in done.items() if k.endswith("/" + preset)]
        print(f"{preset}: right {sum(v['right'] for v in runs)} / {len(runs)}, right up to symmetry "
              f"{sum(bool(v.get('right_sym')) for v in runs)}, flagged {sum(v['success'] for v in runs)}, "
              f"wrong flagged {sum(v['success'] and not v['right'] for v in runs)}")
    return done


def _right_sym(right: bool, clouds: tuple, T: np.ndarray, T_gt: np.ndarray) -> bool | None:
    """Right up to symmetry, as ``bufferx benchmark`` scores it (``success_sym``): strictly right, or fitting the
    target as closely as the truth (``metrics.fits_alike``); None when the truth lands no point."""
    fit = fits_alike(*clouds, T, T_gt)
    return None if fit is None else bool(right or fit.alike)


def compare(after: dict, before: dict, tolerance: float) -> None:
    changed = []
    for key in sorted(set(after) & set(before)):
        a, b = after[key], before[key]
        diff = float(np.abs(np.asarray(a["T"]) - np.asarray(b["T"])).max())
        flags = [f"right {b['right']}->{a['right']}"] if a["right"] != b["right"] else []
        flags += [f"success {b['success']}->{a['success']}"] if a["success"] != b["success"] else []
        if diff > tolerance or flags:
            changed.append(key)
        kept = " (compact screen kept)" if a.get("cascade_kept") else ""
        print(f"{key:70s} max|dT| {diff:.2e} {' '.join(flags)}{kept}")
    for name, d in (("before", before), ("after", after)):
        print(f"{name}: right {sum(v['right'] for v in d.values())}/{len(d)}, "
              f"flagged success {sum(v['success'] for v in d.values())}, "
              f"wrong flagged success {sum(v['success'] and not v['right'] for v in d.values())}")
    print(f"{len(changed)} of {len(set(after) & set(before))} registrations differ by more than {tolerance:g}")
    kept = [key for key in set(after) & set(before) if after[key].get("cascade_kept")]
    if kept:
        print(f"the compact screen gave {len(kept)} poses ({sum(not after[k]['right'] for k in kept)} wrong); of the "
              f"others {sum(k not in changed for k in set(after) & set(before) if k not in kept)} are unchanged")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", action="append", required=True)
    parser.add_argument("--presets", default="default,lite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--compare", type=Path)
    parser.add_argument("--tolerance", type=float, default=1e-6)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="change the presets' configuration (repeatable)")
    args = parser.parse_args()
    # a key names a CSV by its folder (``_key``): two CSVs in folders of one name (runs/moved/seed0,
    # runs/tilted10/seed0) would share keys, and the second would be skipped as recorded; record them apart
    folders = [Path(csv).parent.name for csv in args.csv]
    shared = sorted({name for name in folders if folders.count(name) > 1})
    if shared:
        parser.error(f"the --csv files in folders named {shared} would share their keys: pass them in separate runs "
                     "(separate --out files)")
    after = record(args.csv, args.presets.split(","), args.out, args.seed, overrides(args.set))
    if args.compare:
        compare(after, json.loads(args.compare.read_text()), args.tolerance)


if __name__ == "__main__":
    main()
