"""``bufferx demo``: register the real LiDAR pair the package ships and show the result."""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from ..geometry import transform_errors

DEMO_FILE = "data/demo_pair.npz"
LICENCE_FILE = "data/demo_pair_LICENSE.txt"
# The one line ``bufferx demo`` prints; the full notice ships beside the pair (LICENCE_FILE).
ATTRIBUTION = "data: outdoor LiDAR scans from github.com/koide3/fast_gicp, BSD-3-Clause, (c) 2020 SMRT-AIST"


def demo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(source (N,3), target (M,3), T_target_source (4,4), meta) of the shipped real pair.

    Two consecutive outdoor LiDAR scans of koide3/fast_gicp (BSD-3-Clause, notice in
    ``demo_licence_text()``), every second point; T_target_source is the repository's reference
    pose (a registration estimate), mapping source points into the target frame.
    """
    with resources.files("bufferx").joinpath(DEMO_FILE).open("rb") as handle:
        data = np.load(handle)
        return (data["source"].astype(np.float64), data["target"].astype(np.float64),
                data["T_target_source"], json.loads(str(data["meta"])))


def demo_licence_text() -> str:
    """The licence notice of the shipped demo pair (BSD-3-Clause, fast_gicp)."""
    return resources.files("bufferx").joinpath(LICENCE_FILE).read_text(encoding="utf-8")


def run_demo(plot: Path, *, preset: str = "default", seed: int = 0) -> dict:
    from rich.console import Console
    from rich.markup import escape

    from ..api import register
    from .explain import inlier_summary
    from .progress import stage_spinner
    from .viz import plot_registration

    console = Console()
    source, target, T_gt, meta = demo_pair()
    console.print(f"[bold]bufferx demo[/bold]: real outdoor LiDAR pair ({meta['source_file']} -> {meta['target_file']}, "
                  f"1 point in {meta['thin_every']} kept), {len(source):,} / {len(target):,} points", highlight=False)
    notice = resources.files("bufferx").joinpath(LICENCE_FILE)
    console.print(f"[dim]{escape(ATTRIBUTION)}; full notice: {escape(str(notice))}[/dim]", highlight=False)
    with stage_spinner(label="bufferx demo") as progress:  # on a terminal only
        result = register(source, target, preset=preset, seed=seed, progress=progress)
    rte, rre = transform_errors(result.T_target_source, T_gt)
    max_rte, max_rre = meta["thresholds"]
    console.print(np.array2string(result.T_target_source, precision=4, suppress_small=True))
    verdict = "[green]success[/green]" if result.success else f"[red]not successful[/red] ({result.failure_reason})"
    console.print(f"{verdict}, confidence {result.confidence:.3f}: {inlier_summary(result)}, "
                  f"voxel {result.voxel_size:.4f} m, mode {result.mode}, solver {result.solver}, "
                  f"{result.timings['total']:.1f} s")
    right = rte <= max_rte and rre <= max_rre
    console.print(f"error against the repository's reference pose: RTE {rte:.3f} m, RRE {rre:.2f} deg "
                  f"({'within' if right else 'outside'} the {max_rte:g} m / {max_rre:g} deg LiDAR thresholds)")
    for warning in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    title = (f"bufferx demo: {'success' if result.success else 'not successful'}, confidence {result.confidence:.2f}, "
             f"{inlier_summary(result)}, voxel {result.voxel_size:.3f} m, RTE {rte:.3f} m, RRE {rre:.2f} deg")
    plot_registration(plot, source, target, result.T_target_source, title=title, voxel_size=result.voxel_size, unit="m")
    console.print(f"wrote {plot}")
    return {"rte": rte, "rre": rre, "success": result.success, "right": right}
