"""The early exit's judged steps in calibration records: what the shipped rule keeps, and what a model fitted on
the steps' own evidence would keep at the same precision.

    python benchmarks/investigations/screen_bar.py runs/confidence_steps/records.jsonl [--precision 0.99]

``bufferx calibrate`` records, per registration, each step the calibrated flag judged on the way (``steps``: the
compact screen, ``cascade`` true, and the full networks' first scale of an early exit), its evidence, the
confidence the shipped model gave it, whether it stopped there and whether its pose (before the verification) is
right. For each kind of step and preset this prints how many steps there are and how many are right, what the
shipped rule kept (right / wrong; records collected with ``early_exit.cascade_min_confidence`` set kept their
screens only above it), what the shipped model would keep at its own success threshold (the shipped rule, which
sets no bar), and what a logistic model of the same features, fitted on the calibration
split's steps of that kind (both presets, cross-validated by case as ``bufferx calibrate`` does), keeps at the
lowest threshold whose in-sample and cross-validated precision reach ``--precision`` and at the lowest with no
wrong step kept in-sample or cross-validated, on the calibration and the held-out split (a step whose distinct
rival fits significantly better is never kept, as in ``confidence.judge``). Nothing is written.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bufferx.evidence import Evidence
from bufferx.training import calibration as cal


def steps_of(records: list[dict], split: str, cascade: bool) -> list[dict]:
    """The judged steps of one kind, with their record's case, preset and split; the latest record per case."""
    out = []
    for record in cal.usable(records, split, None):
        for step in record.get("steps", ()):
            if step["cascade"] == cascade:
                out.append({**step, "case_id": record["case_id"], "preset": record["preset"], "kind": record["kind"]})
    return out


def fit(calib: list[dict], features: tuple[str, ...], params: dict):
    """-> (predict(rows) -> probabilities, in-sample p, cross-validated p) of a model fitted on ``calib``."""
    signs = [cal.FEATURE_SIGNS[f] for f in features]
    y = np.array([s["correct"] for s in calib], dtype=bool)
    X, fill = cal.imputed_design(calib, features, params)
    model = cal.fit_logistic(X, y, signs)
    p_cv = cal.cross_validated_probabilities(X, y, cal.case_folds(calib), signs)

    def probabilities(rows: list[dict]) -> np.ndarray:
        return cal.predict(cal.impute(cal.feature_matrix(rows, features, params), fill), *model)

    return probabilities, cal.predict(X, *model), p_cv


def kept(rows: list[dict], chosen: np.ndarray) -> str:
    right = sum(1 for s, c in zip(rows, chosen) if c and s["correct"])
    wrong = sum(1 for s, c in zip(rows, chosen) if c and not s["correct"])
    return f"{right} / {wrong}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("records", type=Path)
    parser.add_argument("--precision", type=float, default=0.99)
    args = parser.parse_args()
    from bufferx.confidence import load_model

    records = cal.read_records(args.records)
    shipped = load_model()
    features, params = tuple(shipped.features), dict(shipped.params)
    print(f"shipped model: threshold {shipped.threshold:.3f}; features {', '.join(features)}")
    print("| step | split | preset | steps | right | shipped rule kept (right / wrong) | "
          f"shipped model at its threshold {shipped.threshold:.3f}: kept | "
          f"refit, precision >= {args.precision:g}: kept | refit, none wrong: kept |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cascade, name in ((True, "compact screen"), (False, "full first scale")):
        calib = steps_of(records, "calibration", cascade)
        if len({s["correct"] for s in calib}) < 2:
            print(f"| {name} | calibration | | {len(calib)} | | (too few steps of both outcomes to fit) | | | |")
            continue
        probabilities, p_in, p_cv = fit(calib, features, params)
        y = np.array([s["correct"] for s in calib], dtype=bool)
        valid = np.array([bool(s["evidence"]["valid"]) for s in calib], dtype=bool)
        at_precision = cal.choose_threshold([p_in, p_cv], y, valid, args.precision)
        none_wrong = cal.choose_threshold([p_in, p_cv], y, valid, 1.0)
        for split in ("calibration", "heldout"):
            rows_all = calib if split == "calibration" else steps_of(records, split, cascade)
            for preset in sorted({s["preset"] for s in rows_all}):
                rows = [s for s in rows_all if s["preset"] == preset]
                p = probabilities(rows)
                # a valid solve whose distinct rival does not fit significantly better (the flag's one rule
                # outside its model, confidence.RIVAL_FITS_BETTER_CAP)
                ok = np.array([bool(s["evidence"]["valid"]) and not Evidence.from_dict(s["evidence"]).rival_fits_better
                               for s in rows], dtype=bool)
                print(f"| {name} | {split} | {preset} | {len(rows)} | {sum(s['correct'] for s in rows)} | "
                      f"{kept(rows, np.array([bool(s['exited']) for s in rows]))} | "
                      f"{kept(rows, np.array([s['confidence'] >= shipped.threshold for s in rows]))} | "
                      f"{kept(rows, (p >= at_precision) & ok)} (at {at_precision:.3f}) | "
                      f"{kept(rows, (p >= none_wrong) & ok)} (at {none_wrong:.3f}) |")


if __name__ == "__main__":
    main()
