"""RANSAC on correspondences (docs/ALGORITHM.md section 7.1), vectorised over batches of samples.

Same recipe as Open3D's ``registration_ransac_based_on_correspondence`` with
``CorrespondenceCheckerBasedOnEdgeLength`` and ``...BasedOnDistance``:
three distinct correspondences per sample; reject the sample unless every pair
of sampled edges agrees in length up to ``edge_ratio``; Kabsch; reject unless
the three sampled points land within ``distance``; score by inlier count
(residual < distance), ties broken by lower inlier RMSE; stop adaptively once
``log(1 - confidence) / log(1 - w^3)`` samples were drawn (w = best inlier
ratio); finally refit by least squares on the winner's inliers.

Samples are drawn and evaluated a batch at a time, but the winner and the
stopping point are exactly those of the one-sample-at-a-time loop over the
same sequence of samples.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import batched_kabsch, kabsch, make_transform
from .base import SolverOutput, as_correspondences, invalid_output

_PAIRS = ((0, 1), (1, 2), (0, 2))
_RESIDUAL_ELEMENTS = 2_000_000  # bound on samples x correspondences evaluated at once


@dataclass(frozen=True)
class RansacSolver:
    """3-point RANSAC; ``distance`` is the inlier distance in cloud units."""

    distance: float
    max_iterations: int = 50_000
    confidence: float = 0.999
    edge_ratio: float = 0.9
    batch_size: int = 1000
    name: str = "ransac"

    def __post_init__(self) -> None:
        if not (self.distance > 0 and math.isfinite(self.distance)):
            raise ConfigError(f"RANSAC inlier distance must be a positive finite number, got {self.distance!r}")
        if self.max_iterations < 1:
            raise ConfigError(f"solver.ransac_iterations must be at least 1, got {self.max_iterations!r}")
        if not 0.0 < self.confidence < 1.0:
            raise ConfigError(f"solver.ransac_confidence must lie strictly between 0 and 1, got {self.confidence!r}")
        if not 0.0 <= self.edge_ratio <= 1.0:
            raise ConfigError(f"solver.ransac_edge_ratio must lie in [0, 1], got {self.edge_ratio!r}")
        if self.batch_size < 1:
            raise ConfigError(f"RANSAC batch_size must be at least 1, got {self.batch_size!r}")

    def solve(self, p: np.ndarray, q: np.ndarray, rng: np.random.Generator) -> SolverOutput:
        """p, q (N, 3) correspondences with q ~ R p + t -> SolverOutput."""
        start_time = time.perf_counter()
        p, q = as_correspondences(p, q)
        n = len(p)
        if n < 3:
            return invalid_output(n, iterations=0, reason=f"{n} correspondences, RANSAC needs at least 3")

        best = _Best()
        required = self.max_iterations  # adaptive stopping point, shrinks as the best improves
        drawn = 0
        checked = 0  # samples that passed the edge-length check
        while drawn < required:
            size = min(self.batch_size, required - drawn)
            idx = _distinct_triples(rng, n, size)
            count, sse, R, t, passed = self._evaluate(p, q, idx)
            checked += passed
            # replay the batch in order: the sequential loop only looks at sample g while g < required
            position = 0
            while True:
                limit = min(size, required - drawn)
                j = best.first_improvement(count, sse, position, limit)
                if j < 0:
                    break
                best.take(count[j], sse[j], R[j], t[j], drawn + j)
                required = min(required, self._required_samples(best.count / n))
                position = j + 1
            # a winner may lower the stopping point below itself: it was still drawn
            drawn += max(position, min(size, required - drawn))

        if best.count < 3:
            return invalid_output(
                n, iterations=drawn, samples_checked=checked, time_s=time.perf_counter() - start_time,
                reason="no sample passed the edge-length and distance checks",
            )
        T = make_transform(best.R, best.t)
        mask = self._inliers(T, p, q)
        # least-squares refit on the winner's inliers; kept unless it loses inliers
        T_refit = kabsch(p[mask], q[mask])
        mask_refit = self._inliers(T_refit, p, q)
        refit_kept = bool(mask_refit.sum() >= mask.sum())
        if refit_kept:
            T, mask = T_refit, mask_refit
        return SolverOutput(
            T_target_source=T,
            inlier_mask=mask,
            num_inliers=int(mask.sum()),
            valid=True,
            info={
                "iterations": drawn,
                "samples_checked": checked,
                "best_sample": best.index,
                "sample_inliers": int(best.count),
                "refit_kept": refit_kept,
                "time_s": time.perf_counter() - start_time,
            },
        )

    # ---- pieces ------------------------------------------------------------
    def _required_samples(self, inlier_ratio: float) -> int:
        """Samples needed to draw one all-inlier triple with the given confidence."""
        w3 = inlier_ratio**3
        if w3 >= 1.0:
            return 0
        if w3 <= 0.0:
            return self.max_iterations
        k = math.log(1.0 - self.confidence) / math.log1p(-w3)
        return int(min(self.max_iterations, math.ceil(k)))

    def _inliers(self, T: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        residual = p @ T[:3, :3].T + T[:3, 3] - q
        return np.einsum("ij,ij->i", residual, residual) < self.distance**2

    def _evaluate(self, p: np.ndarray, q: np.ndarray, idx: np.ndarray):
        """Score a batch of samples idx (B, 3).

        Returns count (B,) int64 (-1 for rejected samples), sse (B,) of the inlier
        squared residuals, R (B, 3, 3), t (B, 3), and how many passed the edge check.
        """
        B = len(idx)
        count = np.full(B, -1, dtype=np.int64)
        sse = np.full(B, np.inf)
        R_all = np.zeros((B, 3, 3))
        t_all = np.zeros((B, 3))
        ps, qs = p[idx], q[idx]  # (B, 3, 3): sample, point, xyz
        ok = np.ones(B, dtype=bool)
        r = self.edge_ratio
        for a, b in _PAIRS:
            dp = np.linalg.norm(ps[:, a] - ps[:, b], axis=1)
            dq = np.linalg.norm(qs[:, a] - qs[:, b], axis=1)
            ok &= (dp >= r * dq) & (dq >= r * dp)
        passed = int(ok.sum())
        if passed == 0:
            return count, sse, R_all, t_all, 0
        keep = np.flatnonzero(ok)
        R, t = batched_kabsch(ps[keep], qs[keep])
        # distance check on the three sampled points
        sample_residual = np.einsum("bij,bkj->bki", R, ps[keep]) + t[:, None, :] - qs[keep]
        close = np.all(np.einsum("bki,bki->bk", sample_residual, sample_residual) <= self.distance**2, axis=1)
        keep, R, t = keep[close], R[close], t[close]
        R_all[keep], t_all[keep] = R, t
        limit = self.distance**2
        step = max(1, _RESIDUAL_ELEMENTS // len(p))
        pT, qT = p.T, q.T
        for s in range(0, len(keep), step):
            block = slice(s, s + step)
            residual = R[block] @ pT + (t[block, :, None] - qT[None])  # (c, 3, N)
            sq = np.einsum("cin,cin->cn", residual, residual)
            inlier = sq < limit
            count[keep[block]] = inlier.sum(axis=1)
            sse[keep[block]] = np.where(inlier, sq, 0.0).sum(axis=1)
        return count, sse, R_all, t_all, passed


class _Best:
    """Running best sample: most inliers, ties broken by lower inlier RMSE."""

    def __init__(self) -> None:
        self.count = 0
        self.rmse = np.inf
        self.R = np.eye(3)
        self.t = np.zeros(3)
        self.index = -1

    def first_improvement(self, count: np.ndarray, sse: np.ndarray, start: int, stop: int) -> int:
        """Index of the first sample in [start, stop) that beats the best, or -1."""
        if stop <= start:
            return -1
        c = count[start:stop]
        with np.errstate(divide="ignore", invalid="ignore"):
            rmse = np.sqrt(sse[start:stop] / np.maximum(c, 1))
        better = (c > self.count) | ((c == self.count) & (c > 0) & (rmse < self.rmse))
        hits = np.flatnonzero(better)
        return int(start + hits[0]) if len(hits) else -1

    def take(self, count: int, sse: float, R: np.ndarray, t: np.ndarray, index: int) -> None:
        self.count = int(count)
        self.rmse = float(np.sqrt(sse / max(count, 1)))
        self.R, self.t, self.index = R.copy(), t.copy(), int(index)


def _distinct_triples(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """(size, 3) int64 triples of distinct indices in [0, n), uniformly drawn."""
    a = rng.integers(0, n, size)
    b = rng.integers(0, n - 1, size)
    b += b >= a
    c = rng.integers(0, n - 2, size)
    low, high = np.minimum(a, b), np.maximum(a, b)
    c += c >= low
    c += c >= high
    return np.stack([a, b, c], axis=1)
