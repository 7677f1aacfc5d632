"""``bufferx align``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer

from ..options import (ConfigFileOption, DeviceOption, PresetOption, RayOption, RefineOption, UnitsOption,
                       WeightsOption, WorkersOption)


def align_command(
    scans: List[str] = typer.Argument(..., metavar="SCAN...", help="two or more clouds (any format register reads), "
                                      "or one ROS bag (.bag, a ROS 2 bag folder, .db3, .mcap) with --topic"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder: poses.csv, edges.csv (resumable), map.ply, "
                                                      "align.html, summary.json"),
    topic: Optional[str] = typer.Option(None, "--topic", help="the sensor_msgs/PointCloud2 topic of a bag"),
    every: int = typer.Option(1, "--every", help="a bag: take every N-th message of the topic"),
    reference: str = typer.Option("0", "--reference", help="the scan whose frame is the world (index or name)"),
    preset: PresetOption = "default",
    config_file: ConfigFileOption = None,
    seed: int = typer.Option(0, "--seed", help="random seed; the same seed gives the same poses"),
    weights: WeightsOption = None,
    device: DeviceOption = "auto",
    refine: RefineOption = None,
    units: UnitsOption = None,
    workers: WorkersOption = 0,
    ray: RayOption = None,
    neighbours: int = typer.Option(2, "--neighbours", help="sequences (> 12 scans): pair each scan with its next K"),
    sequence: bool = typer.Option(False, "--sequence", help="the scans are a trajectory in order: consecutive "
                                  "scans turn less than --max-step-turn, and the chain of consecutive edges judges "
                                  "the others (picks a registration's alternative pose or drops the edge)"),
    max_step_turn: float = typer.Option(90.0, "--max-step-turn", help="--sequence: the largest turn between "
                                        "consecutive scans and between an edge and the chain (degrees)"),
    min_confidence: float = typer.Option(0.3, "--min-confidence", help="edges below this confidence are not used"),
    map_voxel: Optional[float] = typer.Option(None, "--map-voxel", help="voxel of map.ply (default: the set's voxel)"),
    kitti: Optional[Path] = typer.Option(None, "--kitti", help="also write the poses as a KITTI trajectory file"),
    tum: Optional[Path] = typer.Option(None, "--tum", help="also write the poses as a TUM trajectory file"),
    json_output: bool = typer.Option(False, "--json", help="print the summary as one JSON object on stdout"),
    no_progress: bool = typer.Option(False, "--no-progress", help="no progress bar on stderr"),
) -> None:
    """Align many scans into one frame (T_world_scan per scan; world = the reference scan's frame)."""
    from ...config import load_config
    from ..align import GraphSettings, align

    cfg = load_config(preset, config_file, units=units)
    result = align(scans, out=out, config=cfg, seed=seed, weights=weights, device=device, reference=reference,
                   topic=topic, every=every, refine=refine,
                   workers=workers, ray=ray, neighbours=neighbours, sequence=sequence,
                   graph=GraphSettings(min_confidence=min_confidence, sequence_turn_deg=max_step_turn),
                   map_voxel=map_voxel, kitti=kitti, tum=tum, progress=not no_progress)
    summary = result.to_dict()
    if json_output:
        summary.pop("poses")
        sys.stdout.write(json.dumps(summary) + "\n")
        return
    edges = summary["edges"]
    sys.stdout.write(f"{summary['aligned']} of {len(result.names)} scans aligned in {summary['reference']}'s frame; "
                     f"{edges['used']} of {edges['total']} edges used\n")
    for name in summary["unaligned"]:
        sys.stdout.write(f"unaligned: {name} (joins no used edge to the reference)\n")
    sys.stdout.write(f"poses: {out / 'poses.csv'}\n")
