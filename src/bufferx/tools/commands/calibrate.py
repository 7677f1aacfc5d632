"""``bufferx calibrate``: fit the calibrated success / confidence model (the package's data/confidence.json)
on simulated pairs (training/calibration.py). Resumable: records are appended as registrations finish."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer


def _names(text: str) -> tuple[str, ...]:
    return tuple(name.strip() for name in text.split(",") if name.strip())


def calibrate_command(
    out: Path = typer.Option(Path("runs/confidence"), "--out",
                             help="records.jsonl and report.md go here (runs/ is gitignored)"),
    calibration_pairs: int = typer.Option(204, "--calibration-pairs", help="simulated cases to fit on"),
    heldout_pairs: int = typer.Option(84, "--heldout-pairs", help="simulated cases to evaluate on only"),
    negative_every: int = typer.Option(4, "--negative-every",
                                       help="every k-th block of six cases has no overlap (4: 25 %)"),
    presets: str = typer.Option("default,lite", "--presets", help="presets to register with, comma-separated"),
    shared: str = typer.Option("../shared/data/pairs.csv", "--shared",
                               help="real pairs CSV for evaluation only ('' = none)"),
    workers: int = typer.Option(1, "--workers", help="registration processes (1 on a 2-core machine)"),
    max_minutes: Optional[float] = typer.Option(
        None, "--max-minutes", help="stop collecting cleanly after this long (then fit on what there is)"),
    fresh: bool = typer.Option(False, "--fresh", help="set the old records aside and start over"),
    fit_only: bool = typer.Option(False, "--fit-only", help="no new registrations"),
    no_fit: bool = typer.Option(False, "--no-fit", help="collect only"),
    no_write: bool = typer.Option(False, "--no-write", help="do not write the model JSON"),
    any_config: bool = typer.Option(
        False, "--any-config", help="fit on records of any preset configuration (with --fit-only: before a stale rerun)"),
    model_out: Optional[Path] = typer.Option(
        None, "--model-out", help="where to write the model JSON (default: the package's data/confidence.json)",
        show_default=False),
    precision: float = typer.Option(0.99, "--precision", help="the precision the threshold must reach"),
    cv_threshold: bool = typer.Option(
        False, "--cv-threshold", help="the threshold must also give the precision with cross-validated probabilities"),
    l2: float = typer.Option(1e-2, "--l2", help="ridge on the standardised coefficients"),
    features: Optional[str] = typer.Option(
        None, "--features", help="features of the model, comma-separated (default: the shipped model's)",
        show_default=False),
    agreement_rotation_deg: Optional[float] = typer.Option(
        None, "--agreement-rotation-deg", help="default: chosen from a grid by cross-validation", show_default=False),
    agreement_shift_voxels: Optional[float] = typer.Option(
        None, "--agreement-shift-voxels", help="default: chosen from a grid by cross-validation", show_default=False),
) -> None:
    """Fit the calibrated success / confidence model on simulated pairs and write its JSON; print the report."""
    from ...training.calibration import DEFAULT_FEATURES, DEFAULT_MODEL, CalibrationOptions, calibrate

    options = CalibrationOptions(
        out=out, calibration_pairs=calibration_pairs, heldout_pairs=heldout_pairs, negative_every=negative_every,
        presets=_names(presets), shared=shared, workers=workers, max_minutes=max_minutes, fresh=fresh,
        fit_only=fit_only, no_fit=no_fit, no_write=no_write, any_config=any_config,
        model_out=model_out if model_out is not None else DEFAULT_MODEL, precision=precision,
        cv_threshold=cv_threshold, l2=l2, features=_names(features) if features is not None else DEFAULT_FEATURES,
        agreement_rotation_deg=agreement_rotation_deg, agreement_shift_voxels=agreement_shift_voxels)
    run = calibrate(options)
    if run.report is not None:
        sys.stdout.write(run.report + "\n")
