"""``bufferx demo``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

from pathlib import Path

import typer


def demo_command(
    plot: Path = typer.Option(Path("bufferx_demo.png"), "--plot", help="before/after picture to write"),
    preset: str = typer.Option("default", "--preset", help="default or lite"),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Register the simulated pair shipped with the package, print the result, write a before/after PNG."""
    from ..demo import run_demo

    run_demo(plot, preset=preset, seed=seed)
