"""Why a registration was judged unsuccessful, in plain words, with what to try.

``plain_reason(result)`` reads ``result.evidence`` (a ``result.EvidenceReport``, by attribute) and
``result.failure_reason`` (the model's own, technical message, left as it is) and returns one or
two sentences for a person: what the evidence says about the clouds and what to do next. Pure:
no I/O, no model. A finding counts when the failure reason names it (the calibrated model's
weakest evidence, in its order) or when its evidence value is plainly weak on its own.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Optional

__all__ = ["plain_reason", "inlier_summary", "units_problem"]

_VIEW = "look at the pair with --plot or --html"


@dataclass(frozen=True)
class _Finding:
    pattern: str  # how the technical failure reason names this evidence (a regex, case-insensitive)
    weak: Callable[[Any], bool]  # is the evidence value weak on its own?
    say: Callable[[Any, Any], str]  # (evidence, result) -> the plain sentence


def _number(evidence: Any, key: str) -> Optional[float]:
    """The evidence's number ``key`` (an attribute; None when missing, not a number or not finite)."""
    value = getattr(evidence, key, None)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _percent(value: Optional[float]) -> str:
    return "unknown" if value is None else f"{100 * value:.0f} %"


def _lower_than(key: str, limit: float) -> Callable[[Any], bool]:
    return lambda e: (_number(e, key) is not None and _number(e, key) < limit)


def _higher_than(key: str, limit: float) -> Callable[[Any], bool]:
    return lambda e: (_number(e, key) is not None and _number(e, key) > limit)


def _other_preset(result: Any) -> str:
    """The preset hint: lite stops after one scale, so a one-scale run may gain from the default preset."""
    return "try --preset default" if len(getattr(result, "scales_used", ()) or ()) <= 1 else "try another --seed"


def _no_matches(e: Any, result: Any) -> str:
    return ("no consistent point matches were found between the clouds: check that both files show the same "
            "place or object, at the same scale (both in metres, say)")


def _overlap(e: Any, result: Any) -> str:
    return (f"the overlap between the aligned clouds is small ({_percent(_number(e, 'overlap'))} of the source lies "
            f"on the target): check that they show the same place, or {_other_preset(result)}")


def _scales(e: Any, result: Any) -> str:
    n = int(_number(e, "num_scales") or 0)
    agreement = _number(e, "scale_agreement")
    if n < 2 or agreement is None:
        return ("only one scale ran, so no second opinion confirms the pose: try --preset default, "
                "which checks it at three scales")
    agree = int(round(agreement * n))
    return (f"the coarse-to-fine scales found different poses ({agree} of {n} agree with the answer), so it may be "
            f"wrong: {_VIEW}, or try another --seed")


def _flat(e: Any, result: Any) -> str:
    return ("the overlapping part is mostly one flat surface (a floor or a wall), which cannot fix the pose along "
            "it: use clouds with more structure in the overlap (corners, furniture, several walls)")


def _ambiguous(e: Any, result: Any) -> str:
    alternatives = getattr(result, "alternatives", ()) or ()
    if alternatives:  # the verification measured them: say how alike and how far apart
        return (f"{len(alternatives) + 1} poses fit alike ({alternatives[0].describe(_number(e, 'overlap'))}): the "
                f"shape looks symmetric or repetitive, so the data cannot tell them apart; crop to a distinctive part "
                f"or add context (result.alternatives lists the other)")
    support = _number(e, "rival_support")
    share = "" if support is None else f" (it has {_percent(support)} of the answer's support)"
    return (f"a quite different pose fits almost as well{share}: the scene may be symmetric or repetitive "
            f"(a box-shaped room, a corridor, a symmetric object); crop to a distinctive part or add context")


def _few_matches(e: Any, result: Any) -> str:
    consensus = _number(e, "num_consensus")
    count = "few" if consensus is None else f"only {int(consensus)}"
    return (f"{count} point matches support the pose: the clouds may overlap little or differ a lot in density "
            f"or noise; {_other_preset(result)}")


def _moved(e: Any, result: Any) -> str:
    degrees = _number(e, "verify_rotation_deg")
    amount = "" if degrees is None else f" by {degrees:.1f} degrees"
    return (f"the local check (a short ICP) had to turn the pose{amount}, so the global estimate was off: "
            f"{_VIEW} before trusting it")


def _no_gravity(e: Any, result: Any) -> str:
    return ("the clouds share no common up direction, so the pose was searched over all 3D rotations and needs "
            "stronger evidence: if both are scans with z up (LiDAR), check that z is up in both files")


