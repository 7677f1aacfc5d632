"""Success thresholds (RTE metres, RRE degrees): a pair succeeds when RTE < tau_t and RRE < tau_r.

The protocol of docs/ALGORITHM.md section 10, per family: RGB-D 0.3 m / 15 deg, ModelNet40 0.1 / 15 deg,
outdoor LiDAR 2 m / 5 deg, ETH 0.3 m / 2 deg. Scanned objects have no fixed value: 15 deg and 5 %
of the *target's* bounding-box diagonal (docs/ALGORITHM.md section 10), written in each row of
pairs.csv (``bufferx.synth.success_thresholds`` computes it the same way for simulated pairs).

The one rule for a pairs.csv row (``pair_thresholds``): its own ``success_rte`` /
``success_rre_deg`` when both are given, else the family its ``domain`` names, else None.
"""
from __future__ import annotations

from ..errors import InputFileError

def is_success(rte: float, rre: float, thresholds: tuple[float, float]) -> bool:
    """RTE < tau_t and RRE < tau_r (strict, as the protocol writes it)."""
    return bool(rte < thresholds[0] and rre < thresholds[1])


# (RTE metres, RRE degrees) per protocol family.
THRESHOLDS: dict[str, tuple[float, float]] = {
    "rgbd": (0.3, 15.0),
    "modelnet": (0.1, 15.0),
    "lidar": (2.0, 5.0),
    "eth": (0.3, 2.0),
}

# words of a domain name -> its family, tried in this order (substrings, case-insensitive)
_FAMILY_WORDS = (
    (("modelnet",), "modelnet"),
    (("eth",), "eth"),
    (("lidar", "kitti", "wod", "kaist", "mit", "oxford", "tiers"), "lidar"),
    (("rgbd", "3dmatch", "3dlomatch", "scannet"), "rgbd"),
)


def domain_thresholds(domain: str) -> tuple[float, float] | None:
    """Protocol thresholds guessed from a domain name; None when it names no known family."""
    d = domain.lower()
    for words, family in _FAMILY_WORDS:
        if any(word in d for word in words):
            return THRESHOLDS[family]
    return None


def explicit_thresholds(row: dict[str, str], where: str) -> tuple[float, float] | None:
    """A pairs.csv row's own (success_rte, success_rre_deg), or None when either cell is empty."""
    rte, rre = (row.get("success_rte") or "").strip(), (row.get("success_rre_deg") or "").strip()
    if not (rte and rre):
        return None
    try:
        return float(rte), float(rre)
    except ValueError:
        raise InputFileError(f"{where}: success thresholds {rte!r}, {rre!r} are not numbers") from None


def pair_thresholds(row: dict[str, str], where: str) -> tuple[float, float] | None:
    """The thresholds of a pairs.csv row: its own, else its domain's family, else None."""
    explicit = explicit_thresholds(row, where)
    if explicit is not None:
        return explicit
    return domain_thresholds(row.get("domain") or "")
