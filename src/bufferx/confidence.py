"""A calibrated ``success`` and ``confidence`` for one registration (issue 6).

``Evidence`` is what the pipeline knows at the end of a registration: the solver's inliers, the
consensus winner's support and its margin over the best rival, whether the scales agree on the pose
and how much of the source lands on the target under the final pose. All of it is scale-free
(counts, ratios, voxel-normalised distances).

``ConfidenceModel`` is a logistic regression on a few transformed evidence features, fitted on
simulated pairs (positive and non-overlapping ones) by ``benchmarks/calibrate_confidence.py`` and
shipped as ``data/confidence.json``: ``confidence`` = the model's probability that the pose is
right (within the protocol's RTE / RRE thresholds), ``success`` = confidence >= the shipped
threshold (chosen for >= 99 % precision on the calibration pairs) and a valid solver result.
The coefficients are sign-constrained, so the confidence never decreases when an inlier count, a
ratio, the overlap or the agreement grows, nor when the consensus margin gets clearer. The shipped
file is part of the install: missing or malformed, it raises ``ConfidenceModelError``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from .errors import BufferXError

if TYPE_CHECKING:
    from .verification import PoseCheck

__all__ = [
    "AGREEMENT_MAX_ROTATION_DEG",
    "AGREEMENT_MAX_SHIFT_VOXELS",
    "FEATURES",
    "MODEL_PATH",
    "ConfidenceModel",
    "ConfidenceModelError",
    "Evidence",
    "ScaleAgreement",
    "ScaleMatches",
    "distinct_rival",
    "judge",
    "load_model",
    "scale_agreement_evidence",
]

MODEL_PATH = Path(__file__).parent / "data" / "confidence.json"
MODEL_FORMAT = "bufferx-confidence-v1"
# log(offset + rotation): right poses move ~0.3-2 deg under the local refinement, wrong ones several;
# the offset keeps sub-0.1-deg moves (already converged) from dominating the feature
VERIFY_ROTATION_OFFSET_DEG = 0.25
# a scale "agrees" when its own best hypothesis is within these of the final (global) pose
AGREEMENT_MAX_ROTATION_DEG = 10.0
AGREEMENT_MAX_SHIFT_VOXELS = 5.0  # median displacement over that hypothesis' own inlier matches


class ConfidenceModelError(BufferXError):
    """A confidence model file is missing or malformed (for the shipped one: a broken install)."""


# --------------------------------------------------------------------------- #
# Evidence
# --------------------------------------------------------------------------- #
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
    rival. verify_rotation_deg / verify_shift_voxels / constraint: what the local verification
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

    @property
    def num_scales(self) -> int:
        return len(self.scale_rotation_deg)

    @property
    def inlier_ratio(self) -> float:
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0

    @property
    def consensus_ratio(self) -> float:
        return self.num_consensus / self.num_correspondences if self.num_correspondences else 0.0

    def scale_agreement(self, max_rotation_deg: float | None = None, max_shift_voxels: float | None = None) -> float | None:
        """Share of the scales whose best hypothesis is near the final pose; None with one scale.

        Thresholds default to the shipped model's (``params``), else AGREEMENT_MAX_ROTATION_DEG / _SHIFT_VOXELS.
        """
        if self.num_scales < 2:
            return None
        if max_rotation_deg is None or max_shift_voxels is None:
            default_rotation, default_shift = _agreement_thresholds()
            max_rotation_deg = default_rotation if max_rotation_deg is None else max_rotation_deg
            max_shift_voxels = default_shift if max_shift_voxels is None else max_shift_voxels
        agree = [
            r is not None and s is not None and r <= max_rotation_deg and s <= max_shift_voxels
            for r, s in zip(self.scale_rotation_deg, self.scale_shift_voxels)
        ]
        return float(np.mean(agree))

    def with_overlap(self, overlap: float, rival_overlap: float = 0.0) -> "Evidence":
        return dataclasses.replace(self, overlap=float(overlap), rival_overlap=float(rival_overlap))

    def with_verification(self, rotation_deg: float, shift_voxels: float, constraint: float) -> "Evidence":
        return dataclasses.replace(self, verify_rotation_deg=float(rotation_deg), verify_shift_voxels=float(shift_voxels),
                                   constraint=float(constraint))

    def with_check(self, check: "PoseCheck") -> "Evidence":
        """Completed by ``verification.check_pose``: the overlaps and, when it ran, what the verification showed."""
        evidence = self.with_overlap(check.overlap, check.rival_overlap)
        verified = check.verification
        if verified is None:
            return evidence
        return evidence.with_verification(verified.rotation_deg, verified.shift_voxels, verified.constraint)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (strict JSON: no NaN / inf), derived ratios included."""
        agreement = self.scale_agreement()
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
        )


