"""Pictures that need no display: a before/after PNG (matplotlib, Agg backend).

The PNG is made to judge a registration at a glance: its two views come from the target's
own shape (principal axes: the view along the axis of least spread, which looks down on a
floor plan or straight at an RGB-D fragment whatever its frame, and a side view), the target
is grey and the source is coloured by its distance to the nearest target point, in voxels,
so misaligned parts stand out in the "after" column; the title carries the verdict and the
confidence. The interactive 3D page lives in ``bufferx.tools.viewer``; both use the
subsampling defined here, and the page the role colours.
"""
from __future__ import annotations

import textwrap
from io import BytesIO
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..errors import require
from ..geometry import transform_points

# One colour per role in the HTML viewer (matplotlib's tab:blue / tab:orange / tab:green).
CLOUD_COLOURS_RGB = {
    "target": (31, 119, 180),
    "aligned": (255, 127, 14),  # the source moved into the target frame by T_target_source
    "source": (44, 160, 44),  # the source as given, in its own frame
}

TARGET_GREY = "#9a9a9a"
# The source's colour scale: distance to the nearest target point, 0 .. DISTANCE_SCALE_VOXELS voxels
# (farther points take the top colour). 2.5 voxels is where the pipeline counts a point as overlapping.
DISTANCE_SCALE_VOXELS = 5.0
DISTANCE_COLOURMAP = "turbo"
_KD_TREE_MAX_POINTS = 500_000


def thin_points(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) -> at most ``limit`` rows, a uniform random subset in the original order."""
    if len(points) <= limit:
        return points
    return points[np.sort(rng.choice(len(points), limit, replace=False))]


def registration_title(result: Any, source_label: str = "source", target_label: str = "target") -> str:
    """Two or three lines for a picture of ``result`` (a RegistrationResult): the inputs, the verdict
    and confidence, inlier count and voxel size, and (when unsuccessful) why, in plain words."""
    from .explain import plain_reason

    verdict = "success" if result.success else "not successful"
    lines = [f"bufferx: {source_label} -> {target_label}: {verdict}, confidence {result.confidence:.2f}",
             f"{result.num_inliers} inliers of {result.num_correspondences} matches, "
             f"estimated voxel {result.voxel_size:.4g}"]
    if not result.success:
        lines += textwrap.wrap(plain_reason(result), 150)
    return "\n".join(lines)


def principal_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) rows e1, e2, e3: the directions of largest to smallest spread of ``points`` (N, 3).

    Signs are fixed so the result is reproducible (e1 and e3 point along the positive side of the
    world axis they are closest to) and right-handed (e2 = e3 x e1), so a projection is never a
    mirror image. Fewer than 3 points or a degenerate cloud: the world axes.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        return np.eye(3)
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred / len(points))
    if not np.isfinite(values).all() or values[-1] <= 0:
        return np.eye(3)
    axes = vectors[:, ::-1].T.copy()  # rows: largest spread first
    for k in (0, 2):
        if axes[k][np.argmax(np.abs(axes[k]))] < 0:
            axes[k] = -axes[k]
    axes[1] = np.cross(axes[2], axes[0])
    return axes


def distances_to(points: np.ndarray, reference: np.ndarray, rng: Optional[np.random.Generator] = None) -> np.ndarray:
    """(N,) distance of each of ``points`` (N, 3) to its nearest point of ``reference`` (M, 3); inf if M = 0."""
    from scipy.spatial import cKDTree

    if len(reference) == 0:
        return np.full(len(points), np.inf)
    reference = thin_points(reference, _KD_TREE_MAX_POINTS, rng or np.random.default_rng(0))
    return cKDTree(reference).query(points, k=1)[0] if len(points) else np.zeros(0)


def _typical_spacing(points: np.ndarray) -> float:
    """Median distance between neighbouring points: the voxel stand-in when none is given."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 1.0
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    return spacing if spacing > 0 else 1.0


def _xyz(points: Any) -> np.ndarray:
    """(N, >=3) -> (N, 3) float64; an empty cloud -> (0, 3)."""
    array = np.asarray(points, dtype=np.float64)
    return np.zeros((0, 3)) if array.size == 0 else array.reshape(len(array), -1)[:, :3]


