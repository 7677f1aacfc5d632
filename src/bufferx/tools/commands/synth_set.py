"""``bufferx synth-set``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

from pathlib import Path

import typer


def synth_set_command(
    out: Path = typer.Option(..., "--out", help="folder for clouds/scan_*.ply, poses.csv (ground truth) and scan_set.json"),
    n: int = typer.Option(6, "--n", help="number of scans"),
    kind: str = typer.Option("object", "--kind", help="object (turntable), street (LiDAR on a car; round the street's circuit when longer than the street) or loop (once round the circuit: the last scan meets the first)"),
    seed: int = typer.Option(0, "--seed"),
    resolution: float = typer.Option(1.0, "--resolution", help="ray-count factor of the sensor"),
) -> None:
    """Write a simulated multi-scan set with exact poses (T_world_scan, first scan = world) for bufferx align."""
    from rich.console import Console

    from ...synth.scan_sets import make_scan_set, write_scan_set

    path = write_scan_set(out, make_scan_set(seed, kind, n, resolution=resolution))
    Console(stderr=True).print(f"wrote {path}")
