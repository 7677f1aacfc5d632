"""``bufferx demo``: register the simulated pair the package ships and show the result."""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from ..geometry import transform_errors


def demo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(source (N,3), target (M,3), T_target_source (4,4), meta) of the shipped simulated pair."""
    with resources.files("bufferx").joinpath("data/demo_pair.npz").open("rb") as handle:
        data = np.load(handle)
        return (data["source"].astype(np.float64), data["target"].astype(np.float64),
                data["T_target_source"], json.loads(str(data["meta"])))


def run_demo(plot: Path, *, preset: str = "default", seed: int = 0) -> dict:
    from rich.console import Console

    from ..api import register
    from .viz import plot_registration

    console = Console()
    source, target, T_gt, meta = demo_pair()
    console.print(f"[bold]bufferx demo[/bold]: simulated {meta['domain']} pair (seed {meta['seed']}), "
                  f"{len(source):,} / {len(target):,} points, overlap {meta['overlap']:.0%}")
    result = register(source, target, preset=preset, seed=seed)
    rte, rre = transform_errors(result.T_target_source, T_gt)
    console.print(np.array2string(result.T_target_source, precision=4, suppress_small=True))
    verdict = "[green]success[/green]" if result.success else f"[red]not successful[/red] ({result.failure_reason})"
    console.print(f"{verdict}: {result.num_inliers} inliers of {result.num_correspondences} matches, "
                  f"voxel {result.voxel_size:.4f} m, mode {result.mode}, solver {result.solver}, "
                  f"{result.timings['total']:.1f} s")
    console.print(f"error against the simulator's ground truth: RTE {rte:.3f} m, RRE {rre:.2f} deg")
    for warning in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    title = (f"bufferx demo: {'success' if result.success else 'not successful'}, confidence {result.confidence:.2f}, "
             f"{result.num_inliers} inliers, voxel {result.voxel_size:.3f} m, RTE {rte:.3f} m, RRE {rre:.2f} deg")
    plot_registration(plot, source, target, result.T_target_source, title=title, voxel_size=result.voxel_size)
    console.print(f"wrote {plot}")
    return {"rte": rte, "rre": rre, "success": result.success}
