"""Patch radii from density (docs/ALGORITHM.md section 1.2): the exact, memory-bounded pooled-distance quantile.

``estimate_radii`` finds, per neighbourhood share tau, the smallest radius whose balls around FPS
queries hold on average tau % of the points: the K-th smallest of the Q * N query-point distances,
read off a histogram of the distances and the few values in the bins where the targets fall (two
compiled passes over a hash grid, ``kernels.pooled_distance_pass``; never Q x N in memory). A
numerical search on its own, separate from the bootstrap's rules (``bootstrap/``: voxel size from the
shape, radius cap, mode), which call it.

Why compiled loops and not SciPy's KD-tree: the same exact quantile from ``cKDTree`` pair counts
(bracketing, about ten counts) and one ``sparse_distance_matrix`` pass took 0.19 s of the 0.25 s
bootstrap on the 3DMatch 4 -> 0 pair; the histogram passes give the same radii bit for bit.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numba
import numpy as np
from scipy.spatial.distance import cdist

from .errors import ConfigError, PointCloudError
from .kernels import hash_grid, pooled_distance_pass
from .sampling import farthest_point_sampling

__all__ = ["check_cloud", "estimate_radii"]


def check_cloud(points: np.ndarray, name: str) -> np.ndarray:
    """points as an (N, 3) float64 array of finite coordinates, N >= 3 (the bootstrap's input check)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{name}: expected an (N, 3) array, got shape {points.shape}")
    if len(points) < 3:
        raise PointCloudError(f"{name}: needs at least 3 points for the shape analysis, got {len(points)}")
    if not np.all(np.isfinite(points)):
        raise PointCloudError(f"{name}: contains NaN or infinite coordinates")
    return points


_GUESS_QUERIES = 64
_GUESS_BUDGET = 1 << 19  # distances of the guess at once
_BINS = 1 << 14  # histogram bins of the squared distances up to the search radius


def _guess_radii(points: np.ndarray, queries: np.ndarray, shares: list[float]) -> list[float]:
    """Pooled-distance quantiles over an evenly spread subset of the queries: starting guesses."""
    subset = queries[:: max(1, len(queries) // _GUESS_QUERIES)][:_GUESS_QUERIES]
    rows = max(1, _GUESS_BUDGET // len(points))
    dist = np.concatenate([cdist(subset[i : i + rows], points).ravel() for i in range(0, len(subset), rows)])
    ranks = [min(len(dist) - 1, max(0, math.ceil(share * len(dist)) - 1)) for share in shares]
    ordered = np.partition(dist, sorted(set(ranks)))
    return [float(ordered[rank]) for rank in ranks]


def _kth_pooled_distances(points: np.ndarray, queries: np.ndarray, targets: list[int], guess: float,
                          span: float) -> list[float]:
    """The exact target-th smallest of the Q x N pooled query-point distances, for each target.

    Squared distances up to a search radius (the guess with a margin, doubled until it holds the
    largest target; at most ``span``, which holds them all) are counted in a histogram, one compiled
    pass over a hash grid; a second pass keeps only the values in the bins where the targets fall, and
    each target is read off its bin by a partial sort. Memory: the histogram and those bins, never
    Q x N. The distance is sqrt(dx^2 + dy^2 + dz^2) summed in that order, as SciPy's KD-tree does.
    """
    num_chunks = 4 * max(1, numba.get_num_threads())
    radius = min(span, 1.25 * guess) if guess > 0.0 else span
    while True:
        grid = hash_grid(points, radius)
        max_sq = radius * radius
        hist = np.zeros((num_chunks, _BINS), dtype=np.int64)
        pooled_distance_pass(points, grid.order, grid.keys, grid.starts, grid.low, grid.dims, grid.cell_size, queries,
                             max_sq, hist, np.zeros(0, dtype=np.int64), np.zeros((1, 0), dtype=np.int64),
                             np.zeros(0), False)
        if hist.sum() >= max(targets) or radius >= span:
            break
        radius = min(span, 2.0 * radius)
    cumulative = np.cumsum(hist.sum(axis=0))
    bins = [int(np.searchsorted(cumulative, target)) for target in targets]  # first bin reaching the target
    wanted = sorted(set(bins))
    slot_of_bin = np.full(_BINS, -1, dtype=np.int64)
    slot_of_bin[wanted] = np.arange(len(wanted))
    per_chunk = hist[:, wanted]  # (chunks, W)
    slot_start = np.concatenate([[0], np.cumsum(per_chunk.sum(axis=0))])
    start_of = (slot_start[:-1][None, :] + np.cumsum(per_chunk, axis=0) - per_chunk).astype(np.int64)
    values = np.empty(int(slot_start[-1]), dtype=np.float64)
    pooled_distance_pass(points, grid.order, grid.keys, grid.starts, grid.low, grid.dims, grid.cell_size, queries,
                         max_sq, hist, slot_of_bin, start_of, values, True)
    radii = []
    for target, b in zip(targets, bins):
        w = int(slot_of_bin[b])
        in_bin = values[slot_start[w] : slot_start[w + 1]]
        rank = target - (int(cumulative[b - 1]) if b > 0 else 0)  # 1-based rank inside the bin
        if not 1 <= rank <= len(in_bin):  # pragma: no cover - the two passes bin alike by construction
            raise PointCloudError("radius estimate: the two distance passes disagree")
        radii.append(math.sqrt(float(np.partition(in_bin, rank - 1)[rank - 1])))
    return radii


def estimate_radii(
    points_down: np.ndarray,
    shares_percent: tuple[float, ...],
    num_queries: int,
    rng: np.random.Generator,
    min_neighbours: int = 0,
    count_sample: int | None = None,
) -> tuple[float, ...]:
    """Patch radius per neighbourhood share tau (docs/ALGORITHM.md section 1.2), exact, one per share.

    points_down (N, 3); queries = FPS of min(num_queries, N) of its points. r(tau) is the
    smallest r at which a closed ball (distance <= r, the query itself included) holds
    on average at least tau % of the N points, i.e. the K-th smallest of the Q * N
    pooled query-point distances with K = ceil(tau / 100 * N * Q). Not rounded (the
    reference bisects to +/- 0.01 points and rounds to 0.01) and not capped (``run_bootstrap``
    applies ``radius_cap``).
    ``min_neighbours`` > 0 raises K to at least (1 + min_neighbours) * Q, so tiny clouds
    (tau % of N below one point) still get a ball that holds neighbours.
    Memory: a histogram and the distances in the target bins, never Q x N.
    ``count_sample``: count the pairs against a uniform random subsample of this many points
    instead of all N (the shares are fractions, so the radii agree in expectation; measured on the
    shared pairs within ~1 %). The queries stay an FPS of all the points: an FPS of the subsample
    would not (FPS favours sparse regions, and a subsample makes more of them; measured 15 % off).
    """
    points = check_cloud(points_down, "estimate_radii points")
    for tau in shares_percent:
        if not (0.0 < tau <= 100.0):
            raise ConfigError(f"bootstrap.scale_shares_percent: each share must be in (0, 100], got {tau!r}")
    if num_queries < 1:
        raise ConfigError(f"bootstrap.radius_queries must be >= 1, got {num_queries!r}")
    queries = points[farthest_point_sampling(points, num_queries, rng)]
    if count_sample is not None and len(points) > count_sample:
        points = points[np.sort(rng.choice(len(points), size=count_sample, replace=False))]
    n, q = len(points), len(queries)
    # every pair lies within the diagonal of the queries' and points' joint bounding box
    both = np.concatenate([points, queries])
    span = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0))) * (1 + 1e-9) + 1e-300
    # the integer pair count needed, in exact arithmetic on the decimal share (5 % of N * Q
    # must not become one pair more because 0.05 is not a binary fraction)
    floor = (1 + max(0, min_neighbours)) * q
    targets = [
        min(n * q, max(floor, math.ceil(Fraction(repr(float(tau))) * n * q / 100))) for tau in shares_percent
    ]
    guesses = _guess_radii(points, queries, [target / (n * q) for target in targets])
    return tuple(float(r) for r in _kth_pooled_distances(points, queries, targets, max(guesses), span))
