"""[ours] A known rough pose: local registration from it, judged, with the global registration as fallback
(docs/ALGORITHM.md section 18).

``BufferX.register(source, target, init=T)`` with T (4, 4) a rough ``T_target_source`` (or (3, 4): the last
row 0 0 0 1 is implied) runs no network: the input stage (section 0), the bootstrap's voxel v (section 1.1, the
voxel rule only: no radii, mode, levelling or overlap region) and the clouds downsampled at v, then a
coarse-to-fine robust point-to-plane ICP from T:

- The reach: the first pair cut-off is ``REACH_OF_RADIUS`` of the downsampled source's RMS radius about its
  centroid (at least ``MIN_REACH_VOXELS`` v): a rotation of theta moves a point at radius r by about theta r,
  so the reach is scale-free. Each coarse level halves the cut-off until it is below 3 v; a level works on the
  clouds downsampled again at a quarter of its cut-off (at least v), a strided source sample of
  ``COARSE_SAMPLE_POINTS`` against the whole level target, up to ``COARSE_ITERATIONS`` Cauchy-weighted
  Gauss-Newton steps (the verification's step).
- The fine stages are the local verification of section 12 (``verification.verify_pose``, cut-offs 3, 2, 1.5 v
  on 3,000 source points): the pose comes out verified like a global one.
- The judgement (``judge_local``) cannot use the calibrated model of section 13, which reads match evidence. It
  runs the coarse levels a second time from T, one level wider (twice the reach; the levels are shared), a
  differently scheduled start: from inside the right basin both runs reach the same pose; from too far, ICP
  lands where its schedule leads it, so the two disagree. Success needs: the two coarse poses within
  ``AGREE_ROTATION_DEG`` and ``AGREE_SHIFT_VOXELS`` v (median displacement of the fine sample), the fine stages
  settled (kept the coarse pose's overlap, moved it at most ``SETTLED_ROTATION_DEG`` and ``SETTLED_SHIFT_VOXELS``
  v), an overlap of at least ``MIN_OVERLAP`` and a ``constraint`` of at least ``MIN_CONSTRAINT`` (section 12:
  one aligned plane leaves the pose free). Measured on random initial poses over the shared pairs
  (``benchmarks/init_pose.py``): no wrong pose judged a success.
- ``confidence`` of a local result is not a calibrated probability: the smallest margin of the checks to their
  bounds, in [0, 1] (0 when a check fails).

Why NumPy rather than Open3D's ICP (``refinement.py``): Open3D is an optional extra, and the base install must
register from an initial pose too; and measured (AMD EPYC, 2 shared cores, medians of 5, same process) on the
KITTI pair 10 -> 0 from a pose 4 deg and 1.3 m off, Open3D's point-to-plane ICP (Tukey loss) over the same
cut-off schedule on the whole downsampled clouds took 14.2 s and ended 0.40 m / 1.57 deg off, this module's
two runs 1.10 s and 0.05 m / 0.03 deg (3DMatch 4 -> 0 from 4 deg and 0.10 m: 2.46 s against 0.49 s, both right).
No randomness beyond the input stage's and the voxel's draws, the pipeline's own (same seed, same voxel as a
global registration).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .bootstrap.shape import analyse_shape, positive_finite, reference_role, voxel_size_from_shape
from .config import BufferXConfig
from .confidence import evidence_report
from .errors import ConfigError, InputFileError
from .evidence import Evidence
from .geometry import median_displacement, rotation_error_deg, strided_sample
from .inputs import PreparedPair, prepare_pair
from .io.transforms import checked_rigid_transform
from .result import InitialPoseReport, Refinement, RegistrationResult, VerificationReport
from .run_log import Progress, RunLog
from .sampling import voxel_downsample
from .verification import TargetSurface, Verification, verify_pose

__all__ = ["LocalFit", "checked_initial_pose", "judge_local", "local_fit", "register_from_init"]

REACH_OF_RADIUS = 0.1  # first cut-off: this share of the source's RMS radius (about 6 deg of rotation at it)
MIN_REACH_VOXELS = 4.0  # ... and at least this many voxels (small objects: 0.1 r can be under 3 v)
CUTOFF_SHRINK = 2.0  # each coarse level divides the cut-off by this; the judging run starts one level wider
FINE_CUTOFF_VOXELS = 3.0  # coarse levels run while the cut-off is above this; the verification's stages follow
LEVEL_VOXEL_OF_CUTOFF = 0.25  # a coarse level's clouds are downsampled at this share of its cut-off (>= v)
COARSE_SAMPLE_POINTS = 1500  # strided source points per coarse level
COARSE_ITERATIONS = 6  # Gauss-Newton steps per coarse level at most
COARSE_SETTLED_OF_VOXEL = 0.01  # a level ends when a step moves less than this share of its voxel ...
COARSE_SETTLED_DEG = 0.01  # ... and turns less than this
# the judgement's bounds (docs/ALGORITHM.md section 18; figures: benchmarks/init_pose.py)
AGREE_ROTATION_DEG = 1.0
AGREE_SHIFT_VOXELS = 2.0
SETTLED_ROTATION_DEG = 5.0
SETTLED_SHIFT_VOXELS = 5.0
MIN_OVERLAP = 0.1
MIN_CONSTRAINT = 0.005


def checked_initial_pose(init: Any, where: str = "init") -> np.ndarray:
    """A rough ``T_target_source`` as given (4, 4) or (3, 4) array-like -> a finite rigid (4, 4) float64 copy.

    Raises ``ConfigError`` naming ``where`` for another shape, non-numeric or non-finite values, or a matrix
    that is not rigid (last row not 0 0 0 1, rotation part not orthonormal)."""
    try:
        T = np.array(init, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: the initial pose must be a 4 x 4 (or 3 x 4) matrix of numbers") from None
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    if T.shape != (4, 4):
        raise ConfigError(f"{where}: the initial pose must be a 4 x 4 (or 3 x 4) matrix, got shape {T.shape}")
    try:
        return checked_rigid_transform(T, where, "the initial pose")
    except InputFileError as exc:
        raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class _Level:
    """One coarse level: pair cut-off (working units), source sample (S, 3), target surface."""

    cutoff: float
    sample: np.ndarray
    surface: TargetSurface


class _Levels:
    """The coarse levels of both runs, shared: cut-offs from ``reach`` (the judging run's, one level wider than the
    first run's), divided by ``CUTOFF_SHRINK`` while above ``FINE_CUTOFF_VOXELS`` v. One strided source sample serves every level (the downsampled source is in voxel order, so a stride
    spreads it); each level's target is downsampled from the next finer level's (cheaper than from the full
    cloud, the same centroids up to the nesting of the cells)."""

    def __init__(self, source_down: np.ndarray, target_down: np.ndarray, voxel: float, reach: float) -> None:
        self.voxel = voxel
        self.sample = strided_sample(source_down, COARSE_SAMPLE_POINTS)
        self.cutoffs: list[float] = []  # coarse to fine
        cutoff = reach
        while cutoff > FINE_CUTOFF_VOXELS * voxel:
            self.cutoffs.append(cutoff)
            cutoff /= CUTOFF_SHRINK
        self.surfaces: list[TargetSurface] = []
        target = target_down
        for cutoff in reversed(self.cutoffs):
            level_voxel = max(voxel, LEVEL_VOXEL_OF_CUTOFF * cutoff)
            target = voxel_downsample(target, level_voxel) if level_voxel > 1.01 * voxel else target
            self.surfaces.insert(0, TargetSurface(target))

    def schedule(self, skip: int = 0) -> list[_Level]:
        """The levels from the ``skip``-th cut-off on (0: from the widest)."""
        return [_Level(c, self.sample, s) for c, s in zip(self.cutoffs[skip:], self.surfaces[skip:])]


def _coarse_icp(levels: list[_Level], T: np.ndarray, voxel: float) -> tuple[np.ndarray, int]:
    """Robust point-to-plane ICP over the coarse levels from T (4, 4) -> (T (4, 4), steps run)."""
    steps = 0
    for level in levels:
        settled = max(voxel, LEVEL_VOXEL_OF_CUTOFF * level.cutoff) * COARSE_SETTLED_OF_VOXEL
        for _ in range(COARSE_ITERATIONS):
            step = level.surface.icp_step(level.sample, T, level.cutoff)
            if step is None:
                break
            T = step @ T
            steps += 1
            turned = rotation_error_deg(step[:3, :3], np.eye(3))
            if np.linalg.norm(step[:3, 3]) < settled and turned < COARSE_SETTLED_DEG:
                break
    return T, steps


@dataclass(frozen=True)
class LocalFit:
    """What the local registration found (working frame; see the module docstring).

    T_init (4, 4): the start; T_coarse (4, 4): the pose after the coarse levels; verification: the fine stages
    from it (its ``T_target_source`` is the pose); T_second (4, 4): the judging run's pose after its coarse levels
    (twice the reach); steps: coarse steps of the first run; reach: its first cut-off (working units); voxel: v;
    agreement_rotation_deg / agreement_shift_voxels: the two coarse poses apart (degrees; median displacement of
    the fine sample, voxels); num_sample: the fine sample's size.
    """

    T_init: np.ndarray
    T_coarse: np.ndarray
    verification: Verification
    T_second: np.ndarray
    steps: int
    reach: float
    voxel: float
    agreement_rotation_deg: float
    agreement_shift_voxels: float
    num_sample: int

    @property
    def T_target_source(self) -> np.ndarray:
        return self.verification.T_target_source


def local_fit(source_down: np.ndarray, target_down: np.ndarray, T_init: np.ndarray, voxel: float,
              cfg: BufferXConfig) -> LocalFit:
    """The two local runs from T_init (4, 4) on the downsampled clouds (N, 3), (M, 3) in one frame."""
    centred = source_down - source_down.mean(axis=0)
    rms_radius = math.sqrt(float(np.mean(np.einsum("ni,ni->n", centred, centred))))
    reach = max(REACH_OF_RADIUS * rms_radius, MIN_REACH_VOXELS * voxel)
    levels = _Levels(source_down, target_down, voxel, CUTOFF_SHRINK * reach)
    surface = TargetSurface(target_down, cfg.verify.normal_neighbours)
    sample = strided_sample(source_down, cfg.verify.max_points)
    T_coarse, steps = _coarse_icp(levels.schedule(skip=1), T_init, voxel)
    first = verify_pose(sample, surface, T_coarse, voxel, cfg.verify)
    # the judging run: one level wider; both end at the same finest coarse level, so their poses compare there
    T_second, _ = _coarse_icp(levels.schedule(), T_init, voxel)
    return LocalFit(
        T_init=T_init, T_coarse=T_coarse, verification=first, T_second=T_second, steps=steps, reach=reach, voxel=voxel,
        agreement_rotation_deg=rotation_error_deg(T_coarse[:3, :3], T_second[:3, :3]),
        agreement_shift_voxels=median_displacement(sample, T_coarse, T_second) / voxel, num_sample=len(sample))


def judge_local(fit: LocalFit) -> tuple[bool, float, str | None]:
    """-> (success, confidence in [0, 1], failure reason or None): the checks of the module docstring."""
    v = fit.verification
    checks = [  # (margin: 1 far inside the bound, <= 0 outside; the reason when outside)
        (1.0 - fit.agreement_rotation_deg / AGREE_ROTATION_DEG,
         f"a second run one level wider ended {fit.agreement_rotation_deg:.2f} deg from the pose (bound "
         f"{AGREE_ROTATION_DEG:g}): the initial pose is not in one basin"),
        (1.0 - fit.agreement_shift_voxels / AGREE_SHIFT_VOXELS,
         f"a second run one level wider ended {fit.agreement_shift_voxels:.1f} voxels from the pose (bound "
         f"{AGREE_SHIFT_VOXELS:g}): the initial pose is not in one basin"),
        (1.0 - v.rotation_deg / SETTLED_ROTATION_DEG,
         f"the fine stages still turned the pose {v.rotation_deg:.2f} deg (bound {SETTLED_ROTATION_DEG:g}): "
         "not settled"),
        (1.0 - v.shift_voxels / SETTLED_SHIFT_VOXELS,
         f"the fine stages still moved the pose {v.shift_voxels:.1f} voxels (bound {SETTLED_SHIFT_VOXELS:g}): "
         "not settled"),
        (v.overlap / MIN_OVERLAP - 1.0,
         f"only {v.overlap:.0%} of the source overlaps the target at the pose (at least {MIN_OVERLAP:.0%})"),
        (v.constraint / MIN_CONSTRAINT - 1.0,
         f"the overlapping surfaces leave the pose free (constraint {v.constraint:.3g}, at least {MIN_CONSTRAINT:g})"),
    ]
    if not v.accepted:
        return False, 0.0, "the fine stages lost overlap: the coarse pose did not converge"
    failed = [reason for margin, reason in checks if margin <= 0.0]
    if failed:
        return False, 0.0, "; ".join(failed)
    return True, float(min(1.0, min(margin for margin, _ in checks))), None


def local_voxel(prepared: PreparedPair, cfg: BufferXConfig, rng: np.random.Generator) -> float:
    """The bootstrap's voxel rule (docs/ALGORITHM.md section 1.1) on the reference cloud, or the pinned voxel."""
    if cfg.bootstrap.voxel_size is not None:
        return positive_finite(cfg.bootstrap.voxel_size, "bootstrap.voxel_size")
    reference = reference_role(len(prepared.source), len(prepared.target))
    points = prepared.source if reference == "source" else prepared.target
    return voxel_size_from_shape(analyse_shape(points, cfg.bootstrap.sample_ratio, rng, name=reference), cfg.bootstrap)


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation degrees, translation length) between two poses (4, 4) in one frame."""
    return rotation_error_deg(T_a[:3, :3], T_b[:3, :3]), float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


def register_from_init(source: Any, target: Any, init: Any, cfg: BufferXConfig, seed: int,
                       progress: Progress | None, register: Callable[..., RegistrationResult]) -> RegistrationResult:
    """``BufferX.register(..., init=T)``: the local registration from T when it is judged a success, else
    ``register(source, target, seed=seed, progress=progress)`` (the global registration) with a note saying how far
    T was from the pose it found. Both results carry an ``InitialPoseReport`` (``result.initial_pose``)."""
    T_init = checked_initial_pose(init)
    run = RunLog(progress)
    rng = np.random.default_rng(seed)  # the pipeline's stream: the same input caps and voxel as a global run
    with run.stage("input"):
        prepared = prepare_pair(source, target, cfg.input, rng)
    with run.stage("bootstrap"):
        voxel = local_voxel(prepared, cfg, rng)
        source_down, target_down = voxel_downsample(prepared.source, voxel), voxel_downsample(prepared.target, voxel)
    run.announce("local")
    with run.timed("local"):
        fit = local_fit(source_down, target_down, prepared.to_working_frame(T_init), voxel, cfg)
        success, confidence, reason = judge_local(fit)
    T_found = prepared.to_input_frame(fit.T_target_source)
    rotation, translation = pose_difference(T_found, T_init)
    report = InitialPoseReport(T_init=T_init, path="local", local_success=success, local_confidence=confidence,
                               local_failure_reason=reason, local_T_target_source=T_found,
                               rotation_deg=rotation, translation=translation)
    if not success:
        local_seconds = run.elapsed()  # the whole local attempt: input, voxel, both runs
        result = register(source, target, seed=seed, progress=progress)
        rotation, translation = pose_difference(result.T_target_source, T_init)
        note = (f"the initial pose was not judged a success by the local registration ({reason}); registered "
                f"globally instead: the initial pose is {rotation:.1f} deg and {translation:.3g} (input units) from "
                f"the pose found")
        timings = {**result.timings, "local": local_seconds, "total": run.elapsed()}
        report = dataclasses.replace(report, path="global", global_rotation_deg=rotation,
                                     global_translation=translation)
        return dataclasses.replace(result, notes=result.notes + (note,), timings=timings, initial_pose=report)
    refinement, T_found = None, report.local_T_target_source
    if cfg.refine.method != "none":  # the optional dense refinement (section 14), after the pose as on the global path
        from .refinement import refine_icp

        with run.stage("refine"):
            out = refine_icp(source_down, target_down, fit.T_target_source, voxel, cfg.refine)
        refinement = Refinement.of(out, method=cfg.refine.method, variant=cfg.refine.icp_variant,
                                   T_target_source_global=T_found)  # the pose before
        T_found, prepared = prepared.to_input_frame(out.T_target_source), dataclasses.replace(
            prepared, warnings=prepared.warnings + out.warnings)
    result = _local_result(prepared, fit, success, confidence, report, cfg, run, source_down, target_down)
    return dataclasses.replace(result, T_target_source=T_found, refinement=refinement)


def _local_result(prepared: PreparedPair, fit: LocalFit, success: bool, confidence: float, report: InitialPoseReport,
                  cfg: BufferXConfig, run: RunLog, source_down: np.ndarray, target_down: np.ndarray
                  ) -> RegistrationResult:
    """The ``RegistrationResult`` of a local registration judged a success (section 18 lists its fields)."""
    v = fit.verification
    inliers = int(round(v.overlap * fit.num_sample))
    evidence = Evidence(True, inliers, fit.num_sample, 0, math.nan, overlap=v.overlap, rival_overlap=0.0,
                        verify_rotation_deg=v.rotation_deg, verify_shift_voxels=v.shift_voxels,
                        constraint=v.constraint, mode=None)
    note = (f"registered locally from the initial pose (no global registration ran): ICP moved it "
            f"{report.rotation_deg:.2f} deg and {report.translation:.3g} (input units)")
    return RegistrationResult(
        T_target_source=report.local_T_target_source, success=success, num_inliers=inliers,
        inlier_ratio=float(v.overlap), num_correspondences=fit.num_sample,
        voxel_size=prepared.to_input_length(fit.voxel), radii={}, mode="local", scales_used=(),
        solver="point_to_plane_icp", timings={**run.seconds, "total": run.elapsed()}, warnings=prepared.warnings,
        confidence=confidence, failure_reason=None,
        num_points={"source": prepared.num_points[0], "target": prepared.num_points[1],
                    "source_downsampled": len(source_down), "target_downsampled": len(target_down)},
        config=cfg.to_dict(), evidence=evidence_report(evidence),
        verification=VerificationReport.of(v, prepared.to_input_frame(fit.T_coarse)),
        notes=prepared.notes + (note,), initial_pose=report)
