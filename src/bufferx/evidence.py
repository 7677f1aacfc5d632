"""The evidence a registration gathers about its own answer, judged by ``confidence.py``: data only.

``Evidence`` is what the pipeline knows at the end of a registration: the solver's inliers, the
consensus winner's support and its margin over the best rival, whether the scales agree on the pose
and how much of the source lands on the target under the final pose. All of it is scale-free
(counts, ratios, voxel-normalised distances). ``ScaleMatches`` are one scale's matches and the pose
each proposes. The stages that own them compute the values: the per-scale agreement and the distinct
rival pose in ``consensus.py`` (``scale_agreement_evidence``, ``distinct_rival``), the overlaps and the
verification in ``verification.py`` (``check_pose``). Nothing here knows the calibrated model: the
agreement thresholds the model was fitted with are passed in (``confidence.evidence_report``); the
result's typed form is ``result.EvidenceReport``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .result import EvidenceReport

if TYPE_CHECKING:
    from .verification import PoseCheck

__all__ = [
    "AGREEMENT_MAX_ROTATION_DEG",
    "AGREEMENT_MAX_SHIFT_VOXELS",
    "Evidence",
    "RIVAL_ADVANTAGE_Z",
    "ScaleMatches",
]

# a scale "agrees" when its own best hypothesis is within these of the final (global) pose (the
# defaults of a model without agreement ``params``, and of ``consensus.distinct_rival``)
AGREEMENT_MAX_ROTATION_DEG = 10.0
AGREEMENT_MAX_SHIFT_VOXELS = 5.0  # median displacement over that hypothesis' own inlier matches
# a distinct rival fits better when its paired overlap advantage (PoseCheck.rival_advantage, ~N(0, 1) when the
# two poses fit alike) exceeds this: 3 sigma. A bare "overlaps more" capped the bundled demo pair's right pose,
# whose weakly supported rival overlapped 0.419 against its 0.414; the wrong Hesai pose the rule is for: 0.085
# against 0.191
RIVAL_ADVANTAGE_Z = 3.0


@dataclass(frozen=True)
class ScaleMatches:
    """The mutual matches of one scale and the pose hypothesis each proposes. L matches.

    p (L, 3) source keypoints, q (L, 3) their target keypoints (working frame); R (L, 3, 3), t (L, 3):
    each match's hypothesis ``q = R p + t`` (consensus.hypotheses_from_matches).
    """

    p: np.ndarray
    q: np.ndarray
    R: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return len(self.p)

    @classmethod
    def pool(cls, scales: Sequence["ScaleMatches"]) -> "ScaleMatches":
        """The scales' matches concatenated in order (sum L_k matches)."""
        return cls(*(np.concatenate([getattr(s, name) for s in scales]) for name in ("p", "q", "R", "t")))