def _agreement_thresholds() -> tuple[float, float]:
    """(rotation degrees, shift voxels) of the agreement: the shipped model's, else the module's defaults."""
    params = load_model().params
    return (float(params.get("max_rotation_deg", AGREEMENT_MAX_ROTATION_DEG)),
            float(params.get("max_shift_voxels", AGREEMENT_MAX_SHIFT_VOXELS)))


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
) -> tuple[np.ndarray | None, float]:
    """The best-supported hypothesis that is a *different* answer from T (4, 4), refined on its own inliers.

    R (H, 3, 3), t (H, 3): the hypotheses (one per match, H == L); p, q (L, 3), eps (L,): the matches
    and their thresholds; counts (H,): each hypothesis' inliers. A rival must be a different pose
    (rotation to T above ``max_rotation_deg`` or, at the centroid of p, a displacement above
    ``max_shift_voxels`` voxels), before and after its refinement, and be supported by other matches
    than T (at most half of its inliers are inliers of T): a noisy copy of the winner is no rival.
    The ``candidates`` best-supported different poses are tried in order.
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
    order = np.flatnonzero(different(R, t))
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


# --------------------------------------------------------------------------- #
# Features: name -> (evidence -> value or None when unknown, failure message)
# --------------------------------------------------------------------------- #
def _agreement(e: Evidence, params: dict[str, Any]) -> float | None:
    return e.scale_agreement(
        float(params.get("max_rotation_deg", AGREEMENT_MAX_ROTATION_DEG)),
        float(params.get("max_shift_voxels", AGREEMENT_MAX_SHIFT_VOXELS)),
    )


def _agreement_message(e: Evidence, params: dict[str, Any]) -> str:
    a = _agreement(e, params)
    if a is None:
        return "one scale only: no cross-scale agreement to confirm the pose"
    k = int(round((a or 0.0) * e.num_scales))
    return f"the scales disagree: {k} of {e.num_scales} per-scale best hypotheses agree with the pose"


FEATURES: dict[str, tuple[Callable[[Evidence, dict], float | None], Callable[[Evidence, dict], str]]] = {
    "log_inliers": (
        lambda e, _: math.log1p(e.num_inliers),
        lambda e, _: f"only {e.num_inliers} solver inliers",
    ),
    "inlier_ratio": (
        lambda e, _: e.inlier_ratio,
        lambda e, _: f"low inlier ratio {e.inlier_ratio:.3f} ({e.num_inliers} of {e.num_correspondences} matches)",
    ),
    "log_consensus": (
        lambda e, _: math.log1p(e.num_consensus),
        lambda e, _: f"only {e.num_consensus} consensus inliers",
    ),
    "consensus_ratio": (
        lambda e, _: e.consensus_ratio,
        lambda e, _: f"low consensus ratio {e.consensus_ratio:.3f} ({e.num_consensus} of {e.num_correspondences} matches)",
    ),
    "margin": (
        lambda e, _: float(e.margin),
        lambda e, _: f"weak consensus margin: the best rival hypothesis has {e.margin:.0%} of the winner's support",
    ),
    "overlap": (
        lambda e, _: e.overlap,
        lambda e, _: f"low overlap {e.overlap or 0.0:.2f} of the aligned clouds",
    ),
    "agreement": (_agreement, _agreement_message),
    "single_scale": (
        lambda e, _: float(e.num_scales < 2),
        lambda e, _: "only one scale ran",
    ),
    "rival_support": (
        lambda e, _: float(e.rival_support),
        lambda e, _: f"ambiguous: a different pose has {e.rival_support:.0%} of the winner's consensus support",
    ),
    "rival_overlap": (
        lambda e, _: e.rival_overlap,
        lambda e, _: f"ambiguous: a different pose also overlaps {e.rival_overlap or 0.0:.2f} of the aligned clouds",
    ),
    # the local verification (verification.py); None (imputed) when it did not run
    "log_verify_rotation": (
        lambda e, _: None if e.verify_rotation_deg is None else math.log(VERIFY_ROTATION_OFFSET_DEG + e.verify_rotation_deg),
        lambda e, _: f"the local refinement had to rotate the pose by {e.verify_rotation_deg or 0.0:.1f} deg",
    ),
    "log_constraint": (
        lambda e, _: None if e.constraint is None else math.log(max(e.constraint, 1e-6)),
        lambda e, _: f"the overlapping surfaces barely pin the pose (constraint {e.constraint or 0.0:.1e}: mostly one plane)",
    ),
    "lrf_mode": (
        lambda e, _: None if e.mode is None else float(e.mode == "lrf"),
        lambda e, _: "no common gravity axis (LRF mode): the evidence must be stronger",
    ),
}


# --------------------------------------------------------------------------- #
# The model
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class ConfidenceModel:
    """p = sigmoid(intercept + sum_i coef_i * (x_i - mean_i) / scale_i) over ``features`` (names in
    FEATURES). ``impute``: value used for a feature the evidence does not know (e.g. the agreement
    when one scale ran); ``reference``: a typical value of each feature on right poses (used to say
    which evidence was weak); ``params``: feature parameters (agreement thresholds)."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    intercept: float
    threshold: float
    impute: dict[str, float] = field(default_factory=dict)
    reference: dict[str, float] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [f for f in self.features if f not in FEATURES]
        if unknown:
            raise ConfidenceModelError(f"confidence model: unknown feature(s) {unknown}; known: {sorted(FEATURES)}")
        n = len(self.features)
        for name in ("mean", "scale", "coef"):
            value = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if len(value) != n or not np.isfinite(value).all():
                raise ConfidenceModelError(f"confidence model: {name} must hold {n} finite numbers, got {value.tolist()}")
            object.__setattr__(self, name, value)
        if np.any(self.scale <= 0):
            raise ConfidenceModelError("confidence model: every scale must be positive")
        if not (math.isfinite(self.intercept) and 0.0 < self.threshold < 1.0):
            raise ConfidenceModelError(f"confidence model: bad intercept {self.intercept} or threshold {self.threshold}")

    # ---- evaluation ------------------------------------------------------
    def values(self, evidence: Evidence) -> np.ndarray:
        """Raw feature values (n,), unknown ones imputed."""
        out = np.empty(len(self.features))
        for k, name in enumerate(self.features):
            value = FEATURES[name][0](evidence, self.params)
            if value is None or not math.isfinite(value):
                value = self.impute.get(name, float(self.mean[k]))
            out[k] = value
        return out

    def logit(self, evidence: Evidence) -> float:
        z = (self.values(evidence) - self.mean) / self.scale
        return float(self.intercept + z @ self.coef)

    def probability(self, evidence: Evidence) -> float:
        """The calibrated probability in [0, 1] that the pose is right."""
        if not evidence.valid and evidence.num_correspondences == 0:
            return 0.0
        return float(_sigmoid(self.logit(evidence)))

    def weakest(self, evidence: Evidence, limit: int = 2) -> list[str]:
        """Messages for the features that pulled the confidence down most against a typical right pose."""
        x = self.values(evidence)
        ref = np.array([self.reference.get(n, m) for n, m in zip(self.features, self.mean)])
        deficit = self.coef * (x - ref) / self.scale  # < 0: this feature lowers the logit
        order = [int(i) for i in np.argsort(deficit) if deficit[i] < 0]
        return [FEATURES[self.features[i]][1](evidence, self.params) for i in order[:limit]]

    def judge(self, evidence: Evidence) -> tuple[bool, float, str | None]:
        """-> (success, confidence, failure_reason); success needs a valid solver result too."""
        confidence = self.probability(evidence)
        if confidence >= self.threshold and evidence.valid:
            return True, confidence, None
        weak = self.weakest(evidence)
        why = "; ".join(weak) if weak else "weak evidence overall"
        return False, confidence, f"confidence {confidence:.2f} below {self.threshold:.2f}: {why}"

    # ---- (de)serialisation -----------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "features": list(self.features),
            "mean": [float(v) for v in self.mean],
            "scale": [float(v) for v in self.scale],
            "coef": [float(v) for v in self.coef],
            "intercept": float(self.intercept),
            "threshold": float(self.threshold),
            "impute": {k: float(v) for k, v in self.impute.items()},
            "reference": {k: float(v) for k, v in self.reference.items()},
            "params": dict(self.params),
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ConfidenceModel":
        if data.get("format") != MODEL_FORMAT:
            raise ConfidenceModelError(f"confidence model: format {data.get('format')!r}, expected {MODEL_FORMAT!r}")
        return cls(
            features=tuple(data["features"]),
            mean=np.asarray(data["mean"], dtype=np.float64),
            scale=np.asarray(data["scale"], dtype=np.float64),
            coef=np.asarray(data["coef"], dtype=np.float64),
            intercept=float(data["intercept"]),
            threshold=float(data["threshold"]),
            impute={k: float(v) for k, v in data.get("impute", {}).items()},
            reference={k: float(v) for k, v in data.get("reference", {}).items()},
            params=dict(data.get("params", {})),
            meta=dict(data.get("meta", {})),
        )

    @classmethod
    def load(cls, path: str | Path) -> "ConfidenceModel":
        """Read a model file; ``ConfidenceModelError`` when it cannot be read or is malformed."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfidenceModelError(f"confidence model {path} cannot be read ({exc.strerror or exc})") from exc
        try:
            return cls.from_dict(json.loads(text))
        except (KeyError, TypeError, ValueError, ConfidenceModelError) as exc:  # JSONDecodeError is a ValueError
            raise ConfidenceModelError(f"{path}: malformed confidence model ({exc})") from exc


def _sigmoid(x: float | np.ndarray) -> float | np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=np.float64)))


@lru_cache(maxsize=4)
def _load_cached(path: str, mtime_ns: int) -> ConfidenceModel:
    return ConfidenceModel.load(path)


def load_model(path: str | Path | None = None) -> ConfidenceModel:
    """The shipped model (or the one at ``path``), read once per file version.

    Raises ``ConfidenceModelError`` when the file is missing (for the shipped one: a broken install)
    or malformed.
    """
    path = Path(path) if path is not None else MODEL_PATH
    try:
        mtime = path.stat().st_mtime_ns
    except OSError as exc:
        fix = ("the installation is broken: reinstall bufferx (pip install --force-reinstall bufferx)"
               if path == MODEL_PATH else "give the path of an existing model file")
        raise ConfidenceModelError(f"confidence model {path} is missing ({exc.strerror or exc}); {fix}") from exc
    return _load_cached(str(path), mtime)


def judge(evidence: Evidence, failure_reason: str | None = None) -> tuple[bool, float, str | None]:
    """-> (success, confidence in [0, 1], failure_reason) by the shipped calibrated model.

    confidence = the model's probability that the pose is right; success = confidence >= its threshold
    and a valid solver result. ``failure_reason`` (no matches, no valid solver result), when given,
    overrides the model's verdict and its reason.
    """
    success, confidence, reason = load_model().judge(evidence)
    if failure_reason:
        return False, confidence, failure_reason
    return success, confidence, reason
