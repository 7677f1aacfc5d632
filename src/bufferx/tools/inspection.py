"""What ``bufferx inspect`` reports: the geometric bootstrap estimates of a cloud or a pair."""
from __future__ import annotations

from typing import Any

import numpy as np

from ..bootstrap import run_bootstrap
from ..config import BufferXConfig
from ..inputs import prepare_pair


def inspect_pair(source: Any, target: Any | None = None, *, config: BufferXConfig | None = None, seed: int = 0) -> dict:
    """Bootstrap estimates (points, sphericity, voxel size, radii, mode) as a JSON-ready dict.

    With one cloud, it stands in for both sides, so the mode is the one it would get
    when paired with a cloud of the same kind. Lengths are in the input units (``config.input.units``
    scales the clouds to metres for the estimation; ``units`` says which unit was applied).
    ``warnings``: what the user can act on; ``notes``: what the rules decided, informational.
    """
    cfg = config or BufferXConfig()
    rng = np.random.default_rng(seed)  # one stream, drawn in the pipeline's order: same estimates as register
    prepared = prepare_pair(source, target, cfg.input, rng, target_is_source=target is None)
    boot = run_bootstrap(prepared.source, prepared.target, cfg.bootstrap, rng, prepared.sensor_origin)
    roles = {"source": (0, boot.source_down)} if target is None else {
        "source": (0, boot.source_down),
        "target": (1, boot.target_down),
    }
    clouds = {}
    for role, (side, down) in roles.items():
        shape = boot.shapes[role]
        clouds[role] = {
            "file": _label(source if role == "source" else target),
            "points": int(prepared.num_points[side]),
            "points_downsampled": int(len(down)),
            "sphericity": float(shape.sphericity),
            "abs_cos_v3_z": float(shape.abs_cos_v3_z),
            "extent_v3": prepared.to_input_length(shape.extent_v3),
            "up": [float(x) for x in boot.up[role]] if role in boot.up else None,
        }
    return {
        "clouds": clouds,
        "voxel_size": prepared.to_input_length(boot.voxel_size),
        "radii": {k: prepared.to_input_length(v) for k, v in boot.radii.items()},
        "mode": boot.mode,
        "up_disagreement_deg": boot.up_disagreement_deg,
        "reference": boot.reference,
        "units": prepared.units,
        "spacing": float(prepared.spacing),
        "warnings": list(prepared.warnings) + list(boot.warnings),
        "notes": list(prepared.notes) + list(boot.notes),
    }


def _label(cloud: Any) -> str:
    """A file path as given, or a short description of an in-memory cloud."""
    if isinstance(cloud, str) or hasattr(cloud, "__fspath__"):
        return str(cloud)
    return f"<{type(cloud).__name__}>"
