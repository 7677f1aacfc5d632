"""Pictures that need no display: a before/after PNG (matplotlib, Agg backend).

The interactive 3D page lives in ``bufferx.tools.viewer``; both use the colours and the
subsampling defined here so a cloud looks the same in the PNG and in the page.
"""
from __future__ import annotations

from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import require
from ..geometry import transform_points

# One colour per role, shared by the PNG and the HTML viewer (matplotlib's tab:blue / tab:orange / tab:green).
CLOUD_COLOURS_RGB = {
    "target": (31, 119, 180),
    "aligned": (255, 127, 14),  # the source moved into the target frame by T_target_source
    "source": (44, 160, 44),  # the source as given, in its own frame
}


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def thin_points(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> at most ``limit`` rows, a uniform random subset in the original order."""
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


def registration_title(result: Any, source_label: str = "source", target_label: str = "target") -> str:
    """One line for a picture of ``result`` (a RegistrationResult): the inputs, inlier count and voxel size."""
    verdict = "success" if result.success else f"not successful ({result.failure_reason})"
    return (f"bufferx: {source_label} -> {target_label}: {result.num_inliers} inliers of "
            f"{result.num_correspondences} matches, estimated voxel {result.voxel_size:.4g}, {verdict}")


def plot_registration(
    path: str | Path,
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    *,
    title: str = "",
    max_points: int = 30_000,
) -> Path:
    """Write a PNG atomically: top (x-y) and side (x-z) views, before (identity) and after (T_target_source).

    source (N, 3) in its own frame, target (M, 3); each thinned to ``max_points``.
    Before: the source as given; after: the source moved by T_target_source (orange); target in blue.
    """
    from ..io import atomic_write  # the package's one atomic writer (temp file in the folder, os.replace)

    matplotlib = require("matplotlib", "viz", "Plotting")
    matplotlib.use("Agg", force=True)  # headless: never ask for a display
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    src = thin_points(np.asarray(source, dtype=np.float64), max_points, rng)
    tgt = thin_points(np.asarray(target, dtype=np.float64), max_points, rng)
    aligned = transform_points(np.asarray(T_target_source, dtype=np.float64), src)
    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    views = (("top (x-y)", 0, 1), ("side (x-z)", 0, 2))
    panels = (("before", src, "source (as given)", CLOUD_COLOURS_RGB["source"]),
              ("after", aligned, "source (aligned)", CLOUD_COLOURS_RGB["aligned"]))
    for col, (label, moved, moved_label, moved_rgb) in enumerate(panels):
        for row, (view, a, b) in enumerate(views):
            ax = axes[row, col]
            ax.scatter(tgt[:, a], tgt[:, b], s=0.2, c=_hex(CLOUD_COLOURS_RGB["target"]), alpha=0.5,
                       linewidths=0, label="target")
            ax.scatter(moved[:, a], moved[:, b], s=0.2, c=_hex(moved_rgb), alpha=0.5, linewidths=0, label=moved_label)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{label}: {view}")
            ax.tick_params(labelsize=7)
            if row == 0:
                ax.legend(loc="upper right", markerscale=20, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buffer = BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path = Path(path)
    atomic_write(path, buffer.getvalue())
    return path
