"""The frozen result of one registration."""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class IcpQuality:
    """How well a dense refinement (ICP) fits, shared by ``refinement.IcpOutput`` and ``Refinement``.

    ``fitness``: share of the source's downsampled points with a target point within
    ``max_correspondence_distance`` (the last stage's) at the returned pose; ``inlier_rmse``: RMS
    distance of those pairs. The ``_before`` values are the same measures at the initial (global) pose.
    ``accepted``: False when the refined pose lost too much fitness (``refine.min_fitness_ratio``)
    and the initial pose was kept.
    """

    fitness: float
    inlier_rmse: float
    fitness_before: float
    inlier_rmse_before: float
    max_correspondence_distance: float
    accepted: bool


@dataclass(frozen=True)
class Refinement(IcpQuality):
    """What the dense refinement after the global pose did (``config.refine``, e.g. ICP): the ICP's
    ``IcpQuality`` (fitness, inlier_rmse, their ``_before`` values, max_correspondence_distance,
    accepted), the ``method`` and ``variant`` that ran, and ``T_target_source_global`` (4, 4): the pose
    before refinement.
    """

    method: str
    variant: str
    T_target_source_global: np.ndarray

    @classmethod
    def of(cls, icp: IcpQuality, method: str, variant: str, T_target_source_global: np.ndarray) -> "Refinement":
        """The record of one refinement: the quality fields of ``icp`` (a ``refinement.IcpOutput``) with the
        method, the variant and the pose before refinement."""
        quality = {f.name: getattr(icp, f.name) for f in fields(IcpQuality)}
        return cls(**quality, method=method, variant=variant, T_target_source_global=T_target_source_global)

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "variant": self.variant,
            "fitness": float(self.fitness),
            "inlier_rmse": float(self.inlier_rmse),
            "fitness_before": float(self.fitness_before),
            "inlier_rmse_before": float(self.inlier_rmse_before),
            "max_correspondence_distance": float(self.max_correspondence_distance),
            "accepted": bool(self.accepted),
            "T_target_source_global": _matrix(self.T_target_source_global),
        }


@dataclass(frozen=True)
class ScaleTrace:
    """What one scale of a registration did (``RegistrationResult.trace``, one per scale run, in run order).

    scale / radius: the scale's name and patch radius (input units); source_keypoints / target_keypoints: keypoints
    per cloud; num_matches: mutual matches; num_consensus: inliers of the scale's own best per-match hypothesis
    among its matches (None without matches or when no consensus ran). When the scale was solved alone
    (the first scale of an early exit): T_target_source (4, 4), that pose between the input frames
    before the verification, its num_solver_inliers, and exited (whether the early exit stopped there);
    otherwise None. elapsed_s: seconds from the start of the registration to the end of the scale's
    step: its features and matches, and the solve that followed it (alone with the early exit, the
    exit's check included; pooled at the last scale). cascade: the step is the compact network's screening
    of the first scale (``early_exit.cascade``; exited: whether its pose was kept), not a scale of the
    configured networks, so ``RegistrationResult.scales_used`` leaves it out unless it was kept.
    """

    scale: str
    radius: float
    source_keypoints: int
    target_keypoints: int
    num_matches: int
    num_consensus: int | None = None
    T_target_source: np.ndarray | None = None
    num_solver_inliers: int | None = None
    exited: bool | None = None
    elapsed_s: float = 0.0
    cascade: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "scale": self.scale,
            "radius": float(self.radius),
            "source_keypoints": int(self.source_keypoints),
            "target_keypoints": int(self.target_keypoints),
            "num_matches": int(self.num_matches),
            "num_consensus": None if self.num_consensus is None else int(self.num_consensus),
            "T_target_source": None if self.T_target_source is None else _matrix(self.T_target_source),
            "num_solver_inliers": None if self.num_solver_inliers is None else int(self.num_solver_inliers),
            "exited": self.exited,
            "elapsed_s": round(float(self.elapsed_s), 6),
            "cascade": self.cascade,
        }


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in T]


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
    refinement: Refinement | None = None  # set when config.refine.method is not "none"
    # what success / confidence were judged on (bufferx.confidence.evidence_to_dict of an evidence.Evidence):
    # inlier counts and ratios, consensus margin, agreement across scales, overlap of the aligned clouds
    evidence: dict[str, Any] = field(default_factory=dict)
    # the local verification of the global pose (bufferx.verification.Verification.to_dict(): accepted,
    # rotation_deg, shift_voxels, overlap, constraint, iterations; and T_target_source_global, the pose
    # before it, in the original frames); None when config.verify is off
    verification: dict[str, Any] | None = None
    # one ScaleTrace per scale run, in run order: keypoints, matches, consensus, and the pose of a scale
    # solved alone (early exit)
    trace: tuple[ScaleTrace, ...] = ()
    # informational: what the estimation decided on its own (a patch radius capped, the unit input.units='auto'
    # chose); ``warnings`` holds only what the user can act on
    notes: tuple[str, ...] = ()

    @property
    def rotation(self) -> np.ndarray:
        return self.T_target_source[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.T_target_source[:3, 3]

    def to_dict(self, include_config: bool = False) -> dict[str, Any]:
        """JSON-ready dict (the CLI's ``--json`` object)."""
        out: dict[str, Any] = {
            "T_target_source": _matrix(self.T_target_source),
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
            "notes": list(self.notes),
            "sphericity": {k: float(v) for k, v in self.sphericity.items()},
            "num_points": {k: int(v) for k, v in self.num_points.items()},
        }
        out["refinement"] = self.refinement.to_dict() if self.refinement is not None else None
        out["evidence"] = dict(self.evidence)
        out["verification"] = None if self.verification is None else dict(self.verification)
        out["trace"] = [scale.to_dict() for scale in self.trace]
        if include_config:
            out["config"] = self.config
        return out
