"""The evidence a registration gathers about its own answer (issue 6), judged by ``confidence.py``.

``Evidence`` is what the pipeline knows at the end of a registration: the solver's inliers, the
consensus winner's support and its margin over the best rival, whether the scales agree on the pose
and how much of the source lands on the target under the final pose. All of it is scale-free
(counts, ratios, voxel-normalised distances). ``ScaleMatches`` are one scale's matches and the pose
each proposes; ``scale_agreement_evidence`` compares each scale's own best hypothesis with the final
pose; ``distinct_rival`` finds the best-supported *different* pose. Nothing here knows the calibrated
model: the agreement thresholds the model was fitted with are passed in (``confidence.evidence_to_dict``).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

if TYPE_CHECKING:
    from .verification import PoseCheck

__all__ = [
    "AGREEMENT_MAX_ROTATION_DEG",
    "AGREEMENT_MAX_SHIFT_VOXELS",
    "Evidence",
    "ScaleAgreement",
    "ScaleMatches",
    "distinct_rival",
    "scale_agreement_evidence",
]

# a scale "agrees" when its own best hypothesis is within these of the final (global) pose (the
# defaults of a model without agreement ``params``, and of ``distinct_rival``)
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
    ran). rival_support / rival_overlap: the same for the best *distinct* pose (``distinct_rival``: the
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
        given thresholds (the judging model's: ``confidence.evidence_to_dict``)."""
        agreement = self.scale_agreement(max_rotation_deg, max_shift_voxels)
        return {
            "valid": bool(self.valid),
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": _finite(self.inlier_ratio),
            "num_correspondences": int(self.num_correspondences),
            "num_consensus": int(self.num_consensus),
            "consensus_ratio": _finite(self.consensus_ratio),
            "margin": _finite(self.margin),
            "num_scales": self.num_scales,
            "scale_agreement": agreement,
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


def _finite(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class ScaleAgreement:
    """Per scale that ran (in run order): its own best hypothesis against the final pose, None for a
    scale without matches. rotation_deg: rotation angle to the final pose; shift_voxels: median
    displacement |T_k p - T p| / voxel over that hypothesis' inlier matches; consensus: its inliers."""

    rotation_deg: tuple[float | None, ...]
    shift_voxels: tuple[float | None, ...]
    consensus: tuple[int | None, ...]


def scale_agreement_evidence(
    scales: Sequence[ScaleMatches],
    eps: np.ndarray,
    T: np.ndarray,
    voxel: float,
    chunk_size: int = 256,
) -> ScaleAgreement:
    """Per scale: how far its own best hypothesis is from the final pose T (4, 4).

    scales: each scale's matches as the pipeline pools them (``ScaleMatches.pool``); eps: the pooled
    per-match inlier thresholds (sum L_k,). Each scale's best hypothesis is chosen on that scale's
    own matches (independent of the other scales).
    """
    from .consensus import best_hypothesis
    from .geometry import make_transform, median_displacement, rotation_error_deg

    rotations: list[float | None] = []
    shifts: list[float | None] = []
    consensus: list[int | None] = []
    start = 0
    for scale in scales:
        p, q, R, t = scale.p, scale.q, scale.R, scale.t
        n = len(p)
        eps_k = eps[start : start + n]
        start += n
        if n == 0:
            rotations.append(None)
            shifts.append(None)
            consensus.append(None)
            continue
        best, mask, _ = best_hypothesis(R, t, p, q, eps_k, chunk_size)
        T_k = make_transform(R[best], t[best])
        rotations.append(rotation_error_deg(T_k[:3, :3], T[:3, :3]))
        support = p[mask] if mask.any() else p[best : best + 1]
        shifts.append(median_displacement(support, T_k, T) / voxel)
        consensus.append(int(mask.sum()))
    return ScaleAgreement(tuple(rotations), tuple(shifts), tuple(consensus))


def distinct_rival(
    R: np.ndarray,
    t: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    eps: np.ndarray,
    counts: np.ndarray,
    T: np.ndarray,
    voxel: float,
    max_rotation_deg: float = AGREEMENT_MAX_ROTATION_DEG,
    max_shift_voxels: float = 2.0 * AGREEMENT_MAX_SHIFT_VOXELS,
    candidates: int = 256,
    triples: np.ndarray | None = None,
) -> tuple[np.ndarray | None, float]:
    """The best-supported hypothesis that is a *different* answer from T (4, 4), refined on its own inliers.

    R (H, 3, 3), t (H, 3): the hypotheses (one per match, then any triples'); p, q (L, 3), eps (L,): the matches
    and their thresholds; counts (H,): each hypothesis' inliers. A rival must be a different pose
    (rotation to T above ``max_rotation_deg`` or, at the centroid of p, a displacement above
    ``max_shift_voxels`` voxels), before and after its refinement, and be supported by other matches
    than T (at most half of its inliers are inliers of T): a noisy copy of the winner is no rival.
    The ``candidates`` best-supported different poses are tried in order. ``triples`` (K, 3): the matches
    the last K hypotheses were fitted to (``consensus.triple_hypotheses``); one fitted to an inlier of T is
    left out before the candidates are chosen (thousands of such near copies would fill the list).
    Returns (T_rival (4, 4) or None when there is none, its support / the best support).
    """
    from .geometry import make_transform
    from .solvers.refit import kabsch_refit

    if len(counts) == 0 or counts.max() <= 0:
        return None, 0.0
    centre = p.mean(axis=0)

    def different(R_h: np.ndarray, t_h: np.ndarray) -> np.ndarray:
        """(H,) bool for poses R_h (H, 3, 3), t_h (H, 3)."""
        cos = (np.einsum("ij,hij->h", T[:3, :3], R_h) - 1.0) / 2.0
        angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        shift = np.linalg.norm(R_h @ centre + t_h - (T[:3, :3] @ centre + T[:3, 3]), axis=1) / voxel
        return (angle > max_rotation_deg) | (shift > max_shift_voxels)

    final_inliers = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) < eps
    candidate = different(R, t)
    if triples is not None and len(triples):
        triples = np.asarray(triples).reshape(-1, 3)
        candidate[len(R) - len(triples):] &= ~final_inliers[triples].any(axis=1)
    order = np.flatnonzero(candidate)
    order = order[np.argsort(-counts[order], kind="stable")][:candidates]
    if len(order) == 0:
        return None, 0.0
    # inlier masks of the candidates (C, L) in one go
    residual = p[None] @ R[order].transpose(0, 2, 1) + (t[order][:, None, :] - q[None])
    owns = np.einsum("cli,cli->cl", residual, residual) < (eps * eps)[None]
    for index, own in zip(order, owns):
        if not own.any() or (own & final_inliers).sum() > 0.5 * own.sum():
            continue
        T_rival = make_transform(R[index], t[index])
        if own.sum() >= 3:
            T_rival, _ = kabsch_refit(T_rival, p[own], q[own], tau=float(np.median(eps)), iterations=10, inliers_only=True)
            if not different(T_rival[None, :3, :3], T_rival[None, :3, 3])[0]:
                continue
        return T_rival, float(counts[index] / counts.max())
    return None, 0.0
