"""``bufferx register``: the Typer command (registered in tools/cli.py). Heavy imports stay inside the body."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from ..options import (ConfigFileOption, DeviceOption, PresetOption, RefineOption, ScaleOption, UnitsOption,
                       WeightsOption)
from ..outputs import Output, check_outputs, write_together


def register_command(
    source: str = typer.Argument(..., help="source cloud (ply, pcd, xyz/txt/csv, npy/npz, KITTI .bin, las/laz, e57)"),
    target: str = typer.Argument(..., help="target cloud; the result maps source points into this cloud's frame"),
    json_output: bool = typer.Option(False, "--json", help="print one JSON object on stdout (logs go to stderr)"),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="write the 4x4 T_target_source as text"),
    preset: PresetOption = "default",
    config_file: ConfigFileOption = None,
    seed: int = typer.Option(0, "--seed", help="random seed; the same seed gives the same transform"),
    weights: WeightsOption = None,
    device: DeviceOption = "auto",
    strict: bool = typer.Option(False, "--strict", help="exit 1 when the registration is judged unsuccessful"),
    refine: RefineOption = None,
    units: UnitsOption = None,
    scale: ScaleOption = None,
    plot: Optional[Path] = typer.Option(None, "--plot", help="write a before/after PNG (.png): two views chosen "
                                                             "from the target's shape, source coloured by its "
                                                             "distance to the target"),
    html: Optional[Path] = typer.Option(
        None, "--html", help="write a self-contained interactive 3D viewer page (.html), no network needed"),
    aligned: Optional[Path] = typer.Option(
        None, "--aligned", help="write the source moved into the target frame by T_target_source: all its "
                                "points, in the input units (.ply, .pcd, .xyz, .txt, .npy)"),
    init: Optional[Path] = typer.Option(
        None, "--init", help="a rough T_target_source to start from (text: 4 rows of 4 numbers, 16 numbers on one "
                             "line, or 3 rows of 4): local ICP from it, no network; the global registration only "
                             "when the local result is not judged a success (a note says how far the pose was)"),
) -> None:
    """Register SOURCE to TARGET and print T_target_source (maps source points into the target frame).

    The output files (-o, --plot, --html, --aligned) are checked before the registration and written together
    after it: all of them or, if one cannot be written, none.
    """
    from ...io import WRITE_EXTENSIONS

    # Checked before the registration, which takes seconds to minutes, so a typo costs nothing.
    outputs = {o.option: o for o in check_outputs(
        [Output("-o/--output", output), Output("--plot", plot, (".png",)), Output("--html", html, (".html", ".htm")),
         Output("--aligned", aligned, WRITE_EXTENSIONS)],
        inputs=(source, target))}
    if plot is not None:
        from ..viz import require_plotting

        require_plotting()  # the viz extra, checked without importing matplotlib
    from ...config import load_config
    from ...api import register as register_api

    from ..progress import stage_spinner

    T_init = None if init is None else read_initial_pose(init)  # a malformed file costs no registration
    cfg = load_config(preset, config_file, units=units)
    with stage_spinner(enabled=not json_output, label="bufferx register") as progress:  # a terminal only
        result = register_api(source, target, config=cfg, seed=seed, weights=weights, device=device, refine=refine,
                              scale=scale, progress=progress, init=T_init)
    written = write_together(_writers(source, target, result, outputs, cfg))
    for path in written:
        sys.stderr.write(f"wrote {path}\n")  # plain write: a path is not rich markup
    if json_output:
        sys.stdout.write(json.dumps(result.to_dict()) + "\n")
    else:
        _print_result(result)
    if strict and not result.success:
        raise typer.Exit(1)


def read_initial_pose(path: Path):
    """The ``--init`` file -> (4, 4) rigid transform: 16 numbers (4 rows of 4, or one line) or 12 (3 rows of 4, the
    last row 0 0 0 1 implied), space or comma separated, '#' lines skipped. ``InputFileError`` (exit 2) for a
    missing file, non-numeric text, another count or a matrix that is not rigid."""
    import re

    import numpy as np

    from ...errors import InputFileError
    from ...io import checked_rigid_transform
    from ...io.common import check_readable_file

    check_readable_file(path, "--init file")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the --init file: {exc}") from None
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    try:
        values = [float(token) for line in lines for token in re.split(r"[,\s]+", line) if token]
    except ValueError:
        raise InputFileError(f"{path}: the --init file holds a non-numeric value; expected a 4 x 4 matrix") from None
    if len(values) not in (12, 16):
        raise InputFileError(f"{path}: the --init file holds {len(values)} numbers; expected a 4 x 4 matrix (16 "
                             "numbers: 4 rows of 4 or one line) or 3 x 4 (12)")
    T = np.array(values, dtype=np.float64).reshape(-1, 4)
    if len(T) == 3:
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    return checked_rigid_transform(T, str(path), "the --init pose")


def _writers(source: str, target: str, result, outputs: dict[str, Output], cfg) -> list:
    """(output, function writing it at a given path) for each requested output of a finished registration."""
    writers = []
    if "-o/--output" in outputs:
        from ...io import write_transform

        writers.append((outputs["-o/--output"], lambda path: write_transform(path, result.T_target_source)))
    if "--aligned" in outputs:
        from ...geometry import transform_points
        from ...inputs import as_points
        from ...io import write_points

        def write_aligned(path: Path) -> None:
            # every finite point of the file as read, not the registration's capped or downsampled copy
            points = as_points(source, name="source").points
            write_points(path, transform_points(result.T_target_source, points))

        writers.append((outputs["--aligned"], write_aligned))
    if "--plot" in outputs or "--html" in outputs:
        from ...inputs import as_points
        from ..viz import registration_title

        # The registration read these files already; reading them again keeps the pipeline's API unchanged.
        source_points = as_points(source, name="source").points
        target_points = as_points(target, name="target").points
        title = registration_title(result, Path(source).name, Path(target).name)
        from ...inputs import units_found

        # lengths are in the input units: the one pinned, or the one "auto" (the default) found other than metres
        unit = cfg.input.units if cfg.input.units in ("m", "cm", "mm") else units_found(result.notes)
        if "--plot" in outputs:
            from ..viz import plot_registration

            writers.append((outputs["--plot"], lambda path: plot_registration(
                path, source_points, target_points, result.T_target_source, title=title,
                voxel_size=result.voxel_size, unit=unit)))
        if "--html" in outputs:
            from ..viewer import write_registration_viewer

            writers.append((outputs["--html"], lambda path: write_registration_viewer(
                path, source_points, target_points, result.T_target_source, title=title)))
    return writers


def _print_result(result) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from ..explain import inlier_summary, plain_reason

    console = Console()
    table = Table(title="bufferx: T_target_source (maps source into target)", show_header=False)
    for row in result.T_target_source:
        table.add_row(*[f"{v: .6f}" for v in row])
    console.print(table)
    if result.scale_estimate is not None:  # scale "estimate": T_target_source = [s R | t]
        console.print(f"scale s = {result.scale:.6g} (source units -> target units; prior "
                      f"{result.scale_estimate.prior:.4g})")
    status = "[green]success[/green]" if result.success else "[red]not successful[/red]"
    start = result.initial_pose
    if start is not None and start.path == "local":  # no matches, scales or solver inliers to report
        console.print(
            f"{status}  confidence {result.confidence:.3f}  registered locally from --init (no network): ICP moved it "
            f"{start.rotation_deg:.2f} deg and {start.translation:.4g}, overlap {result.inlier_ratio:.2f}  "
            f"voxel {result.voxel_size:.4f}  {result.timings.get('total', 0.0):.2f} s")
    else:
        console.print(
            f"{status}  confidence {result.confidence:.3f}  {inlier_summary(result)}  "
            f"voxel {result.voxel_size:.4f}  mode {result.mode}  scales {','.join(result.scales_used)}  "
            f"solver {result.solver}  {result.timings.get('total', 0.0):.2f} s"
        )
    if not result.success:
        console.print(f"why: {escape(plain_reason(result))}", highlight=False)
        if result.failure_reason:
            console.print(f"[dim](evidence: {escape(result.failure_reason)})[/dim]", highlight=False)
    if result.verification is not None:
        ver = result.verification
        console.print(
            f"verified: ICP moved the pose {ver.rotation_deg:.2f} deg, "
            f"overlap {ver.overlap:.2f}{'' if ver.accepted else '  (rejected: global pose kept)'}"
        )
    if result.refinement is not None:
        ref = result.refinement
        console.print(
            f"refine {ref.method} ({ref.variant}): fitness {ref.fitness_before:.3f} -> {ref.fitness:.3f}  "
            f"inlier rmse {ref.inlier_rmse_before:.4g} -> {ref.inlier_rmse:.4g} (within {ref.max_correspondence_distance:.4g})"
            f"{'' if ref.accepted else '  (rejected: global pose kept)'}  {result.timings.get('refine', 0.0):.2f} s"
        )
    err = Console(stderr=True)
    for warning in result.warnings:
        err.print(f"[yellow]warning:[/yellow] {warning}")
    for note in result.notes:
        err.print(f"[dim]note: {escape(note)}[/dim]", highlight=False)
