"""The solver contract: correspondences in, one rigid transform out."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import PointCloudError


@dataclass(frozen=True, eq=False)
class SolverOutput:
    """What a solver returns.

    T_target_source (4, 4) maps source points into the target frame (q ~ R p + t);
    inlier_mask (N,) bool refers to the correspondences given to ``solve``;
    ``valid`` is False when the solver could not produce a transform (then T is
    the identity); ``info`` holds solver-specific diagnostics (iterations, times).
    """

    T_target_source: np.ndarray
    inlier_mask: np.ndarray
    num_inliers: int
    valid: bool
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Solver(Protocol):
    """Estimates T_target_source from correspondences p (N, 3) -> q (N, 3)."""

    name: str

    def solve(self, p: np.ndarray, q: np.ndarray, rng: np.random.Generator) -> SolverOutput:
        ...


def invalid_output(num_correspondences: int, **info: Any) -> SolverOutput:
    """Identity, no inliers, valid=False."""
    return SolverOutput(np.eye(4), np.zeros(num_correspondences, dtype=bool), 0, False, dict(info))


def as_correspondences(p, q) -> tuple[np.ndarray, np.ndarray]:
    """Check and convert p, q to two (N, 3) float64 arrays of equal length."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or q.ndim != 2 or q.shape[1] != 3:
        raise PointCloudError(f"correspondences must be two (N, 3) arrays, got shapes {p.shape} and {q.shape}")
    if len(p) != len(q):
        raise PointCloudError(f"correspondences: p has {len(p)} points but q has {len(q)}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise PointCloudError("correspondences contain non-finite coordinates (NaN or inf)")
    return p, q
