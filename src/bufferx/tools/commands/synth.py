"""``bufferx synth``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def synth_command(
    out: Path = typer.Option(..., "--out", help="folder for clouds/ and pairs.csv (the CSV that register-many "
                                                "and 'benchmark pairs' read)"),
    n: int = typer.Option(12, "--n", help="number of pairs"),
    seed: int = typer.Option(0, "--seed", help="random seed; the same seed writes the same pairs"),
    kinds: Optional[str] = typer.Option(None, "--kinds", help="comma-separated pair kinds: rgbd, indoor_lidar, "
                                                              "outdoor_lidar, solid_state, object, hetero, rig, "
                                                              "handheld, cad, low_overlap (default: all; they take "
                                                              "turns)"),
    scaled: bool = typer.Option(False, "--scaled", help="photogrammetry-like sources at a random scale in [1/4, 4] "
                                                        "against object, RGB-D and indoor LiDAR scans; the CSV's "
                                                        "scale column holds the true s (register --scale estimate)"),
) -> None:
    """Write simulated scan pairs with exact ground truth (T_target_source) as pairs.csv + clouds."""
    if scaled:
        if kinds:
            raise typer.BadParameter("--scaled draws its own kinds (object, rgbd, indoor_lidar); leave out --kinds",
                                     param_hint="--kinds")
        from ...synth.scaled import write_scaled_pairs

        csv_path = write_scaled_pairs(out, n, seed=seed)
    else:
        from ...synth.pairs import write_pairs

        csv_path = write_pairs(out, n, seed=seed, kinds=kinds.split(",") if kinds else None, progress=True)
    from rich.console import Console

    Console(stderr=True).print(f"wrote {csv_path}")
