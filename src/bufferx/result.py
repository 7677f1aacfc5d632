"""The frozen result of one registration and its typed parts.

Frames and units: every pose ``T_target_source`` (4, 4) maps source points into the target frame
(``q = R p + t``), between the input frames; lengths are in the input units; angles in degrees;
``_voxels`` values are multiples of the estimated voxel size (``RegistrationResult.voxel_size``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .evidence import Evidence
    from .verification import AlikePose, Verification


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
class InitialPoseReport:
    """What a registration from a known rough pose did (``RegistrationResult.initial_pose``; ``init=`` / ``--init``;
    docs/ALGORITHM.md section 18). Poses (4, 4) between the input frames, lengths in the input units.

    T_init: the initial pose given; path: "local" (the result is the local registration's) or "global" (the local
    one was not judged a success and the global registration ran: the result is its); local_success /
    local_confidence / local_failure_reason: the local judgement; local_T_target_source: the local registration's
    pose; rotation_deg / translation: how far it moved from T_init; global_rotation_deg / global_translation: how
    far T_init is from the global registration's pose (None on the local path).
    """

    T_init: np.ndarray
    path: str
    local_success: bool
    local_confidence: float
    local_failure_reason: str | None
    local_T_target_source: np.ndarray
    rotation_deg: float
    translation: float
    global_rotation_deg: float | None = None
    global_translation: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the ``initial_pose`` object of ``bufferx register --init ... --json``."""
        return {
            "T_init": _matrix(self.T_init),
            "path": self.path,
            "local_success": bool(self.local_success),
            "local_confidence": float(self.local_confidence),
            "local_failure_reason": self.local_failure_reason,
            "local_T_target_source": _matrix(self.local_T_target_source),
            "rotation_deg": float(self.rotation_deg),
            "translation": float(self.translation),
            "global_rotation_deg": None if self.global_rotation_deg is None else float(self.global_rotation_deg),
            "global_translation": None if self.global_translation is None else float(self.global_translation),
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
    exit's check included; pooled at the last scale). cascade: the step is the screening of the first scale
    (``early_exit.cascade``: the compact network, on the first ``screen_keypoints`` keypoints when set; exited:
    whether its pose was kept), not a scale of the configured run, so ``RegistrationResult.scales_used`` leaves
    it out unless it was kept. confidence / evidence: for a step whose pose the calibrated flag judged (the
    screening, and the first scale of an early exit with ``early_exit.rule = "confidence"``), the confidence it
    gave and the ``EvidenceReport`` it read (why a screen was kept or not); otherwise None.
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
    confidence: float | None = None
    evidence: "EvidenceReport | None" = None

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
            "confidence": None if self.confidence is None else _finite(self.confidence),
            "evidence": None if self.evidence is None else self.evidence.to_dict(),
        }


def _matrix(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in T]