@dataclass(frozen=True)
class Evidence:
    """What the pipeline knows about its answer at the end of a registration.

    num_inliers: the solver's inliers (0 when it found no valid solution); num_correspondences: the
    pooled mutual matches; num_consensus: inliers of the winning hypothesis; margin: rival / winner
    support in [0, 1] (``consensus.consensus_margin``; lower is clearer); scale_rotation_deg /
    scale_shift_voxels: for each scale that ran, how far its own best hypothesis is from the final
    global pose (None for a scale without hypotheses); overlap: share of the downsampled source's
    points with a downsampled target point within ``OVERLAP_RADIUS_VOXELS`` voxels under the final
    pose (None until measured; ``verification.aligned_overlap``, after the local verification when it
    ran). rival_support / rival_overlap: the same for the best *distinct* pose (``consensus.distinct_rival``: the
    best-supported hypothesis far from the final pose, refined on its own inliers and verified like
    the winner), its support as a share of the winner's and its overlap; high values mean an
    ambiguous answer (a symmetric object, a box-like room, repeated structure). 0 when there is no
    rival. rival_distinct: the verified rival is still a different pose from the verified one;
    rival_advantage: how significantly it overlaps more, a paired z statistic (both None until measured;
    ``verification.PoseCheck``). verify_rotation_deg / verify_shift_voxels / constraint: what the local verification
    (verification.py) showed: how far its ICP moved the pose and how well the overlap pins it (None
    when it did not run). mode: "gravity" or "lrf" (bootstrap), None when unknown.
    """

    valid: bool
    num_inliers: int
    num_correspondences: int
    num_consensus: int
    margin: float
    scale_rotation_deg: tuple[float | None, ...] = ()
    scale_shift_voxels: tuple[float | None, ...] = ()
    overlap: float | None = None
    rival_support: float = 0.0
    rival_overlap: float | None = None
    verify_rotation_deg: float | None = None
    verify_shift_voxels: float | None = None
    constraint: float | None = None
    mode: str | None = None
    rival_distinct: bool | None = None
    rival_advantage: float | None = None

    @property
    def rival_fits_better(self) -> bool:
        """The verified rival, still a different pose, overlaps the target significantly more than the pose:
        ``rival_advantage`` (a paired z statistic) above ``RIVAL_ADVANTAGE_Z`` (the confidence's one rule
        outside its model: ``confidence.RIVAL_FITS_BETTER_CAP``)."""
        return bool(self.rival_distinct) and self.rival_advantage is not None and self.rival_advantage > RIVAL_ADVANTAGE_Z

    @property
    def num_scales(self) -> int:
        return len(self.scale_rotation_deg)

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0

    @property
    def consensus_ratio(self) -> float:
        return self.num_consensus / self.num_correspondences if self.num_correspondences else 0.0

    def scale_agreement(self, max_rotation_deg: float, max_shift_voxels: float) -> float | None:
        """Share of the scales whose best hypothesis is near the final pose; None with one scale.

        The thresholds are the judging model's (``confidence.agreement_thresholds``).
        """
        if self.num_scales < 2:
            return None
        agree = [
            r is not None and s is not None and r <= max_rotation_deg and s <= max_shift_voxels
            for r, s in zip(self.scale_rotation_deg, self.scale_shift_voxels)
        ]
        return float(np.mean(agree))

    def with_overlap(self, overlap: float, rival_overlap: float = 0.0, rival_distinct: bool | None = None,
                     rival_advantage: float | None = None) -> "Evidence":
        return dataclasses.replace(self, overlap=float(overlap), rival_overlap=float(rival_overlap),
                                   rival_distinct=rival_distinct,
                                   rival_advantage=None if rival_advantage is None else float(rival_advantage))

    def with_verification(self, rotation_deg: float, shift_voxels: float, constraint: float) -> "Evidence":
        return dataclasses.replace(self, verify_rotation_deg=float(rotation_deg), verify_shift_voxels=float(shift_voxels),
                                   constraint=float(constraint))

    def with_check(self, check: "PoseCheck") -> "Evidence":
        """Completed by ``verification.check_pose``: the overlaps and, when it ran, what the verification showed."""
        evidence = self.with_overlap(check.overlap, check.rival_overlap, check.rival_distinct, check.rival_advantage)
        verified = check.verification
        if verified is None:
            return evidence
        return evidence.with_verification(verified.rotation_deg, verified.shift_voxels, verified.constraint)

    def to_dict(self, max_rotation_deg: float, max_shift_voxels: float) -> dict[str, Any]:
        """JSON-ready (strict JSON: no NaN / inf), derived ratios included; ``scale_agreement`` at the
        given thresholds (the judging model's: ``confidence.evidence_to_dict``). ``EvidenceReport.to_dict``."""
        return EvidenceReport.of(self, max_rotation_deg, max_shift_voxels).to_dict()

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Evidence":
        return cls(
            valid=bool(data["valid"]),
            num_inliers=int(data["num_inliers"]),
            num_correspondences=int(data["num_correspondences"]),
            num_consensus=int(data["num_consensus"]),
            margin=float(data["margin"]),
            scale_rotation_deg=tuple(None if v is None else float(v) for v in data.get("scale_rotation_deg", ())),
            scale_shift_voxels=tuple(None if v is None else float(v) for v in data.get("scale_shift_voxels", ())),
            overlap=_optional_float(data.get("overlap")),
            rival_support=float(data.get("rival_support") or 0.0),
            rival_overlap=_optional_float(data.get("rival_overlap")),
            verify_rotation_deg=_optional_float(data.get("verify_rotation_deg")),
            verify_shift_voxels=_optional_float(data.get("verify_shift_voxels")),
            constraint=_optional_float(data.get("constraint")),
            mode=data.get("mode"),
            rival_distinct=None if data.get("rival_distinct") is None else bool(data["rival_distinct"]),
            rival_advantage=_optional_float(data.get("rival_advantage")),
        )


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)
