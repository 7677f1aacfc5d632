"""The frozen result of one registration."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RegistrationResult:
    """What ``BufferX.register`` returns.

    ``T_target_source`` (4, 4) maps source points into the target frame.
    ``success`` is the pipeline's decision that the transform is right, not "it ran".
    """

    T_target_source: np.ndarray
    success: bool
    num_inliers: int
    inlier_ratio: float
    num_correspondences: int
    voxel_size: float
    radii: dict[str, float]
    mode: str  # "lrf" (mode A) or "gravity" (mode B)
    scales_used: tuple[str, ...]
    solver: str
    timings: dict[str, float]
    warnings: tuple[str, ...] = ()
    confidence: float = 0.0
    failure_reason: str | None = None
    sphericity: dict[str, float] = field(default_factory=dict)
    num_points: dict[str, int] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def rotation(self) -> np.ndarray:
        return self.T_target_source[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.T_target_source[:3, 3]

    def to_dict(self, include_config: bool = False) -> dict[str, Any]:
        """JSON-ready dict (the CLI's ``--json`` object)."""
        out: dict[str, Any] = {
            "T_target_source": [[float(v) for v in row] for row in self.T_target_source],
            "success": bool(self.success),
            "confidence": float(self.confidence),
            "failure_reason": self.failure_reason,
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": float(self.inlier_ratio),
            "num_correspondences": int(self.num_correspondences),
            "voxel_size": float(self.voxel_size),
            "radii": {k: float(v) for k, v in self.radii.items()},
            "mode": self.mode,
            "scales_used": list(self.scales_used),
            "solver": self.solver,
            "timings": {k: round(float(v), 6) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
            "sphericity": {k: float(v) for k, v in self.sphericity.items()},
            "num_points": {k: int(v) for k, v in self.num_points.items()},
        }
        if include_config:
            out["config"] = self.config
        return out
