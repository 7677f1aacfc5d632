"""Optional least-squares re-fit of a solver pose: iteratively re-weighted Kabsch (docs/ALGORITHM.md section 7.4; `solver.refit`)."""
from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError
from ..geometry import kabsch
from .base import as_correspondences

_CONVERGED = 1e-12  # change of T (rotation entries; translation relative to tau) that counts as no change


def kabsch_refit(
    T: np.ndarray,
    p: np.ndarray,
    q: np.ndarray,
    tau: float,
    iterations: int = 20,
    inliers_only: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Refine T_target_source (4, 4) on all matches p, q (N, 3) with Cauchy weights.

    Each iteration: d_m = |R p_m + t - q_m|, w_m = 1 / (1 + (d_m / tau)^2), then
    T = weighted Kabsch. Stops after ``iterations`` or when T no longer changes.
    ``inliers_only`` zeroes the weights of matches with d >= tau (the reference
    post-refinement does this); by default every match keeps its Cauchy weight.
    Returns (T (4, 4), weights (N,) at the returned T). With no usable weight
    (no matches, or none within tau when ``inliers_only``) T comes back unchanged.
    """
    if not (tau > 0 and math.isfinite(tau)):
        raise ConfigError(f"re-fit scale tau must be a positive finite number, got {tau!r}")
    if iterations < 0:
        raise ConfigError(f"solver.refit_iterations must be >= 0, got {iterations!r}")
    p, q = as_correspondences(p, q)
    T = np.array(T, dtype=np.float64).reshape(4, 4)
    weights = _weights(T, p, q, tau, inliers_only)
    for _ in range(iterations):
        if np.count_nonzero(weights) < 3:
            break
        T_next = kabsch(p, q, weights)
        change = max(np.abs(T_next[:3, :3] - T[:3, :3]).max(), np.abs(T_next[:3, 3] - T[:3, 3]).max() / tau)
        T = T_next
        weights = _weights(T, p, q, tau, inliers_only)
        if change < _CONVERGED:
            break
    return T, weights


def _weights(T: np.ndarray, p: np.ndarray, q: np.ndarray, tau: float, inliers_only: bool) -> np.ndarray:
    """Cauchy weights (N,) of the residuals under T."""
    d = np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1)
    w = 1.0 / (1.0 + (d / tau) ** 2)
    if inliers_only:
        w[d >= tau] = 0.0
    return w
