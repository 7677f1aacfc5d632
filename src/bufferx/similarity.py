"""The similarity steps of ``scale="estimate"`` (docs/ALGORITHM.md section 19): a least-squares similarity
(Umeyama), its robust consensus on matches, and the frames of a source rescaled by s.

Frames: ``T_target_source = [s R | t]`` maps source points into the target frame, q = s R p + t. The
rigid pipeline runs on the source rescaled about its own centroid c (``rescale_about``), so each of its
rigid poses T_r composes into the similarity T_r @ S(s, c).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from .bootstrap.scale import cloud_scale, prior_scale
from .config import BufferXConfig
from .errors import ConfigError
from .geometry import rotation_z, strided_sample
from .inputs import PreparedPair
from .result import RegistrationResult, ScaleEstimate, ScalePass
from .run_log import RunLog
from .sampling import voxel_downsample
from .verification import TargetSurface

# random minimal samples of the consensus (3 matches in LRF mode, 2 under gravity)
SIMILARITY_DRAWS = 1000
# minimal samples come from the matches within this many eps of the rigid pose
SAMPLE_REACH = 3.0
# least-squares re-fits on the inliers after the best sample
REFIT_ROUNDS = 10
# the surface fit's scale: at most this change per Gauss-Newton step, and within [1 / MAX_ICP_SCALE,
# MAX_ICP_SCALE] of the frame its pose is given in (a pass's: the source already at the target's scale)
MAX_ICP_STEP_GROWTH = 0.02
MAX_ICP_SCALE = 1.5
# the confidence of a pose whose scale no pass confirmed (no pass ran its features at it) is at most this
UNSETTLED_CAP = 0.5
# a sample whose scale is outside [1 / MAX_RESIDUAL, MAX_RESIDUAL] of the rigid pose's is no candidate: the
# source was already brought to the target's scale, what is left is the prior's error
MAX_RESIDUAL = 2.0


@dataclass(frozen=True)
class SimilarityFit:
    """A similarity q = s R p + t with its support: scale s, R (3, 3), t (3,), inliers (N,) bool."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray

    @property
    def T_target_source(self) -> np.ndarray:
        """(4, 4) ``[s R | t]``."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.R
        T[:3, 3] = self.t
        return T


def umeyama(p: np.ndarray, q: np.ndarray, yaw_only: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """The least-squares similarity q ~ s R p + t (Umeyama 1991) of (N, 3) pairs, N >= 3 (>= 2 with yaw_only).

    yaw_only: R is a rotation about z (gravity mode), scale and yaw solved together.
    -> (s, R (3, 3), t (3,)); s = 0 when the source points coincide.
    """
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    mp, mq = p.mean(axis=0), q.mean(axis=0)
    a, b = p - mp, q - mq
    variance = float(np.sum(a * a))
    if variance <= 0.0:
        return 0.0, np.eye(3), mq - mp
    if yaw_only:  # the xy-plane's rotation by its angle; z enters the scale only
        c = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
        d = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
        R = rotation_z(np.arctan2(d, c))
        s = (np.hypot(c, d) + float(np.sum(a[:, 2] * b[:, 2]))) / variance
    else:
        U, D, Vt = np.linalg.svd(b.T @ a)  # the cross-covariance, target x source
        flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
        R = U @ flip @ Vt
        s = float(np.sum(D * np.diag(flip))) / variance
    return float(s), R, mq - s * R @ mp


def similarity_consensus(p: np.ndarray, q: np.ndarray, eps: np.ndarray, T_rigid: np.ndarray,
                         rng: np.random.Generator, yaw_only: bool = False,
                         draws: int = SIMILARITY_DRAWS) -> SimilarityFit:
    """The similarity most matches agree on, seeded by a rigid pose.

    p (N, 3), q (N, 3): matched keypoints (source, target); eps (N,): per-match inlier distances; T_rigid (4, 4):
    the rigid pipeline's pose. Candidates: the rigid pose and ``draws`` minimal samples (3 matches, 2 with
    yaw_only; from the matches within SAMPLE_REACH eps of the rigid pose) fitted by ``umeyama``; the one with
    most inliers (|s R p + t - q| < eps) is re-fitted on its inliers up to ``REFIT_ROUNDS`` times.
    -> ``SimilarityFit`` (the rigid pose, scale 1, when nothing beats it).
    """
    p, q, eps = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64), np.asarray(eps, dtype=np.float64)
    if not (p.shape == q.shape and p.ndim == 2 and p.shape[1] == 3 and eps.shape == (len(p),)):
        raise ConfigError(f"similarity_consensus needs (N, 3) p, q and (N,) eps, got {p.shape}, {q.shape}, "
                          f"{eps.shape}")
    R0, t0 = np.asarray(T_rigid[:3, :3], dtype=np.float64), np.asarray(T_rigid[:3, 3], dtype=np.float64)
    best = SimilarityFit(1.0, R0, t0, _inliers(1.0, R0, t0, p, q, eps))
    need = 2 if yaw_only else 3
    # samples from the matches near the rigid pose, where the residual scale moves the right ones (a few
    # eps at the overlap's rim); from all of them when too few are near
    near = np.flatnonzero(_inliers(1.0, R0, t0, p, q, SAMPLE_REACH * eps))
    pool = near if len(near) >= max(need, 8) else np.arange(len(p))
    if len(pool) < need:
        return best
    for _ in range(draws):
        pick = pool[rng.choice(len(pool), size=need, replace=False)]
        s, R, t = umeyama(p[pick], q[pick], yaw_only)
        if not 1.0 / MAX_RESIDUAL <= s <= MAX_RESIDUAL:
            continue
        inliers = _inliers(s, R, t, p, q, eps)
        if inliers.sum() > best.inliers.sum():
            best = SimilarityFit(s, R, t, inliers)
    for _ in range(REFIT_ROUNDS):
        if best.inliers.sum() < need:
            break
        s, R, t = umeyama(p[best.inliers], q[best.inliers], yaw_only)
        inliers = _inliers(s, R, t, p, q, eps)
        if inliers.sum() < best.inliers.sum() or not s > 0:
            break
        changed = not np.array_equal(inliers, best.inliers)
        best = SimilarityFit(s, R, t, inliers)
        if not changed:
            break
    return best


def _inliers(s: float, R: np.ndarray, t: np.ndarray, p: np.ndarray, q: np.ndarray, eps: np.ndarray) -> np.ndarray:
    residual = p @ (s * R).T + t - q
    return np.einsum("ij,ij->i", residual, residual) < eps * eps


def similarity_icp(source: np.ndarray, target: TargetSurface, T_target_source: np.ndarray, voxel: float,
                   distances_voxels: tuple[float, ...], iterations: int) -> np.ndarray:
    """Refine a similarity (4, 4) by robust point-to-plane ICP of source (S, 3) onto the target, scale included.

    The verification's schedule (docs/ALGORITHM.md section 12) with one more unknown: each Gauss-Newton step
    solves rotation, translation and scale about the paired points' centroid (Cauchy weights of scale d / 2 for
    the cut-off d). Dense surfaces pin the scale where sparse keypoint matches only bound it (a keypoint's
    consensus threshold of a few voxels lets a 20 % scale error pass on an object). A step changes the scale by
    at most MAX_ICP_STEP_GROWTH; a fit whose scale ends outside [1 / MAX_ICP_SCALE, MAX_ICP_SCALE] has shrunk
    (or grown) the source onto a patch of the target, and the input pose is returned instead.
    """
    T = np.asarray(T_target_source, dtype=np.float64).copy()
    for distance_voxels in distances_voxels:
        cutoff = float(distance_voxels) * voxel
        for _ in range(iterations):
            pairs = target.robust_pairs(source, T, cutoff, min_pairs=7)  # seven unknowns
            if pairs is None:
                break
            p, _, n, residual, weight = pairs
            centre = p.mean(axis=0)
            arm = p - centre
            J = np.column_stack([np.cross(arm, n), n, np.einsum("ni,ni->n", arm, n)])  # (K, 7): rotation, shift, scale
            x = np.linalg.lstsq((J * weight[:, None]).T @ J, -(J * weight[:, None]).T @ residual, rcond=None)[0]
            w, shift, growth = x[:3], x[3:6], float(np.clip(x[6], -MAX_ICP_STEP_GROWTH, MAX_ICP_STEP_GROWTH))
            angle = float(np.linalg.norm(w))
            R = Rotation.from_rotvec(w).as_matrix()  # as the rigid step (verification.point_to_plane_step)
            step = np.eye(4)
            step[:3, :3] = (1.0 + growth) * R
            step[:3, 3] = centre + shift - step[:3, :3] @ centre
            T = step @ T
            if np.linalg.norm(shift) < 1e-3 * voxel and angle < 1e-5 and abs(growth) < 1e-5:
                break
    if not 1.0 / MAX_ICP_SCALE <= similarity_parts(T)[0] <= MAX_ICP_SCALE:
        return np.asarray(T_target_source, dtype=np.float64).copy()  # shrunk onto a patch: no fit of the surfaces
    return T


def rescale_about(scale: float, centre: np.ndarray) -> np.ndarray:
    """(4, 4) S(s, c): x -> c + s (x - c), the source rescaled by ``scale`` about ``centre`` (3,)."""
    S = np.eye(4)
    S[:3, :3] *= scale
    S[:3, 3] = (1.0 - scale) * np.asarray(centre, dtype=np.float64)
    return S


def similarity_parts(T_target_source: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(4, 4) ``[s R | t]`` -> (s, R (3, 3), t (3,)); s is the cube root of the determinant (1 for a rigid pose)."""
    T = np.asarray(T_target_source, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return s, T[:3, :3] / s, T[:3, 3].copy()


def register_similarity(prepared: PreparedPair, solve_rigid: Callable[[PreparedPair], RegistrationResult],
                        cfg: BufferXConfig, rng: np.random.Generator, run: RunLog) -> RegistrationResult:
    """``scale="estimate"`` (docs/ALGORITHM.md section 19): the rigid steps on the source rescaled into the target's
    units, the residual scale from each pass's consensus, a search over starting scales when none succeeds.

    prepared: the pair in the working frame; solve_rigid: the rigid steps (bootstrap to judgement) on a pair ->
    their result, whose ``scale`` carries the residual scale its consensus inliers showed. Pass 1 rescales the
    source by the prior (``bootstrap.scale``); while a pass's residual is off by more than
    ``solver.scale_rerun_above`` the next pass rescales by the corrected scale, at most ``solver.scale_passes``
    passes; when no pass is judged a success, the passes start again from the prior times each
    ``solver.scale_search`` factor in turn, until one is. The most confident settled pass is kept (settled:
    a pass ran its features at its final scale; the later on a tie; an unsettled one is no success); its pose,
    composed with its scale times its residual, maps the input source into the target frame, and so does
    every pose it reports.
    """
    with run.stage("scale"):  # each cloud's own voxel and radii, in its own units
        own = [cloud_scale(points, cfg.bootstrap, rng, role)
               for role, points in (("source", prepared.source), ("target", prepared.target))]
    prior = prior_scale(*own)
    centre = prepared.source.mean(axis=0)  # working frame; the rescaling keeps the source's centroid in place
    passes, results, poses = [], [], []
    for start in (1.0,) + tuple(cfg.solver.scale_search):  # the search only while no pass is judged a success
        if any(step.success for step in passes):
            break
        scale = prior * start
        for _ in range(cfg.solver.scale_passes):
            rescaled = dataclasses.replace(prepared, source=centre + scale * (prepared.source - centre))
            result = solve_rigid(rescaled)
            with run.stage("scale"):  # the residual: the consensus's, then the dense surfaces'
                T_pass = prepared.to_working_frame(result.T_target_source) @ rescale_about(result.scale, centre)
                voxel = result.voxel_size * prepared.scale
                surface = TargetSurface(voxel_downsample(prepared.target, voxel), cfg.verify.normal_neighbours)
                sample = strided_sample(voxel_downsample(rescaled.source, voxel), cfg.verify.max_points)
                T_pass = similarity_icp(sample, surface, T_pass, voxel, cfg.verify.distances_voxels,
                                        cfg.verify.iterations)
            residual = similarity_parts(T_pass)[0]
            passes.append(ScalePass(scale, residual, result.confidence, result.success))
            results.append(result)
            poses.append(T_pass @ rescale_about(scale, centre))  # working source -> working target
            if abs(residual - 1.0) <= cfg.solver.scale_rerun_above:
                break
            scale *= residual
    settled = [_settled(step.applied * step.residual, passes, cfg.solver.scale_rerun_above) for step in passes]
    kept = max(range(len(passes)), key=lambda k: (settled[k], passes[k].confidence, k))
    result, step = results[kept], passes[kept]
    s = step.applied * step.residual
    S_pass = rescale_about(step.applied, prepared.offset + centre / prepared.scale)  # input source -> rescaled
    estimate = ScaleEstimate(prior, tuple(r / prepared.scale for r in own[0].radii),
                             tuple(r / prepared.scale for r in own[1].radii), tuple(passes), kept)
    note = (f"scale estimated: s = {s:.5g} (prior {prior:.4g} from the clouds' own patch radii; {len(passes)} "
            f"pass(es), pass {kept + 1} kept)")
    result = _with_source_rescaled(result, S_pass, prepared.to_input_frame(poses[kept]), s, estimate, note)
    if result.success and not settled[kept]:
        finals = ", ".join(f"{p.applied * p.residual:.4g}" for p in passes)
        result = dataclasses.replace(result, success=False, confidence=min(result.confidence, UNSETTLED_CAP),
                                     failure_reason=f"the scale did not settle: the passes gave s = {finals}")
    return result


def _settled(scale: float, passes: list[ScalePass], tolerance: float) -> bool:
    """Did a pass run its features at ``scale``: its residual within ``tolerance`` and its own final scale within
    twice that of ``scale``?"""
    return any(abs(p.residual - 1.0) <= tolerance and abs(p.applied * p.residual / scale - 1.0) <= 2 * tolerance
               for p in passes)


def _with_source_rescaled(result: RegistrationResult, S_pass: np.ndarray, T_final: np.ndarray, s: float,
                          estimate: ScaleEstimate, note: str) -> RegistrationResult:
    """A pass's result with T_final (4, 4, input frames) as its pose and the poses it reports (verification,
    refinement, trace, alternatives) taken from the rescaled source back to the input source by S_pass (4, 4);
    the alternatives' rotations and shifts from the returned pose are the pass's (a rescaling changes neither)."""
    verification, refinement = result.verification, result.refinement
    if verification is not None:
        verification = dataclasses.replace(verification,
                                           T_target_source_global=verification.T_target_source_global @ S_pass)
    if refinement is not None:
        refinement = dataclasses.replace(refinement, T_target_source_global=refinement.T_target_source_global @ S_pass)
    trace = tuple(step if step.T_target_source is None else
                  dataclasses.replace(step, T_target_source=step.T_target_source @ S_pass) for step in result.trace)
    alternatives = tuple(dataclasses.replace(alternative, T_target_source=alternative.T_target_source @ S_pass)
                         for alternative in result.alternatives)
    return dataclasses.replace(result, T_target_source=T_final, scale=s,
                               scale_estimate=estimate, verification=verification, refinement=refinement,
                               trace=trace, alternatives=alternatives, notes=result.notes + (note,))