# In the order a person should read them when the failure reason names none (most telling first).
_FINDINGS = (
    _Finding(r"no valid solution|no (mutual )?matches|no correspondences", lambda e: getattr(e, "valid", None) is False
             or _number(e, "num_correspondences") == 0, _no_matches),
    _Finding(r"ambiguous|different pose|fit alike", lambda e: _higher_than("rival_support", 0.85)(e)
             or _higher_than("rival_overlap", 0.8)(e), _ambiguous),
    _Finding(r"(low|small) overlap|overlap \d", _lower_than("overlap", 0.15), _overlap),
    _Finding(r"scales? disagree|per-scale|one scale", _lower_than("scale_agreement", 0.34), _scales),
    _Finding(r"constraint|one plane|pin the pose", _lower_than("constraint", 1e-5), _flat),
    _Finding(r"consensus inliers|solver inliers|inlier ratio|consensus ratio|only \d+ inliers|consensus margin",
             _lower_than("num_consensus", 12), _few_matches),
    _Finding(r"had to rotate|rotate the pose", _higher_than("verify_rotation_deg", 5.0), _moved),
    _Finding(r"\blrf\b|gravity axis", lambda e: False, _no_gravity),
)


def units_problem(result: Any) -> str:
    """The units warning of ``result.warnings`` in plain words, "" when none fired. A cloud in another unit
    taken as metres gets a voxel 100-1000x off, which spoils the verdict (and may spoil the pose) whatever
    else the evidence says, so ``plain_reason`` puts this first."""
    from ..inputs import UNIT_SCALES, units_warning

    warning = units_warning(getattr(result, "warnings", ()))
    if warning is None:
        return ""
    names = {"millimetres": "mm", "centimetres": "cm"}
    look = re.search(r"look like (\w+), not metres", warning)
    if look and look.group(1) in names:
        unit = names[look.group(1)]
        return (f"the clouds look like {look.group(1)}, not metres, but were registered as metres, so the voxel "
                f"and this verdict are {round(1 / UNIT_SCALES[unit])}x off (the pose itself may be right): run "
                f"again with --units {unit} (or --units auto)")
    given = re.match(r"with units='(\w+)'", warning)
    if given:
        return (f"with --units {given.group(1)} the clouds come out smaller than any real scan: check their unit "
                f"(--units auto finds it from the point spacing)")
    return ("the clouds do not look like metres (no real scan is that size or that sparse) and the voxel rule "
            "assumes metres: pass their unit with --units, scale them, or pin bootstrap.voxel_size")


def plain_reason(result: Any, limit: int = 2) -> str:
    """One or two plain sentences on why ``result`` is not trusted and what to try; "" when it succeeded.

    ``result``: a ``RegistrationResult`` (or anything with ``success``, ``confidence``,
    ``failure_reason``, ``evidence``, ``scales_used``; ``warnings`` when it has them). A units warning
    (``units_problem``) comes first.
    """
    if getattr(result, "success", False):
        return ""
    evidence = getattr(result, "evidence", None)  # an EvidenceReport, or None: every value then unknown
    reason = getattr(result, "failure_reason", None) or ""
    named = []  # findings the technical reason names, in its order
    for finding in _FINDINGS:
        match = re.search(finding.pattern, reason, re.IGNORECASE)
        if match:
            named.append((match.start(), finding))
    chosen = [finding for _, finding in sorted(named, key=lambda pair: pair[0])]
    if not chosen:  # a reason this module does not know: fall back on the evidence itself
        chosen = [finding for finding in _FINDINGS if finding.weak(evidence)]
    if getattr(result, "alternatives", ()):  # poses the verification found to fit alike explain the rest: first
        chosen = [_FINDINGS[1]] + [finding for finding in chosen if finding is not _FINDINGS[1]]
    if _FINDINGS[0] in chosen:  # no pose at all: the rest of the evidence says nothing more
        chosen = [_FINDINGS[0]]
    units = units_problem(result)  # first: it spoils the rest of the evidence
    sentences = [units] if units else []
    sentences += [finding.say(evidence, result) for finding in chosen[:limit - len(sentences)]]
    if not sentences:
        confidence = getattr(result, "confidence", None)
        level = "" if not isinstance(confidence, (int, float)) else f" (confidence {confidence:.2f})"
        sentences = [f"the evidence for this pose is weak overall{level}: {_VIEW}; check that the clouds show the "
                     f"same place, or {_other_preset(result)}"]
    text = "; also, ".join(sentences)
    return text[0].upper() + text[1:] + "."


def inlier_summary(result: Any) -> str:
    """The inlier count the judgement used, for a person: "consensus inliers 55 of 763 matches".

    ``success`` and ``confidence`` read the consensus inliers (``result.evidence.num_consensus``), not the
    solver's count; the solver's (``result.num_inliers``) is added, labelled, where it counts the same
    kind of thing (RANSAC's inliers among the matches), and left out for KISS, whose noise bound is
    tighter (0-14 inliers on right poses). A result without evidence (not made by the pipeline): the
    solver's count, as "321 inliers of 1284 matches".
    """
    matches = int(result.num_correspondences)
    evidence = getattr(result, "evidence", None)
    if evidence is None:
        return f"{int(result.num_inliers)} inliers of {matches} matches"
    text = f"consensus inliers {int(evidence.num_consensus)} of {matches} matches"
    if getattr(result, "solver", None) != "kiss":
        text += f" (solver inliers {int(result.num_inliers)})"
    return text
