"""Evaluation metrics of the benchmark (docs/ALGORITHM.md section 10).

- RTE = |t_est - t_gt|, RRE = arccos((tr(R_est^T R_gt) - 1) / 2) in degrees;
  success when RTE < tau_t and RRE < tau_r.
- The official 3DMatch RMSE recall (Redwood / 3DMatch evaluation, as the
  3DMatch toolbox, Predator's ``benchmark.py`` and GeoTransformer compute it):
  for the relative transform D = inv(T_gt) @ T_est, e = [t_D; q_D[1:4]] with q_D
  the unit quaternion (w, x, y, z; w >= 0) of R_D, and p = e^T Sigma e / Sigma_00
  with Sigma the gt.info information matrix; a pair is recalled when p <= 0.2^2.
  Only pairs with j - i > 1 count (consecutive fragments are excluded); recall
  is computed per scene and averaged over scenes.
- Right up to symmetry (``fits_alike``, docs/ALGORITHM.md section 10.1): the estimate puts the source on the
  target at least as closely as the ground truth does, so the data cannot prefer the truth (a symmetric
  object turned about its axis). Reported beside the strict success, never merged into it.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np
from scipy.spatial import cKDTree

from ..datasets.thresholds import is_success  # noqa: F401  (the one success rule, re-exported for the harness)
from ..geometry import invert_transform, transform_errors

__all__ = [
    "FIT_MAX_POINTS",
    "FIT_OVERLAP_SPACINGS",
    "FIT_SHARE",
    "FIT_TOLERANCE_SPACINGS",
    "FitComparison",
    "RMSE_RECALL_THRESHOLD",
    "fits_alike",
    "is_success",
    "registration_errors",
    "rmse_error",
    "rmse_recall",
]

RMSE_RECALL_THRESHOLD = 0.2  # metres; compared as p <= 0.2 ** 2
FIT_MAX_POINTS = 3000  # evenly strided source points (and target points for the spacing) the fit is measured on
FIT_OVERLAP_SPACINGS = 3.0  # a source point lands on the target within this many target point spacings
FIT_TOLERANCE_SPACINGS = 0.5  # the estimate's fit distance may exceed the truth's by this many spacings
FIT_SHARE = 0.9  # the fit distance is read at this share of the points the truth lands on the target


@dataclass(frozen=True)
class FitComparison:
    """How closely an estimate and the ground truth put the source on the target (``fits_alike``).

    spacing: the target's median nearest-neighbour spacing s (cloud units); truth_overlap: share f of the source
    points within ``FIT_OVERLAP_SPACINGS`` s of the target under the truth; quantile: q = ``FIT_SHARE`` f, the
    rank the fit distances are read at; estimate_distance / truth_distance: the q-quantile of the source points'
    distances to the target under each pose; alike: estimate_distance <= truth_distance + ``FIT_TOLERANCE_SPACINGS`` s.
    """

    spacing: float
    truth_overlap: float
    quantile: float
    estimate_distance: float
    truth_distance: float
    alike: bool


def _strided(points: np.ndarray, count: int) -> np.ndarray:
    return points if len(points) <= count else points[np.linspace(0, len(points) - 1, count).astype(np.int64)]


def fits_alike(source: np.ndarray, target: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> FitComparison | None:
    """Does the estimate (4, 4) fit the source (N, 3) to the target (M, 3) at least as well as the truth (4, 4)?

    On up to ``FIT_MAX_POINTS`` evenly strided source points: the q-quantile of their distances to the nearest
    target point under each pose, q = 0.9 f with f the share the truth puts within 3 target spacings: the
    estimate must land as many points as the truth does (all but a tenth, for noise), as closely, so points that
    overlap nothing under the truth do not decide and a pose that lays half the source on a smooth stretch of the
    target does not pass (a median would let it). None when the truth lands no point.
    """
    source = _strided(np.asarray(source, dtype=np.float64)[:, :3], FIT_MAX_POINTS)
    target = np.asarray(target, dtype=np.float64)[:, :3]
    if len(source) == 0 or len(target) < 2:
        return None
    tree = cKDTree(target)
    spacing = float(np.median(tree.query(_strided(target, FIT_MAX_POINTS), k=2)[0][:, 1]))

    def distances(T: np.ndarray) -> np.ndarray:
        T = np.asarray(T, dtype=np.float64)
        return tree.query(source @ T[:3, :3].T + T[:3, 3], k=1)[0]

    truth, estimate = distances(T_gt), distances(T_est)
    overlap = float(np.mean(truth <= FIT_OVERLAP_SPACINGS * spacing))
    if overlap == 0.0:
        return None
    quantile = FIT_SHARE * overlap
    truth_distance, estimate_distance = (float(np.quantile(d, quantile)) for d in (truth, estimate))
    return FitComparison(spacing, overlap, quantile, estimate_distance, truth_distance,
                         estimate_distance <= truth_distance + FIT_TOLERANCE_SPACINGS * spacing)


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RTE in cloud units, RRE in degrees) of an estimate (4, 4) against the ground truth (4, 4)."""
    return transform_errors(np.asarray(T_est, dtype=np.float64), np.asarray(T_gt, dtype=np.float64))


def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a (3, 3) rotation, as nibabel's ``mat2quat`` returns it."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if q[0] < 0 else q


def rmse_error(T_est: np.ndarray, T_gt: np.ndarray, info: np.ndarray) -> float:
    """The 3DMatch transformation error p = e^T Sigma e / Sigma_00 (an approximate squared RMSE).

    T_est, T_gt: (4, 4) T_target_source; info: (6, 6) information matrix from gt.info.
    """
    D = invert_transform(np.asarray(T_gt, dtype=np.float64)) @ np.asarray(T_est, dtype=np.float64)
    e = np.concatenate([D[:3, 3], _quaternion_wxyz(D[:3, :3])[1:]])
    info = np.asarray(info, dtype=np.float64)
    return float(e @ info @ e / info[0, 0])


def rmse_recall(records: Iterable[dict[str, Any]], threshold: float = RMSE_RECALL_THRESHOLD) -> dict[str, Any] | None:
    """Official 3DMatch registration recall from per-pair records.

    Each record: ``scene``, ``i``, ``j`` and ``rmse_p`` (the ``rmse_error`` value, or
    None when the method gave no estimate or crashed, which counts as a miss).
    Pairs with j - i <= 1 are left out; recall per scene, then the mean over
    scenes. Returns {"recall", "per_scene": {scene: recall}, "pairs"} or None when
    no record qualifies.
    """
    hits: dict[str, list[bool]] = defaultdict(list)
    for rec in records:
        if rec.get("scene") is None or rec.get("i") is None or rec.get("j") is None:
            continue
        if int(rec["j"]) - int(rec["i"]) <= 1:
            continue
        p = rec.get("rmse_p")
        hits[str(rec["scene"])].append(p is not None and float(p) <= threshold ** 2)
    if not hits:
        return None
    per_scene = {scene: float(np.mean(v)) for scene, v in sorted(hits.items())}
    return {"recall": float(np.mean(list(per_scene.values()))), "per_scene": per_scene,
            "pairs": int(sum(len(v) for v in hits.values()))}
