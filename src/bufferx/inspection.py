"""What ``bufferx inspect`` reports: the geometric bootstrap estimates of a cloud or a pair."""
from __future__ import annotations

from typing import Any

import numpy as np

from .bootstrap import run_bootstrap
from .config import BufferXConfig
from .io import as_points


def inspect_pair(source: Any, target: Any | None = None, *, config: BufferXConfig | None = None, seed: int = 0) -> dict:
    """Bootstrap estimates (points, sphericity, voxel size, radii, mode) as a JSON-ready dict.

    With one cloud, it stands in for both sides, so the mode is the one it would get
    when paired with a cloud of the same kind.
    """
    cfg = config or BufferXConfig()
    rng = np.random.default_rng(seed)
    src = as_points(source, name="source", min_points=cfg.input.min_points)
    tgt = as_points(target, name="target", min_points=cfg.input.min_points) if target is not None else src
    offset = tgt.points.mean(axis=0)
    boot = run_bootstrap(src.points - offset, tgt.points - offset, cfg.bootstrap, rng)
    roles = {"source": (src, boot.source_down)} if target is None else {
        "source": (src, boot.source_down),
        "target": (tgt, boot.target_down),
    }
    clouds = {}
    for role, (cloud, down) in roles.items():
        shape = boot.shapes[role]
        clouds[role] = {
            "file": _label(source if role == "source" else target),
            "points": int(len(cloud.points)),
            "points_downsampled": int(len(down)),
            "sphericity": float(shape.sphericity),
            "abs_cos_v3_z": float(shape.abs_cos_v3_z),
            "extent_v3": float(shape.extent_v3),
        }
    return {
        "clouds": clouds,
        "voxel_size": float(boot.voxel_size),
        "radii": {k: float(v) for k, v in boot.radii.items()},
        "mode": boot.mode,
        "reference": boot.reference,
        "warnings": list(src.warnings) + ([] if target is None else list(tgt.warnings)) + list(boot.warnings),
    }


def _label(cloud: Any) -> str:
    """A file path as given, or a short description of an in-memory cloud."""
    if isinstance(cloud, str) or hasattr(cloud, "__fspath__"):
        return str(cloud)
    return f"<{type(cloud).__name__}>"