@dataclass(frozen=True)
class EvidenceReport:
    """What ``success`` and ``confidence`` were judged on (``RegistrationResult.evidence``): an ``evidence.Evidence``
    with its derived ratios and its scale agreement at the judging model's thresholds (``EvidenceReport.of``;
    ``confidence.evidence_report``). Values as the JSON shows them: a non-finite number is None.

    valid: the solver found a valid solution. num_inliers: its inliers among the matches (0 when not valid);
    num_correspondences: the pooled mutual matches of the scales that ran; inlier_ratio: num_inliers /
    num_correspondences (0 without matches). num_consensus: inliers of the winning hypothesis (per match or
    triple); consensus_ratio: num_consensus / num_correspondences. margin: the best rival hypothesis' support /
    the winner's, in [0, 1] (lower is clearer; ``consensus.consensus_margin``). num_scales: the scales pooled;
    scale_agreement: share of them whose own best hypothesis is within the model's rotation / shift thresholds of
    the final pose (None with one scale); scale_rotation_deg / scale_shift_voxels: per scale, in run order, that
    hypothesis' rotation to the final pose (degrees) and median displacement over its inlier matches (voxels;
    None for a scale without matches). overlap: share of up to 3,000 strided downsampled source points with a
    downsampled target point within 2.5 voxels under the verified pose. rival_support / rival_overlap: the best
    *distinct* pose the matches support (``consensus.distinct_rival``): its support as a share of the winner's
    and its overlap (0 without a rival); rival_distinct: the verified rival is still a different pose (None until
    measured); rival_advantage: how significantly it overlaps more (McNemar's paired z statistic, ~N(0, 1) when
    the two fit alike). verify_rotation_deg / verify_shift_voxels: how far the local verification's ICP moved the
    global pose (degrees, voxels); constraint: how well the overlapping surfaces pin the pose (unit-free, near 0
    for one plane); all three None when the verification did not run. mode: "gravity" or "lrf".
    """

    valid: bool
    num_inliers: int
    inlier_ratio: float
    num_correspondences: int
    num_consensus: int
    consensus_ratio: float
    margin: float | None
    num_scales: int
    scale_agreement: float | None
    scale_rotation_deg: tuple[float | None, ...]
    scale_shift_voxels: tuple[float | None, ...]
    overlap: float | None
    rival_support: float | None
    rival_overlap: float | None
    verify_rotation_deg: float | None
    verify_shift_voxels: float | None
    constraint: float | None
    mode: str | None
    rival_distinct: bool | None
    rival_advantage: float | None

    @classmethod
    def of(cls, evidence: "Evidence", max_rotation_deg: float, max_shift_voxels: float) -> "EvidenceReport":
        """The report of ``evidence``, its ``scale_agreement`` at the given thresholds (degrees, voxels)."""
        return cls(
            valid=bool(evidence.valid),
            num_inliers=int(evidence.num_inliers),
            inlier_ratio=_finite(evidence.inlier_ratio),
            num_correspondences=int(evidence.num_correspondences),
            num_consensus=int(evidence.num_consensus),
            consensus_ratio=_finite(evidence.consensus_ratio),
            margin=_finite(evidence.margin),
            num_scales=evidence.num_scales,
            scale_agreement=evidence.scale_agreement(max_rotation_deg, max_shift_voxels),
            scale_rotation_deg=tuple(_finite(v) for v in evidence.scale_rotation_deg),
            scale_shift_voxels=tuple(_finite(v) for v in evidence.scale_shift_voxels),
            overlap=_finite(evidence.overlap),
            rival_support=_finite(evidence.rival_support),
            rival_overlap=_finite(evidence.rival_overlap),
            verify_rotation_deg=_finite(evidence.verify_rotation_deg),
            verify_shift_voxels=_finite(evidence.verify_shift_voxels),
            constraint=_finite(evidence.constraint),
            mode=evidence.mode,
            rival_distinct=evidence.rival_distinct,
            rival_advantage=_finite(evidence.rival_advantage),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (strict JSON: no NaN / inf): the ``evidence`` object of ``bufferx register --json``."""
        return {
            "valid": bool(self.valid),
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": _finite(self.inlier_ratio),
            "num_correspondences": int(self.num_correspondences),
            "num_consensus": int(self.num_consensus),
            "consensus_ratio": _finite(self.consensus_ratio),
            "margin": _finite(self.margin),
            "num_scales": self.num_scales,
            "scale_agreement": self.scale_agreement,
            "scale_rotation_deg": [_finite(v) for v in self.scale_rotation_deg],
            "scale_shift_voxels": [_finite(v) for v in self.scale_shift_voxels],
            "overlap": _finite(self.overlap),
            "rival_support": _finite(self.rival_support),
            "rival_overlap": _finite(self.rival_overlap),
            "verify_rotation_deg": _finite(self.verify_rotation_deg),
            "verify_shift_voxels": _finite(self.verify_shift_voxels),
            "constraint": _finite(self.constraint),
            "mode": self.mode,
            "rival_distinct": self.rival_distinct,
            "rival_advantage": _finite(self.rival_advantage),
        }


@dataclass(frozen=True)
class VerificationReport:
    """What the local verification of the global pose did (``RegistrationResult.verification``; see
    ``verification.verify_pose``): accepted: its refined pose was kept (else the global pose stayed: it lost
    overlap); rotation_deg / shift_voxels: how far its ICP moved the global pose (degrees; median displacement of
    the source sample in voxels), reported even when not accepted; overlap: share of the source sample within
    2.5 voxels of the target at the kept pose; constraint: how well the overlapping surfaces pin that pose
    (unit-free; near 0 when one plane is all that overlaps); iterations: ICP steps run; T_target_source_global
    (4, 4): the pose before the verification, between the input frames (input units).
    """

    accepted: bool
    rotation_deg: float
    shift_voxels: float
    overlap: float
    constraint: float
    iterations: int
    T_target_source_global: np.ndarray

    @classmethod
    def of(cls, verification: "Verification", T_target_source_global: np.ndarray) -> "VerificationReport":
        """The report of one ``verification.Verification`` with the global pose (4, 4) in the input frames."""
        return cls(
            accepted=bool(verification.accepted),
            rotation_deg=float(verification.rotation_deg),
            shift_voxels=float(verification.shift_voxels),
            overlap=float(verification.overlap),
            constraint=float(verification.constraint),
            iterations=int(verification.iterations),
            T_target_source_global=np.asarray(T_target_source_global, dtype=np.float64),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the ``verification`` object of ``bufferx register --json``."""
        return {
            "accepted": bool(self.accepted),
            "rotation_deg": float(self.rotation_deg),
            "shift_voxels": float(self.shift_voxels),
            "overlap": float(self.overlap),
            "constraint": float(self.constraint),
            "iterations": int(self.iterations),
            "T_target_source_global": _matrix(self.T_target_source_global),
        }


@dataclass(frozen=True)
class ScalePass:
    """One rigid pass of ``scale="estimate"``: the source rescaled by ``applied`` (about its centroid), the
    ``residual`` scale its consensus inliers showed, its ``confidence`` and ``success``."""

    applied: float
    residual: float
    confidence: float
    success: bool

    def to_dict(self) -> dict[str, Any]:
        return {"applied": float(self.applied), "residual": float(self.residual),
                "confidence": float(self.confidence), "success": bool(self.success)}


@dataclass(frozen=True)
class ScaleEstimate:
    """How ``scale="estimate"`` found s (``RegistrationResult.scale_estimate``; docs/ALGORITHM.md section 19).

    prior: the target's characteristic length over the source's (each from the cloud's own voxel and radii);
    source_radii / target_radii: each cloud's own patch radii (global, middle, local), in its input units;
    passes: the rigid passes run, in order; kept: the index of the pass the result comes from (the most confident).
    """

    prior: float
    source_radii: tuple[float, float, float]
    target_radii: tuple[float, float, float]
    passes: tuple[ScalePass, ...]
    kept: int

    def to_dict(self) -> dict[str, Any]:
        return {"prior": float(self.prior), "source_radii": [float(r) for r in self.source_radii],
                "target_radii": [float(r) for r in self.target_radii],
                "passes": [step.to_dict() for step in self.passes], "kept": int(self.kept)}


@dataclass(frozen=True)
class AlternativePose:
    """A pose distinct from the returned one that fits the target alike (``RegistrationResult.alternatives``;
    docs/ALGORITHM.md section 12.1): the data cannot tell the two apart, as on a symmetric shape.

    T_target_source (4, 4): the pose between the input frames, like the result's own; overlap: its verified overlap
    (the share of the verification's source sample within 2.5 voxels of the target; compare ``evidence.overlap``);
    advantage: McNemar's paired z of its overlap over the returned pose's (``evidence.rival_advantage``; within
    +-3: neither fits significantly better); rotation_deg: its rotation from the returned pose (degrees) and axis
    (3,): the unit axis of that rotation in the target frame (``R_alternative @ R.T`` as a rotation vector);
    shift: the median displacement of the verification's source sample between it and the verified pose (input
    units).
    """

    T_target_source: np.ndarray
    overlap: float
    advantage: float
    rotation_deg: float
    axis: np.ndarray
    shift: float

    @classmethod
    def of(cls, alike: "AlikePose", T_target_source: np.ndarray, T_returned: np.ndarray, voxel_size: float
           ) -> "AlternativePose":
        """One ``verification.AlikePose`` with its pose (4, 4) mapped to the input frames, measured from the
        returned pose T_returned (4, 4, input frames); voxel_size: the result's (input units)."""
        from scipy.spatial.transform import Rotation

        T = np.asarray(T_target_source, dtype=np.float64)
        turn = Rotation.from_matrix(T[:3, :3] @ np.asarray(T_returned, dtype=np.float64)[:3, :3].T).as_rotvec()
        angle = float(np.linalg.norm(turn))
        axis = turn / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        return cls(T, float(alike.overlap), float(alike.advantage), math.degrees(angle), axis,
                   float(alike.shift_voxels) * float(voxel_size))

    def describe(self, overlap: float | None) -> str:
        """The alternative for a person, beside the returned pose's ``overlap`` (None: unknown)."""
        mine = "?" if overlap is None else f"{overlap:.2f}"
        x, y, z = (0.0 if abs(v) < 5e-3 else v for v in self.axis)
        return (f"overlap {mine} vs {self.overlap:.2f}, {self.rotation_deg:.0f} deg apart about the axis "
                f"({x:.2f}, {y:.2f}, {z:.2f}) of the target frame, shifted {self.shift:.3g}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: one entry of ``alternatives`` in ``bufferx register --json``."""
        return {
            "T_target_source": _matrix(self.T_target_source),
            "overlap": float(self.overlap),
            "advantage": float(self.advantage),
            "rotation_deg": float(self.rotation_deg),
            "axis": [float(v) for v in self.axis],
            "shift": float(self.shift),
        }


def _finite(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class RegistrationResult:
    """What ``BufferX.register`` returns.

    ``T_target_source`` (4, 4) maps source points into the target frame: ``[R | t]``, or with
    ``scale="estimate"`` the similarity ``[s R | t]`` (q = s R p + t) with ``scale`` = s.
    ``success`` is the pipeline's decision that the transform is right, not "it ran".
    """

    T_target_source: np.ndarray
    success: bool
    num_inliers: int
    inlier_ratio: float
    num_correspondences: int
    voxel_size: float
    radii: dict[str, float]
    mode: str  # "lrf" (mode A) or "gravity" (mode B); "local": registered locally from an initial pose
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
    # what success / confidence were judged on (an EvidenceReport: inlier counts and ratios, consensus margin,
    # agreement across scales, overlap of the aligned clouds, the rival pose, what the verification showed);
    # None only for a result not made by the pipeline (to_dict then gives {})
    evidence: EvidenceReport | None = None
    # the local verification of the global pose (a VerificationReport: accepted, rotation_deg, shift_voxels,
    # overlap, constraint, iterations, T_target_source_global); None when config.verify is off
    verification: VerificationReport | None = None
    # set for a registration from a known rough pose (init= / --init; InitialPoseReport: the local path or the
    # global fallback, the local judgement, how far the initial pose was); None otherwise
    initial_pose: InitialPoseReport | None = None
    # one ScaleTrace per scale run, in run order: keypoints, matches, consensus, and the pose of a scale
    # solved alone (early exit)
    trace: tuple[ScaleTrace, ...] = ()
    # informational: what the estimation decided on its own (a patch radius capped, the unit input.units='auto'
    # chose); ``warnings`` holds only what the user can act on
    notes: tuple[str, ...] = ()
    # what ran the networks (``network.runtime`` resolved): "torch" or "onnx" (ONNX Runtime on the CPU); None
    # for injected networks and results not made by the pipeline
    runtime: str | None = None
    # distinct poses that fit the target alike the returned one (AlternativePose: pose, overlap, rotation and shift
    # from the returned pose), the data unable to tell them apart (a symmetric shape); () when none; a note says so
    alternatives: tuple[AlternativePose, ...] = ()
    # s of T_target_source = [s R | t]: 1.0 unless scale="estimate"; scale_estimate: how it was found (prior,
    # passes, each cloud's own radii), None with scale="fixed". With "estimate", voxel_size and radii are those
    # of the source rescaled into the target's units (each cloud's own radii: scale_estimate)
    scale: float = 1.0
    scale_estimate: ScaleEstimate | None = None

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) R, the rotation part (T_target_source[:3, :3] / scale)."""
        return self.T_target_source[:3, :3] / self.scale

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
            "runtime": self.runtime,
            "timings": {k: round(float(v), 6) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
            "notes": list(self.notes),
            "sphericity": {k: float(v) for k, v in self.sphericity.items()},
            "num_points": {k: int(v) for k, v in self.num_points.items()},
        }
        out["refinement"] = self.refinement.to_dict() if self.refinement is not None else None
        out["initial_pose"] = None if self.initial_pose is None else self.initial_pose.to_dict()
        out["evidence"] = {} if self.evidence is None else self.evidence.to_dict()
        out["verification"] = None if self.verification is None else self.verification.to_dict()
        out["trace"] = [scale.to_dict() for scale in self.trace]
        out["scale"] = float(self.scale)
        out["scale_estimate"] = None if self.scale_estimate is None else self.scale_estimate.to_dict()
        out["alternatives"] = [alternative.to_dict() for alternative in self.alternatives]
        if include_config:
            out["config"] = self.config
        return out


def with_alternatives(result: RegistrationResult, alike: "tuple[AlikePose, ...]", to_input: Any
                      ) -> RegistrationResult:
    """``result`` with the poses that fit alike (``verification.PoseCheck.alike``, working frame; ``to_input`` maps a
    pose (4, 4) to the input frames) as ``alternatives``, and a note that says so; the pose and the confidence as
    they were."""
    if not alike:
        return result
    alternatives = tuple(AlternativePose.of(a, to_input(a.T_target_source), result.T_target_source, result.voxel_size)
                         for a in alike)
    return dataclasses.replace(result, alternatives=alternatives,
                               notes=result.notes + (alternatives_note(result, alternatives),))


def alternatives_note(result: Any, alternatives: "tuple[AlternativePose, ...]") -> str:
    """The plain sentence on poses that fit alike (a note of the result, also ``bufferx register``'s)."""
    evidence = getattr(result, "evidence", None)
    overlap = None if evidence is None else evidence.overlap
    support = None if evidence is None else evidence.rival_support
    share = "" if support is None else f" (the other: {100 * support:.1f} % as much)"
    apart = "; ".join(alternative.describe(overlap) for alternative in alternatives)
    return (f"{len(alternatives) + 1} poses fit alike ({apart}): the shape looks symmetric or repetitive, so the data "
            f"cannot tell them apart; the one returned has the most support among the point matches{share}; "
            f"the other{'s are' if len(alternatives) > 1 else ' is'} in result.alternatives")
