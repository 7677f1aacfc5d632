"""Pictures that need no display: a before/after PNG (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import require
from .geometry import transform_points


def _thin(points: np.ndarray, limit: int, rng: np.random.Generator) -> np.ndarray:
    return points if len(points) <= limit else points[rng.choice(len(points), limit, replace=False)]


def plot_registration(
    path: str | Path,
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    *,
    title: str = "",
    max_points: int = 30_000,
) -> Path:
    """Write a PNG: top and side views, before (identity) and after (T_target_source).

    source (N, 3) in its own frame, target (M, 3); source in orange, target in blue.
    """
    matplotlib = require("matplotlib", "viz", "Plotting")
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    src = _thin(np.asarray(source), max_points, rng)
    tgt = _thin(np.asarray(target), max_points, rng)
    aligned = transform_points(T_target_source, src)
    fig, axes = plt.subplots(2, 2, figsize=(11, 9))
    views = (("top (x-y)", 0, 1), ("side (x-z)", 0, 2))
    for col, (label, moved) in enumerate((("before", src), ("after", aligned))):
        for row, (view, a, b) in enumerate(views):
            ax = axes[row, col]
            ax.scatter(tgt[:, a], tgt[:, b], s=0.2, c="tab:blue", alpha=0.5, linewidths=0, label="target")
            ax.scatter(moved[:, a], moved[:, b], s=0.2, c="tab:orange", alpha=0.5, linewidths=0, label="source")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{label}: {view}")
            ax.tick_params(labelsize=7)
    axes[0, 0].legend(loc="upper right", markerscale=20, fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
