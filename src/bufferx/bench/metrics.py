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
"""
from __future__ import annotations

from collections import defaultdict
from typing import Any, Iterable

import numpy as np

from ..datasets.thresholds import is_success  # noqa: F401  (the one success rule, re-exported for the harness)
from ..geometry import invert_transform, transform_errors

__all__ = [
    "RMSE_RECALL_THRESHOLD",
    "is_success",
    "registration_errors",
    "rmse_error",
    "rmse_recall",
]

RMSE_RECALL_THRESHOLD = 0.2  # metres; compared as p <= 0.2 ** 2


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
