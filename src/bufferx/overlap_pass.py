"""[ours] The overlap pass (docs/ALGORITHM.md section 1.8): keypoints where a pose lays the clouds on each other.

Farthest-point sampling spreads a cloud's keypoints over all of it. When two scans share a tenth to a third of
their surface, most keypoints then sit where the other cloud has nothing, and the few in the shared part give a
pose with weak evidence, or lose it to a pose that lays two floors on each other. When the registration's pose
is not judged a success, the pose and its distinct rival still say where the overlap probably is: this module
marks, per cloud, the downsampled points that a point of the other cloud lies near under one of those poses
(``implied_overlap``), as ``CandidateMask`` regions for the keypoints of one more solve (``overlap_regions``), and
keeps that solve's result only when the calibrated judge accepts it (``second_look``; the retry of section 1.6
keeps the more confident: ``more_confident``). The pass only decides where keypoints are drawn: matching,
consensus, solver, verification and the judgement are the pipeline's own, so a pose is never kept for its overlap
alone. No randomness.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
from scipy.spatial import cKDTree

from .config import OverlapPassConfig
from .feature_cache import CandidateMask

if TYPE_CHECKING:
    from .bootstrap import BootstrapEstimate
    from .result import RegistrationResult, ScaleTrace
    from .verification import PoseCheck

__all__ = ["Attempt", "MIN_OVERLAP_POINTS", "implied_overlap", "more_confident", "overlap_regions", "second_look"]

# fewer marked points in either cloud than this and no pass runs: three points are the least that pin a rigid pose
MIN_OVERLAP_POINTS = 3


@dataclass(frozen=True)
class Attempt:
    """One solve of the pipeline: its result, the bootstrap estimate it ran on, and the poses it found between that
    estimate's clouds (4, 4 each; working frame, levelled when the estimate levelled the pair): the returned pose
    first, then the verified rival when it stayed distinct (``verification.PoseCheck``). tries: the notes on the
    attempts compared before it (``more_confident``), added to the result's notes by ``final``."""

    result: RegistrationResult
    boot: BootstrapEstimate
    poses: tuple[np.ndarray, ...]
    tries: tuple[str, ...] = ()

    @classmethod
    def of(cls, result: RegistrationResult, boot: BootstrapEstimate, T: np.ndarray, check: PoseCheck) -> "Attempt":
        """The attempt that returned ``result`` at the pose T (4, 4), with the verified rival of its ``check``."""
        rival = (check.rival_pose,) if check.rival_distinct and check.rival_pose is not None else ()
        return cls(result, boot, (np.asarray(T, dtype=np.float64), *rival))

    def after(self, trace: tuple[ScaleTrace, ...]) -> "Attempt":
        """The attempt with ``trace`` (the cascade's screening step) before its own steps."""
        return dataclasses.replace(self, result=dataclasses.replace(self.result, trace=trace + self.result.trace))

    def final(self) -> RegistrationResult:
        """The result with the notes on the attempts compared before it."""
        return dataclasses.replace(self.result, notes=self.result.notes + self.tries) if self.tries else self.result


def implied_overlap(source_down: np.ndarray, target_down: np.ndarray, T: np.ndarray, radius: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The overlap the pose T (4, 4) implies: (source (K,) bool, target (K',) bool), the source points with a
    target point within ``radius`` once moved by T, and the target points with a moved source point as near."""
    moved = source_down @ T[:3, :3].T + T[:3, 3]
    near_target, _ = cKDTree(target_down).query(moved, k=1, distance_upper_bound=radius)
    near_source, _ = cKDTree(moved).query(target_down, k=1, distance_upper_bound=radius)
    return np.isfinite(near_target), np.isfinite(near_source)


def overlap_regions(boot: BootstrapEstimate, poses: tuple[np.ndarray, ...], cfg: OverlapPassConfig
                    ) -> dict[str, CandidateMask] | None:
    """Per role ("source", "target") the keypoint candidates of the pass: the union over ``poses`` of the overlap
    each implies (``implied_overlap`` at ``cfg.radius_voxels`` voxels). None when there is no pose, or when either
    cloud has fewer than ``MIN_OVERLAP_POINTS`` marked points (no pose can come from there)."""
    if not poses:
        return None
    radius = cfg.radius_voxels * boot.voxel_size
    source = np.zeros(len(boot.source_down), dtype=bool)
    target = np.zeros(len(boot.target_down), dtype=bool)
    for T in poses:
        in_source, in_target = implied_overlap(boot.source_down, boot.target_down, T, radius)
        source |= in_source
        target |= in_target
    if min(source.sum(), target.sum()) < MIN_OVERLAP_POINTS:
        return None
    return {"source": CandidateMask(source), "target": CandidateMask(target)}


def more_confident(first: Attempt, second: Attempt, tried: str, again: str) -> Attempt:
    """The attempt with the higher confidence (a tie keeps the first): the retry's rule (section 1.6)."""
    return _kept(first, second, second.result.confidence > first.result.confidence, tried, again, "the more confident")


def _kept(first: Attempt, second: Attempt, keep_second: bool, tried: str, again: str, why: str) -> Attempt:
    """``second`` when ``keep_second``, else ``first``, with the notes on both tries so far and this one: "``tried``
    was not judged a success (confidence ...); solved again ``again`` (confidence ...): kept the first / the
    second, ``why``"."""
    kept, which = (second, "the second") if keep_second else (first, "the first")
    note = (f"{tried} was not judged a success (confidence {first.result.confidence:.2f}); solved again {again} "
            f"(confidence {second.result.confidence:.2f}): kept {which}, {why}")
    return dataclasses.replace(kept, tries=first.tries + second.tries + (note,))


def second_look(attempt: Attempt, cfg: OverlapPassConfig, solve: Callable[[dict[str, CandidateMask]], Attempt]
                ) -> Attempt:
    """The overlap pass after ``attempt`` (its pose not judged a success): ``solve(regions)`` with the keypoints in
    ``overlap_regions`` of its pose and its distinct rival, kept only when the calibrated judge accepts its pose;
    ``attempt`` itself otherwise, and without a distinct rival or regions. Why (docs/ALGORITHM.md section 1.8):
    evidence drawn where a pose says the clouds overlap reads high for wrong poses too, so a more confident pass
    that is no success is not a better answer, and its confidence would not be the calibrated one that align and
    localize weigh; sampling the pose's own overlap alone (no rival) confirmed wrong poses."""
    regions = overlap_regions(attempt.boot, attempt.poses, cfg) if len(attempt.poses) > 1 else None
    if regions is None:
        return attempt
    second = solve(regions)
    marked = f"{regions['source'].count} source, {regions['target'].count} target points"
    why = "judged a success" if second.result.success else "the second is not judged a success either"
    return _kept(attempt, second, second.result.success, "the pose", f"on the overlap it implies ({marked})", why)