def _axis_text(axis: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:+.2f}" for v in axis) + ")"


def plot_registration(
    path: str | Path,
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    *,
    title: str = "",
    voxel_size: Optional[float] = None,
    max_points: int = 30_000,
) -> Path:
    """Write the before/after PNG atomically; returns the path.

    source (N, 3) in its own frame, target (M, 3), T_target_source (4, 4) maps source into target;
    each cloud thinned to ``max_points``. Two views from the target's principal axes (along its
    thinnest axis; a side view); the target grey, the source coloured by its distance to the
    nearest target point in units of ``voxel_size`` (default: the target's typical point spacing),
    before (as given) and after (moved by T_target_source).
    """
    from ..io import atomic_write  # the package's one atomic writer (temp file in the folder, os.replace)

    matplotlib = require("matplotlib", "viz", "Plotting")
    matplotlib.use("Agg", force=True)  # headless: never ask for a display
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    rng = np.random.default_rng(0)
    full_target = _xyz(target)
    src = thin_points(_xyz(source), max_points, rng)
    tgt = thin_points(full_target, max_points, rng)
    aligned = transform_points(np.asarray(T_target_source, dtype=np.float64), src)
    voxel = float(voxel_size) if voxel_size and np.isfinite(voxel_size) and voxel_size > 0 else _typical_spacing(tgt)
    axes3 = principal_axes(tgt if len(tgt) else aligned)
    centre = tgt.mean(axis=0) if len(tgt) else (aligned.mean(axis=0) if len(aligned) else np.zeros(3))
    views = ((f"view along the target's thinnest axis {_axis_text(axes3[2])}", 0, 1),
             (f"side view, along {_axis_text(axes3[1])}", 0, 2))
    panels = (("before (source as given)", src), ("after (source moved by T_target_source)", aligned))
    norm = Normalize(0.0, DISTANCE_SCALE_VOXELS)
    cmap = plt.get_cmap(DISTANCE_COLOURMAP)

    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    tgt_2d = (tgt - centre) @ axes3.T
    for col, (label, moved) in enumerate(panels):
        in_voxels = distances_to(moved, full_target, rng) / voxel
        # nearest drawn last, on top: the parts outside the overlap (far from any target point) never hide the fit
        order = np.argsort(-in_voxels, kind="stable")
        moved_2d = ((moved - centre) @ axes3.T)[order]
        colours = cmap(norm(np.minimum(in_voxels[order], DISTANCE_SCALE_VOXELS)))
        near = float(np.mean(in_voxels <= 2.5)) if len(in_voxels) else 0.0
        for row, (view, a, b) in enumerate(views):
            ax = axes[row, col]
            ax.scatter(tgt_2d[:, a], tgt_2d[:, b], s=0.3, c=TARGET_GREY, alpha=0.6, linewidths=0, rasterized=True)
            ax.scatter(moved_2d[:, a], moved_2d[:, b], s=0.4, c=colours, linewidths=0, rasterized=True)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{label}\n{view}" if row == 0 else view, fontsize=9)
            ax.set_xlabel(f"along e1 {_axis_text(axes3[0])}", fontsize=7)
            ax.set_ylabel(f"along {'e2' if b == 1 else 'e3'} {_axis_text(axes3[b])}", fontsize=7)
            ax.tick_params(labelsize=7)
            if row == 0:
                ax.text(0.01, 0.99, f"{near:.0%} of the source within 2.5 voxels of the target",
                        transform=ax.transAxes, va="top", fontsize=8,
                        bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none", "pad": 2})
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.085, 1, 1))
    bar_axes = fig.add_axes((0.2, 0.05, 0.6, 0.016))
    bar = fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), cax=bar_axes, orientation="horizontal")
    bar.set_ticks([0, 1, 2, 2.5, 3, 4, 5])
    bar.set_ticklabels(["0", "1", "2", "2.5", "3", "4", ">= 5"], fontsize=7)
    bar.set_label(f"source colour: distance to the nearest target point in voxels (1 voxel = {voxel:.4g}); "
                  f">= 5: misaligned or outside the overlap; target in grey", fontsize=8)
    buffer = BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    path = Path(path)
    atomic_write(path, buffer.getvalue())
    return path
