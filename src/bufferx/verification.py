"""[ours] Local verification of a global pose: a fast robust point-to-plane ICP and what it shows.

The global pose from the consensus / solver is typically ~1 degree off (sparse keypoint matches,
a few-voxel inlier threshold). This stage runs a short coarse-to-fine point-to-plane ICP from it
on an evenly strided sample of the (downsampled) source against the whole (downsampled) target,
then measures the refined alignment:

- ``rotation_deg`` / ``shift_voxels``: how far the ICP had to move the pose. A right global pose
  sits in the basin of a fine alignment a degree or so away; a wrong one is dragged several
  degrees into whatever local fit it finds.
- ``overlap``: share of the sample with a target point within ``OVERLAP_RADIUS_VOXELS`` voxels.
- ``constraint``: how well the overlapping surfaces pin the pose, as the 3rd-smallest eigenvalue of
  the point-to-plane information matrix of the overlapping pairs (rotations taken about their
  centroid and scaled by their RMS radius, so it is unit-free, divided by the sample size). Aligning
  one plane only (a floor, a wall) leaves three directions free and this near 0.

The refined pose is used (``verify.apply``) unless the ICP lost overlap (``verify.min_overlap_ratio``).
Its effect on the returned pose, against the global pose of the same runs, and the schedules it was
chosen against: ``benchmarks/verification.py``, BENCHMARKS.md "Verification". Pure NumPy + SciPy
(``cKDTree``), a few tens of milliseconds. Why not Open3D's ICP: Open3D is an optional extra of this
package (the core install is NumPy / SciPy / PyTorch / numba) and this stage runs on every
registration; its point-to-plane variant also diverged on simulated spinning-LiDAR scans (see
``RefineConfig``), which the Cauchy-weighted, few-step version here on a 3,000-point sample did not.
``refine="icp"`` (Open3D GICP) stays the heavier optional dense refinement, run after this.
No randomness: the pipeline's random stream is untouched.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .config import VerificationConfig
from .evidence import AGREEMENT_MAX_ROTATION_DEG, AGREEMENT_MAX_SHIFT_VOXELS, RIVAL_ADVANTAGE_Z
from .geometry import local_normals, median_displacement, rotation_error_deg, strided_sample

__all__ = ["ALIKE_MAX_Z", "AlikePose", "OVERLAP_RADIUS_VOXELS", "PoseCheck", "TargetSurface", "Verification",
           "aligned_overlap", "check_pose", "overlap_mask", "point_to_plane_step", "strided_sample", "verify_pose"]

OVERLAP_RADIUS_VOXELS = 2.5  # a source point overlaps when a target point lies within this many voxels
OVERLAP_MAX_POINTS = 3000  # source points (evenly strided) in aligned_overlap
CONSTRAINT_RADIUS_VOXELS = 1.5  # pairs closer than this enter the information matrix
CONSTRAINT_FLOOR = 1e-6  # eigenvalues are reported at least this (log-friendly)
# a verified rival is still a different pose when this far from the verified pose (the bounds of
# consensus.distinct_rival; the shift as the median displacement of the source sample)
RIVAL_MIN_ROTATION_DEG = AGREEMENT_MAX_ROTATION_DEG
RIVAL_MIN_SHIFT_VOXELS = 2.0 * AGREEMENT_MAX_SHIFT_VOXELS
# a distinct verified rival "fits alike" when neither pose overlaps significantly more: |rival_advantage| at most
# this (the bar above which the rival fits better, mirrored: the pose fits significantly better below -3)
ALIKE_MAX_Z = RIVAL_ADVANTAGE_Z


@dataclass(frozen=True)
class Verification:
    """The locally refined pose and what it shows (see the module docstring).

    T_target_source (4, 4): the refined pose when ``accepted``, else the input pose; T_input (4, 4):
    the pose it started from. rotation_deg / shift_voxels: refined vs input pose (0 when not accepted
    is NOT implied: they describe the ICP's move even when it was rejected). overlap / constraint:
    measured at ``T_target_source``. iterations: ICP iterations run.
    """

    T_target_source: np.ndarray
    T_input: np.ndarray
    accepted: bool
    rotation_deg: float
    shift_voxels: float
    overlap: float
    constraint: float
    iterations: int


class TargetSurface:
    """The target (M, 3) as a k-d tree with per-point normals computed on demand (PCA of the
    ``neighbours`` nearest target points), shared by every pose verified against it."""

    def __init__(self, points: np.ndarray, neighbours: int = 10) -> None:
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
        self.neighbours = max(3, min(int(neighbours), len(self.points)))
        self._normals = np.full((len(self.points), 3), np.nan)

    @classmethod
    def of(cls, target: "np.ndarray | TargetSurface", neighbours: int = 10) -> "TargetSurface":
        """``target`` itself when it is a TargetSurface already (its own ``neighbours`` kept), else one built on the
        points (M, 3)."""
        return target if isinstance(target, cls) else cls(target, neighbours)

    def __len__(self) -> int:
        return len(self.points)

    def robust_pairs(self, points: np.ndarray, T: np.ndarray, cutoff: float, min_pairs: int = 6
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """One point-to-plane ICP step's pairs: points (S, 3) mapped by T (4, 4), each with its nearest target point
        closer than ``cutoff`` -> (mapped p (K, 3), target q (K, 3), normals n (K, 3), signed residuals (K,),
        Cauchy weights of scale cutoff / 2 (K,)), or None when fewer than ``min_pairs`` pairs are left."""
        mapped = points @ T[:3, :3].T + T[:3, 3]
        distance, index = self.tree.query(mapped, k=1, distance_upper_bound=cutoff)
        near = np.isfinite(distance)
        if near.sum() < min_pairs:
            return None
        p, j = mapped[near], index[near]
        q, n = self.points[j], self.normals(j)
        residual = np.einsum("ni,ni->n", p - q, n)
        return p, q, n, residual, 1.0 / (1.0 + (residual / (0.5 * cutoff)) ** 2)

    def icp_step(self, points: np.ndarray, T: np.ndarray, cutoff: float) -> np.ndarray | None:
        """One robust point-to-plane Gauss-Newton step (4, 4) for points (S, 3) at pose T (4, 4) on the pairs of
        ``robust_pairs`` (None when too few are left): the step of the verification and of the local registration."""
        pairs = self.robust_pairs(points, T, cutoff)
        if pairs is None:
            return None
        p, q, n, _, weight = pairs
        return point_to_plane_step(p, q, n, weight)

    def normals(self, index: np.ndarray) -> np.ndarray:
        """(len(index), 3) unit normals of the target points ``index`` (sign arbitrary). Each point's normal is
        computed once, from its own neighbours only, so it is the same whichever pose asked first."""
        missing = np.unique(index[np.isnan(self._normals[index, 0])])
        if len(missing):
            _, nb = self.tree.query(self.points[missing], k=self.neighbours)
            self._normals[missing] = local_normals(self.points, nb)
        return self._normals[index]


def verify_pose(
    source_sample: np.ndarray,
    target: TargetSurface,
    T_target_source: np.ndarray,
    voxel: float,
    cfg: VerificationConfig,
) -> Verification:
    """Refine T (4, 4) by robust point-to-plane ICP of source_sample (S, 3) onto the target, and measure.

    Coarse to fine: for each distance d in ``cfg.distances_voxels`` (multiples of the voxel), up to
    ``cfg.iterations`` Gauss-Newton steps on pairs closer than d with Cauchy weights of scale d / 2
    (so a pair at the cut-off counts a fifth of a perfect one); a stage ends early when a step moves
    less than 1e-3 voxels and 1e-3 degrees.
    """
    T_input = np.asarray(T_target_source, dtype=np.float64)
    T = T_input.copy()
    iterations = 0
    for distance_voxels in cfg.distances_voxels:
        cutoff = float(distance_voxels) * voxel
        for _ in range(cfg.iterations):
            step = target.icp_step(source_sample, T, cutoff)
            if step is None:
                break
            T = step @ T
            iterations += 1
            moved = np.linalg.norm(step[:3, 3]) / voxel
            if moved < 1e-3 and rotation_error_deg(step[:3, :3], np.eye(3)) < 1e-3:
                break
    overlap_before = _overlap(source_sample, target, T_input, voxel)
    overlap_after = _overlap(source_sample, target, T, voxel)
    accepted = overlap_after >= cfg.min_overlap_ratio * overlap_before
    T_out = T if accepted else T_input
    rotation = rotation_error_deg(T[:3, :3], T_input[:3, :3])
    shift = median_displacement(source_sample, T, T_input) / voxel
    return Verification(
        T_target_source=T_out,
        T_input=T_input,
        accepted=bool(accepted),
        rotation_deg=rotation,
        shift_voxels=shift,
        overlap=overlap_after if accepted else overlap_before,
        constraint=_constraint(source_sample, target, T_out, voxel),
        iterations=iterations,
    )


@dataclass(frozen=True)
class AlikePose:
    """A verified pose distinct from the verified pose that fits the target alike (docs/ALGORITHM.md section 12.1).

    T_target_source (4, 4): the pose (working frame); overlap: its aligned overlap on the verification's sample;
    rotation_deg / shift_voxels: its rotation from the verified pose (degrees) and the median displacement of the
    sample between the two (voxels); advantage: the paired (McNemar) z of its overlap over the pose's, in
    [-ALIKE_MAX_Z, ALIKE_MAX_Z].
    """

    T_target_source: np.ndarray
    overlap: float
    rotation_deg: float
    shift_voxels: float
    advantage: float


@dataclass(frozen=True)
class PoseCheck:
    """What the end of a registration measures on a global pose and its distinct rival (``check_pose``).

    verification: the local verification of the pose (None when ``verify.enabled`` is off); overlap: the
    aligned overlap at the verified pose (at the pose itself when off); rival_overlap: the same for the
    rival pose, verified the same way (0 without a rival); rival_distinct: the verified rival is still a
    different pose from the verified one (the ICP can pull a rival onto the pose: then it is no rival);
    rival_advantage: how much better the rival fits, as a paired (McNemar) statistic on the one source sample
    both overlaps count: (b - c) / sqrt(b + c), b the points only the rival lands on the target, c those only
    the pose does (0 without a rival or when b + c = 0; about N(0, 1) when the two fit alike); alike: the verified
    rival as an ``AlikePose`` when it is distinct and fits alike (|rival_advantage| <= ``ALIKE_MAX_Z``), else ();
    rival_pose (4, 4): the rival pose after the same verification (None without a rival).
    """

    verification: Verification | None
    overlap: float
    rival_overlap: float
    rival_distinct: bool = False
    rival_advantage: float = 0.0
    alike: tuple[AlikePose, ...] = ()
    rival_pose: np.ndarray | None = None


def check_pose(
    source_down: np.ndarray,
    target_down: "np.ndarray | TargetSurface",
    T_target_source: np.ndarray,
    T_rival: np.ndarray | None,
    voxel: float,
    cfg: VerificationConfig,
) -> PoseCheck:
    """Verify T (4, 4) and the rival pose (4, 4) or None on the downsampled clouds (N, 3), (M, 3).

    target_down: the points, or their ``TargetSurface`` (built with ``cfg.normal_neighbours``) when several poses
    are checked against one target: its tree and normals are then built once (a normal depends on the target
    alone, so the check is the same either way)."""
    surface = TargetSurface.of(target_down, cfg.normal_neighbours)
    sample = strided_sample(source_down, cfg.max_points)
    if not cfg.enabled:  # the rival is distinct from the pose by construction (consensus.distinct_rival)
        rival = 0.0 if T_rival is None else aligned_overlap(sample, surface, T_rival, voxel)
        advantage = 0.0 if T_rival is None else _advantage(sample, surface, T_target_source, T_rival, voxel)
        alike = () if T_rival is None else _alike(sample, T_target_source, T_rival, rival, advantage, voxel)
        return PoseCheck(None, aligned_overlap(sample, surface, T_target_source, voxel), rival, T_rival is not None,
                         advantage, alike, T_rival)
    verified = verify_pose(sample, surface, T_target_source, voxel, cfg)
    if T_rival is None:
        return PoseCheck(verified, verified.overlap, 0.0)
    rival = verify_pose(sample, surface, T_rival, voxel, cfg)
    distinct = (rotation_error_deg(rival.T_target_source[:3, :3], verified.T_target_source[:3, :3]) > RIVAL_MIN_ROTATION_DEG
                or median_displacement(sample, rival.T_target_source, verified.T_target_source) / voxel
                > RIVAL_MIN_SHIFT_VOXELS)
    advantage = _advantage(sample, surface, verified.T_target_source, rival.T_target_source, voxel)
    alike = _alike(sample, verified.T_target_source, rival.T_target_source, rival.overlap, advantage, voxel) \
        if distinct else ()
    return PoseCheck(verified, verified.overlap, rival.overlap, bool(distinct), advantage, alike, rival.T_target_source)


def _alike(sample: np.ndarray, T: np.ndarray, T_rival: np.ndarray, rival_overlap: float, advantage: float,
           voxel: float) -> tuple[AlikePose, ...]:
    """PoseCheck.alike: the distinct rival T_rival (4, 4) as an AlikePose of the pose T (4, 4) when they fit alike."""
    if abs(advantage) > ALIKE_MAX_Z:
        return ()
    return (AlikePose(np.asarray(T_rival, dtype=np.float64), float(rival_overlap),
                      rotation_error_deg(T_rival[:3, :3], T[:3, :3]),
                      median_displacement(sample, T_rival, T) / voxel, float(advantage)),)


def _advantage(sample: np.ndarray, target: "TargetSurface", T: np.ndarray, T_rival: np.ndarray, voxel: float) -> float:
    """PoseCheck.rival_advantage: McNemar's statistic of the two poses' overlap masks on one sample."""
    pose, rival = overlap_mask(sample, target, T, voxel), overlap_mask(sample, target, T_rival, voxel)
    only_rival, only_pose = int(np.sum(rival & ~pose)), int(np.sum(pose & ~rival))
    discordant = only_rival + only_pose
    return (only_rival - only_pose) / math.sqrt(discordant) if discordant else 0.0


def point_to_plane_step(p: np.ndarray, q: np.ndarray, n: np.ndarray, w: np.ndarray) -> np.ndarray:
    """One weighted Gauss-Newton step (4, 4) minimising sum w ((R p + t - q) . n)^2, linearised about the
    pairs' centroid (better conditioned than about the origin for far-from-origin clouds)."""
    c = p.mean(axis=0)
    pc, qc = p - c, q - c
    A = np.concatenate([np.cross(pc, n), n], axis=1)  # (K, 6): d residual / d (rotation vector, translation)
    b = -np.einsum("ni,ni->n", pc - qc, n)
    Aw = A * w[:, None]
    H = Aw.T @ A + 1e-9 * np.trace(Aw.T @ A) * np.eye(6) / 6.0
    x = np.linalg.solve(H, Aw.T @ b)
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    step = np.eye(4)
    step[:3, :3] = R
    step[:3, 3] = c + x[3:] - R @ c  # rotate about c, then translate
    return step


def aligned_overlap(
    source_down: np.ndarray,
    target: "TargetSurface | np.ndarray",
    T: np.ndarray,
    voxel: float,
    max_points: int = OVERLAP_MAX_POINTS,
) -> float:
    """Share of (at most ``max_points`` evenly strided) source points (N, 3) with a target point within
    ``OVERLAP_RADIUS_VOXELS * voxel`` after mapping them by T (4, 4). target: a TargetSurface or (M, 3)."""
    if len(source_down) == 0 or len(target) == 0:
        return 0.0
    return _overlap(strided_sample(source_down, max_points), TargetSurface.of(target), T, voxel)


def _overlap(source_sample: np.ndarray, target: TargetSurface, T: np.ndarray, voxel: float) -> float:
    if len(source_sample) == 0:
        return 0.0
    return float(np.mean(overlap_mask(source_sample, target, T, voxel)))


def overlap_mask(source_sample: np.ndarray, target: TargetSurface, T: np.ndarray, voxel: float) -> np.ndarray:
    """(S,) True where a sample point mapped by T (4, 4) has a target point within ``OVERLAP_RADIUS_VOXELS`` voxels."""
    mapped = source_sample @ T[:3, :3].T + T[:3, 3]
    distance, _ = target.tree.query(mapped, k=1, distance_upper_bound=OVERLAP_RADIUS_VOXELS * voxel)
    return np.isfinite(distance)


def _constraint(source_sample: np.ndarray, target: TargetSurface, T: np.ndarray, voxel: float) -> float:
    """3rd-smallest eigenvalue of the unit-free point-to-plane information matrix (see module docstring)."""
    if len(source_sample) == 0:
        return CONSTRAINT_FLOOR
    mapped = source_sample @ T[:3, :3].T + T[:3, 3]
    distance, index = target.tree.query(mapped, k=1, distance_upper_bound=CONSTRAINT_RADIUS_VOXELS * voxel)
    near = np.isfinite(distance)
    if near.sum() < 6:
        return CONSTRAINT_FLOOR
    p, n = mapped[near], target.normals(index[near])
    centred = p - p.mean(axis=0)
    radius = math.sqrt(float(np.mean(np.einsum("ni,ni->n", centred, centred)))) or 1.0
    J = np.concatenate([n, np.cross(centred / radius, n)], axis=1)
    eigenvalues = np.linalg.eigvalsh(J.T @ J / len(source_sample))
    return float(max(eigenvalues[2], CONSTRAINT_FLOOR))
