"""A calibrated ``success`` and ``confidence`` for one registration.

``ConfidenceModel`` judges the ``Evidence`` a registration gathered (``evidence.py``): a logistic
regression on a few transformed evidence features, fitted on simulated pairs (positive and
non-overlapping ones) by ``bufferx calibrate`` (``training/calibration.py``) and shipped as
``data/confidence.json``: ``confidence`` = the model's probability that the pose is right (within the
protocol's RTE / RRE thresholds), ``success`` = confidence >= the shipped threshold (chosen for >= 99 %
precision on the calibration pairs) and a valid solver result. One rule sits outside the model: when the
distinct rival pose fits the target significantly better than the returned pose (``Evidence.rival_fits_better``),
the confidence is capped at ``RIVAL_FITS_BETTER_CAP`` (0.5) and the pose is no success.
The coefficients are sign-constrained, so the confidence never decreases when an inlier count, a
ratio, the overlap or the agreement grows, nor when the consensus margin gets clearer. The shipped
file is part of the install: missing or malformed, it raises ``ConfidenceModelError``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import BufferXError
from .evidence import AGREEMENT_MAX_ROTATION_DEG, AGREEMENT_MAX_SHIFT_VOXELS, Evidence
from .result import EvidenceReport

__all__ = [
    "FEATURES",
    "MODEL_PATH",
    "ConfidenceModel",
    "ConfidenceModelError",
    "agreement_thresholds",
    "evidence_report",
    "evidence_to_dict",
    "judge",
    "load_model",
    "RIVAL_FITS_BETTER_CAP",
]

MODEL_PATH = Path(__file__).parent / "data" / "confidence.json"
MODEL_FORMAT = "bufferx-confidence-v1"
# log(offset + rotation): right poses move ~0.3-2 deg under the local refinement, wrong ones several;
# the offset keeps sub-0.1-deg moves (already converged) from dominating the feature
VERIFY_ROTATION_OFFSET_DEG = 0.25


# [ours] A distinct rival pose that overlaps the target significantly more than the returned one (both after
# the local verification, still distinct after it; evidence.RIVAL_ADVANTAGE_Z) leaves the returned pose at best
# a coin toss between the two, whatever the sparse evidence says. The linear model cannot express it: consensus, scale agreement and
# constraint outweighed the overlaps of a heterogeneous LiDAR pair (shared, source moved by motion 3) and
# flagged a pose 4.1 m off at 0.90 whose rival, 0.26 m off, overlapped 0.191 against its 0.085
RIVAL_FITS_BETTER_CAP = 0.5
RIVAL_Z_CLIP = 20.0  # the rival_advantage feature's range: beyond |z| = 20 the two fits differ beyond doubt


class ConfidenceModelError(BufferXError):
    """A confidence model file is missing or malformed (for the shipped one: a broken install)."""


# --------------------------------------------------------------------------- #
# Features: name -> (evidence -> value or None when unknown, failure message)
# --------------------------------------------------------------------------- #
def agreement_thresholds(params: dict[str, Any]) -> tuple[float, float]:
    """(rotation degrees, shift voxels) of the scale agreement in a model's ``params``, else the defaults."""
    return (float(params.get("max_rotation_deg", AGREEMENT_MAX_ROTATION_DEG)),
            float(params.get("max_shift_voxels", AGREEMENT_MAX_SHIFT_VOXELS)))


def _agreement(e: Evidence, params: dict[str, Any]) -> float | None:
    return e.scale_agreement(*agreement_thresholds(params))


def _agreement_message(e: Evidence, params: dict[str, Any]) -> str:
    a = _agreement(e, params)
    if a is None:
        return "one scale only: no cross-scale agreement to confirm the pose"
    k = int(round((a or 0.0) * e.num_scales))
    return f"the scales disagree: {k} of {e.num_scales} per-scale best hypotheses agree with the pose"


def _rival_support_message(e: Evidence, _: dict[str, Any]) -> str:
    return f"ambiguous: a different pose has {e.rival_support:.0%} of the winner's consensus support"


def _rival_overlap_message(e: Evidence, _: dict[str, Any]) -> str:
    return f"ambiguous: a different pose also overlaps {e.rival_overlap or 0.0:.2f} of the aligned clouds"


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
        _rival_support_message,
    ),
    "rival_overlap": (
        lambda e, _: e.rival_overlap,
        _rival_overlap_message,
    ),
    # [ours] the rival's support and overlap only while the verification leaves it a different pose: a rival the ICP
    # pulls onto the pose (rival_distinct False) is a second hypothesis for the same answer, no ambiguity, and
    # counts as no rival (0); unknown distinctness (verification off, older records) keeps the raw value. The shipped
    # model takes the support so and the overlap raw (docs/ALGORITHM.md section 13.1)
    "distinct_rival_support": (
        lambda e, _: 0.0 if e.rival_distinct is False else float(e.rival_support),
        _rival_support_message,
    ),
    "distinct_rival_overlap": (
        lambda e, _: 0.0 if e.rival_distinct is False else e.rival_overlap,
        _rival_overlap_message,
    ),
    # the paired z of the verified rival against the pose (verification.check_pose), clipped to
    # [-RIVAL_Z_CLIP, RIVAL_Z_CLIP / 2]; no distinct rival left after the verification counts as the clip's low end
    "rival_advantage": (
        lambda e, _: None if e.rival_distinct is None else (
            -RIVAL_Z_CLIP if not e.rival_distinct else min(max(float(e.rival_advantage or 0.0), -RIVAL_Z_CLIP),
                                                         RIVAL_Z_CLIP / 2)),
        lambda e, _: f"ambiguous: a different pose fits the target about as well (paired z {e.rival_advantage or 0.0:+.1f})",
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
        """-> (success, confidence, failure_reason); success needs a valid solver result too.

        When ``evidence.rival_fits_better`` (the verified distinct rival overlaps the target significantly more
        than the pose) the confidence is ``probability`` capped at ``RIVAL_FITS_BETTER_CAP`` and the pose is no success.
        """
        confidence = self.probability(evidence)
        if evidence.rival_fits_better:
            return False, min(confidence, RIVAL_FITS_BETTER_CAP), (
                f"ambiguous: a different pose fits better (it overlaps {evidence.rival_overlap or 0.0:.2f} of the "
                f"aligned clouds, this one {evidence.overlap or 0.0:.2f})")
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


def evidence_report(evidence: Evidence) -> EvidenceReport:
    """The evidence as the result reports it (``RegistrationResult.evidence``): its scale agreement at the shipped
    model's thresholds."""
    return EvidenceReport.of(evidence, *agreement_thresholds(load_model().params))


def evidence_to_dict(evidence: Evidence) -> dict[str, Any]:
    """``evidence_report(evidence).to_dict()``: the ``evidence`` object of ``RegistrationResult.to_dict``."""
    return evidence_report(evidence).to_dict()


def judge(evidence: Evidence, failure_reason: str | None = None) -> tuple[bool, float, str | None]:
    """-> (success, confidence in [0, 1], failure_reason) by the shipped calibrated model.

    confidence = the model's probability that the pose is right (capped when ``evidence.rival_fits_better``:
    ``ConfidenceModel.judge``); success = confidence >= its threshold and a valid solver result.
    ``failure_reason`` (no matches, no valid solver result), when given, overrides the model's verdict and
    its reason.
    """
    success, confidence, reason = load_model().judge(evidence)
    if failure_reason:
        return False, confidence, failure_reason
    return success, confidence, reason
