"""``bufferx localize``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from ..options import (UNITS_HELP, ConfigFileOption, DeviceOption, PresetOption, RefineMethod, UnitsName,
                       WeightsOption)
from ..outputs import Output, check_outputs


def localize_command(
    submap: str = typer.Argument(..., metavar="SUBMAP", help="local submap (its own frame, z up): what the robot sees now"),
    map_path: str = typer.Argument(..., metavar="MAP", help="the large map (z up); the result maps submap into it"),
    json_output: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="write the 4x4 T_map_submap as text (atomic)"),
    preset: PresetOption = "default",
    config_file: ConfigFileOption = None,
    seed: int = typer.Option(0, "--seed", help="random seed"),
    weights: WeightsOption = None,
    device: DeviceOption = "auto",
    tile_factor: float = typer.Option(1.5, "--tile-factor", help="tile side = this x the submap's horizontal diameter"),
    overlap: float = typer.Option(0.5, "--overlap", help="share of a tile its neighbour covers, in [0, 1)"),
    refine: Optional[RefineMethod] = typer.Option(None, "--refine", help="icp: refine the winning pose with Open3D GICP "
                                                                "(needs the open3d extra)"),
    strict: bool = typer.Option(False, "--strict", help="exit 1 when the winning registration is judged unsuccessful"),
    units: Optional[UnitsName] = typer.Option(None, "--units", help="of the submap and the map: " + UNITS_HELP,
                                              show_default=False),
) -> None:
    """Localise SUBMAP in MAP without an initial guess (tiles of the map, best registration wins): T_map_submap."""
    from rich.console import Console
    from rich.table import Table

    from ...config import load_config
    from ..localize import localize

    check_outputs([Output("-o/--output", output)], inputs=(submap, map_path))  # before the slow part
    cfg = load_config(preset, config_file, units=units)
    err = Console(stderr=True)
    progress = None if json_output else (lambda done, total, label: err.print(f"localize: {label} done ({done}/{total})"))
    result = localize(submap, map_path, config=cfg, seed=seed, weights=weights, device=device,
                      tile_factor=tile_factor, overlap=overlap, refine=refine, progress=progress)
    if output is not None:
        from ...io import write_transform

        write_transform(output, result.T_map_submap)
    if json_output:
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    else:
        console = Console()
        tiles = Table(title=f"tiles of side {result.tile_size:.1f} (submap diameter {result.submap_diameter:.1f})")
        for column in ("tile", "centre x, y", "points", "inliers", "confidence", "s", "note"):
            tiles.add_column(column)
        for tile in result.tiles:
            note = tile.skipped or tile.error or ("winner" if tile.index == result.best_tile else "")
            ran = tile.skipped is None and tile.error is None
            tiles.add_row(str(tile.index), f"{tile.center_xy[0]:.1f}, {tile.center_xy[1]:.1f}", f"{tile.num_points:,}",
                          str(tile.num_inliers) if ran else "-", f"{tile.confidence:.3f}" if ran else "-",
                          f"{tile.seconds:.1f}" if ran else "-", note)
        console.print(tiles)
        pose = Table(title="T_map_submap (maps submap points into the map frame)", show_header=False)
        for row in result.T_map_submap:
            pose.add_row(*[f"{v: .6f}" for v in row])
        console.print(pose)
        status = "[green]success[/green]" if result.success else "[red]not successful[/red]"
        console.print(f"{status}  tile {result.best_tile}  confidence {result.confidence:.3f} (runner-up elsewhere "
                      f"{result.runner_up_confidence:.3f})  inliers {result.num_inliers} (runner-up elsewhere "
                      f"{result.runner_up_inliers})  {result.timings.get('total', 0.0):.1f} s")
        if result.refinement is not None:
            ref = result.refinement
            console.print(f"refine {ref.method} ({ref.variant}) on tile {result.best_tile}: fitness "
                          f"{ref.fitness_before:.3f} -> {ref.fitness:.3f}{'' if ref.accepted else ' [rejected]'}  "
                          f"{result.timings.get('refine', 0.0):.2f} s")
        for warning in result.warnings:
            err.print(f"[yellow]warning:[/yellow] {warning}", markup=True, highlight=False)
    if strict and not result.success:
        raise typer.Exit(1)
