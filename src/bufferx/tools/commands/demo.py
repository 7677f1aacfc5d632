"""``bufferx demo``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

from pathlib import Path

import typer

from ..options import PresetName
from ..outputs import Output, check_outputs


def demo_command(
    plot: Path = typer.Option(Path("bufferx_demo.png"), "--plot", help="the before/after picture to write (.png)"),
    preset: PresetName = typer.Option("default", "--preset", help="default, or lite (faster)"),
    seed: int = typer.Option(0, "--seed", help="random seed; the same seed gives the same transform"),
) -> None:
    """Register the real outdoor LiDAR pair shipped with the package (fast_gicp scans, BSD-3), print the result
    and its error against the reference pose, write a before/after PNG. On a terminal a spinner names the stage."""
    check_outputs([Output("--plot", plot, (".png",))])  # before the registration: a bad path costs nothing
    from ..demo import run_demo

    run_demo(plot, preset=preset, seed=seed)
