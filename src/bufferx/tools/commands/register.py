"""``bufferx register``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from ...errors import BufferXError


def register_command(
    source: str = typer.Argument(..., help="source cloud (ply, pcd, xyz/txt/csv, npy/npz, KITTI .bin, las/laz, e57)"),
    target: str = typer.Argument(..., help="target cloud; the result maps source points into this cloud's frame"),
    json_output: bool = typer.Option(False, "--json", help="print one JSON object on stdout"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="write the 4x4 T_target_source as text (atomic)"),
    preset: str = typer.Option("default", "--preset", help="default or lite"),
    config_file: Optional[Path] = typer.Option(None, "--config", help="JSON/YAML config file (overrides --preset)"),
    seed: int = typer.Option(0, "--seed", help="random seed; the same seed gives the same transform"),
    weights: Optional[str] = typer.Option(None, "--weights", help="weights file (own format or reference layout)"),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda"),
    strict: bool = typer.Option(False, "--strict", help="exit 1 when the registration is judged unsuccessful"),
    refine: Optional[str] = typer.Option(None, "--refine", help="icp: refine the global pose with Open3D GICP on the "
                                         "downsampled clouds (needs the open3d extra); none: off (default: the config's)"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="write a before/after PNG: top and side views (atomic)"),
    html: Optional[Path] = typer.Option(
        None, "--html", help="write a self-contained interactive 3D viewer page, no network needed (atomic)"),
) -> None:
    """Register SOURCE to TARGET and print T_target_source."""
    from ...config import load_config
    from ...pipeline import register as register_api

    # Checked before the registration, which takes seconds to minutes, so a typo costs nothing.
    _check_output_paths(inputs=(source, target), outputs={"-o/--output": output, "--plot": plot, "--html": html},
                        suffixes={"--plot": (".png",), "--html": (".html", ".htm")})
    cfg = load_config(preset, config_file)
    result = register_api(source, target, config=cfg, seed=seed, weights=weights, device=device, refine=refine)
    if output is not None:
        from ...io import write_transform

        write_transform(output, result.T_target_source)
    if json_output:
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    else:
        _print_result(result)
    if plot is not None or html is not None:
        _write_pictures(source, target, result, plot=plot, html=html)
    if strict and not result.success:
        raise typer.Exit(1)


def _check_output_paths(inputs: tuple[str, ...], outputs: dict[str, Optional[Path]],
                        suffixes: dict[str, tuple[str, ...]]) -> None:
    """Refuse outputs that would overwrite an input or each other, or whose extension does not match."""
    resolved_inputs = {Path(p).resolve() for p in inputs}
    seen: dict[Path, str] = {}
    for option, path in outputs.items():
        if path is None:
            continue
        allowed = suffixes.get(option)
        if allowed and path.suffix.lower() not in allowed:
            raise BufferXError(f"{option} {path}: the file name must end in {' or '.join(allowed)}")
        resolved = path.resolve()
        if resolved in resolved_inputs:
            raise BufferXError(f"{option} {path}: refusing to overwrite an input cloud")
        if resolved in seen:
            raise BufferXError(f"{option} {path}: the same file is already the {seen[resolved]} output")
        seen[resolved] = option


def _write_pictures(source: str, target: str, result, *, plot: Optional[Path], html: Optional[Path]) -> None:
    """The --plot PNG and the --html page of a finished registration; 'wrote ...' goes to stderr."""
    from ...inputs import as_points
    from ..viz import registration_title

    # The registration read these files already; reading them again keeps the pipeline's API unchanged.
    source_points = as_points(source, name="source").points
    target_points = as_points(target, name="target").points
    title = registration_title(result, Path(source).name, Path(target).name)
    if plot is not None:
        from ..viz import plot_registration

        plot_registration(plot, source_points, target_points, result.T_target_source, title=title)
        sys.stderr.write(f"wrote {plot}\n")  # plain write: a path is not rich markup
    if html is not None:
        from ..viewer import write_registration_viewer

        write_registration_viewer(html, source_points, target_points, result.T_target_source, title=title)
        sys.stderr.write(f"wrote {html}\n")


def _print_result(result) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title="bufferx: T_target_source (maps source into target)", show_header=False)
    for row in result.T_target_source:
        table.add_row(*[f"{v: .6f}" for v in row])
    console.print(table)
    status = "[green]success[/green]" if result.success else f"[red]not successful[/red] ({result.failure_reason})"
    console.print(
        f"{status}  inliers {result.num_inliers}/{result.num_correspondences}  voxel {result.voxel_size:.4f}  "
        f"mode {result.mode}  scales {','.join(result.scales_used)}  solver {result.solver}  "
        f"{result.timings.get('total', 0.0):.2f} s"
    )
    if result.verification is not None:
        ver = result.verification
        console.print(
            f"confidence {result.confidence:.3f}  verified: ICP moved the pose {ver['rotation_deg']:.2f} deg, "
            f"overlap {ver['overlap']:.2f}{'' if ver['accepted'] else '  [rejected: global pose kept]'}"
        )
    if result.refinement is not None:
        ref = result.refinement
        console.print(
            f"refine {ref.method} ({ref.variant}): fitness {ref.fitness_before:.3f} -> {ref.fitness:.3f}  "
            f"inlier rmse {ref.inlier_rmse_before:.4g} -> {ref.inlier_rmse:.4g} (within {ref.max_correspondence_distance:.4g})"
            f"{'' if ref.accepted else '  [rejected: global pose kept]'}  {result.timings.get('refine', 0.0):.2f} s"
        )
    err = Console(stderr=True)
    for warning in result.warnings:
        err.print(f"[yellow]warning:[/yellow] {warning}")
