"""``bufferx register-many``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from ..options import (ConfigFileOption, DeviceOption, PresetOption, RayOption, RefineOption, UnitsOption,
                       WeightsOption, WorkersOption)
from ..outputs import Output, check_outputs


def register_many_command(
    pairs: Path = typer.Argument(..., metavar="PAIRS.csv", help="CSV of pairs: source,target columns (paths relative to the CSV), optional "
                                           "case_id and T_target_source (ground truth, 16 numbers) - the shared "
                                           "pairs.csv format - or two columns per line without a header"),
    out: Path = typer.Option(..., "--out", "-o", help="results CSV (one row per pair, rewritten atomically after "
                                                      "each; a rerun skips the rows already there)"),
    preset: PresetOption = "default",
    config_file: ConfigFileOption = None,
    seed: int = typer.Option(0, "--seed", help="random seed for every pair"),
    weights: WeightsOption = None,
    device: DeviceOption = "auto",
    refine: RefineOption = None,
    units: UnitsOption = None,
    workers: WorkersOption = 0,
    ray: RayOption = None,
    retry_errors: bool = typer.Option(False, "--retry-errors", help="redo the rows that ended in an error"),
    json_output: bool = typer.Option(False, "--json", help="print the summary as one JSON object on stdout"),
    strict: bool = typer.Option(False, "--strict", help="exit 1 when any pair failed or was judged unsuccessful"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bar on stderr"),
) -> None:
    """Register every pair of PAIRS with one loaded model; write T_target_source per pair to --out (resumable)."""
    from rich.console import Console

    from ..batch import register_many
    from ...config import load_config

    check_outputs([Output("--out", out)], inputs=(pairs,))  # the folder, before the model loads
    cfg = load_config(preset, config_file, units=units)
    summary = register_many(pairs, out, config=cfg, seed=seed, weights=weights, device=device, refine=refine,
                            retry_errors=retry_errors, workers=workers, ray=ray, progress=not no_progress,
                            console=Console(stderr=True))
    if json_output:
        sys.stdout.write(json.dumps(summary.to_dict()) + "\n")
    else:
        gt = "" if summary.gt_successes is None else f", {summary.gt_successes} within the ground-truth thresholds"
        # every pair has a row: a pose (registered) or an error; successes count among the registered
        registered = summary.total - summary.errors
        errors = f"{summary.errors} error{'' if summary.errors == 1 else 's'}" + (
            " (see the error column)" if summary.errors else "")
        sys.stdout.write(
            f"{summary.total} pairs: {registered} registered ({summary.successes} successful{gt}), {errors}; "
            f"this run: {summary.ran} run, {summary.skipped} already in {out}\n"
        )
        sys.stdout.write(f"results: {summary.out}\n")
    if strict and (summary.errors or summary.successes < summary.total):
        raise typer.Exit(1)
