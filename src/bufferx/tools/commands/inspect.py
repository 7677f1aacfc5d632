"""``bufferx inspect``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import math
import sys
from typing import Optional

import typer

from ..options import ConfigFileOption, PresetOption, UnitsOption


def inspect_command(
    source: str = typer.Argument(..., help="a cloud file"),
    target: Optional[str] = typer.Argument(None, help="optional second cloud (the pair decides the mode)"),
    json_output: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    seed: int = typer.Option(0, "--seed", help="random seed of the subsampling; the same seed gives the same "
                                                "estimates as 'bufferx register' with that seed"),
    preset: PresetOption = "default",
    config_file: ConfigFileOption = None,
    units: UnitsOption = None,
) -> None:
    """Print the geometric bootstrap estimates: points, sphericity, voxel size, radii, mode.

    They are the estimates 'bufferx register' makes with the same --preset, --config, --units and --seed.
    """
    from ...config import load_config
    from ..inspection import inspect_pair

    report = inspect_pair(source, target, config=load_config(preset, config_file, units=units), seed=seed)
    if json_output:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="bufferx inspect")
    table.add_column("")
    for role in report["clouds"]:
        table.add_column(role)
    clouds = report["clouds"].values()
    table.add_row("file", *[c["file"] for c in clouds])
    table.add_row("points", *[f"{c['points']:,}" for c in clouds])
    table.add_row("downsampled", *[f"{c['points_downsampled']:,}" for c in clouds])
    table.add_row("sphericity", *[f"{c['sphericity']:.4f}" for c in clouds])
    table.add_row("|v3 . z|", *[f"{c['abs_cos_v3_z']:.3f}" for c in clouds])
    table.add_row("extent along v3", *[f"{c['extent_v3']:.3f}" for c in clouds])
    table.add_row("up tilt from z (deg)", *["-" if c.get("up") is None else
                                            f"{math.degrees(math.acos(min(1.0, abs(c['up'][2])))):.2f}" for c in clouds])
    Console().print(table)
    radii = ", ".join(f"{k} {v:.3f}" for k, v in report["radii"].items())
    reference = f"  (reference cloud: {report['reference']})" if target is not None else ""  # one cloud: no pair
    units = f"  units {report['units']}" if report["units"] else ""
    if target is not None and report.get("up_disagreement_deg") is not None:
        reference += f"  up directions {report['up_disagreement_deg']:.2f} deg apart"
    Console().print(f"voxel {report['voxel_size']:.4f}  radii {radii}  mode {report['mode']}{reference}  "
                    f"median point spacing {report['spacing']:.4g}{units}")
    err = Console(stderr=True)
    for warning in report["warnings"]:
        err.print(f"[yellow]warning:[/yellow] {warning}", highlight=False)
    for note in report["notes"]:
        err.print(f"[dim]note: {note}[/dim]", highlight=False)
