"""Patch radii from density (docs/ALGORITHM.md section 1.2): the exact, memory-bounded pooled-distance quantile.

``estimate_radii`` finds, per neighbourhood share tau, the smallest radius whose balls around FPS
queries hold on average tau % of the points: the K-th smallest of the Q * N query-point distances,
bracketed by KD-tree pair counts and then read off one bounded pass over the pairs (never Q x N in
memory). A numerical search on its own, separate from the bootstrap's rules (``bootstrap.py``:
voxel size from the shape, radius cap, mode), which call it.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .errors import ConfigError, PointCloudError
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


# Pairs held in memory at once: a chunk of the pair search, and the collected shell.
_PAIR_BUDGET = 1 << 21
_GUESS_QUERIES = 64


def _pair_count(tree: cKDTree, queries: np.ndarray, radius: float) -> int:
    """Number of (query, point) pairs with distance <= radius (counting only, no lists)."""
    return int(np.sum(tree.query_ball_point(queries, radius, return_length=True)))


def _guess_radii(points: np.ndarray, queries: np.ndarray, shares: list[float]) -> list[float]:
    """Pooled-distance quantiles over an evenly spread subset of the queries: starting guesses."""
    subset = queries[:: max(1, len(queries) // _GUESS_QUERIES)][:_GUESS_QUERIES]
    rows = max(1, (_PAIR_BUDGET // 4) // len(points))
    dist = np.concatenate([cdist(subset[i : i + rows], points).ravel() for i in range(0, len(subset), rows)])
    ranks = [min(len(dist) - 1, max(0, math.ceil(share * len(dist)) - 1)) for share in shares]
    ordered = np.partition(dist, sorted(set(ranks)))
    return [float(ordered[rank]) for rank in ranks]


def _bracket(tree: cKDTree, queries: np.ndarray, target: int, guess: float, span: float) -> tuple[float, float] | None:
    """Radii lo < hi with C(lo) < target <= C(hi) and a shell C(hi) - C(lo) within the pair budget.

    C(r) = pairs with distance <= r. Returns None when C(0) >= target (the radius is 0).
    """
    c_lo = _pair_count(tree, queries, 0.0)
    if c_lo >= target:
        return None
    lo, hi, c_hi = 0.0, span, len(queries) * tree.n

    def probe(r: float) -> None:
        nonlocal lo, hi, c_lo, c_hi
        if lo < r < hi:
            c = _pair_count(tree, queries, r)
            if c >= target:
                hi, c_hi = r, c
            else:
                lo, c_lo = r, c

    # widen around the guess until it brackets the target (cheap: counts near the answer)
    for factor in (1.05, 1.3, 2.0, 4.0):
        if guess <= 0.0:
            break
        probe(guess / factor)
        probe(guess * factor)
        if lo >= guess / factor and hi <= guess * factor:
            break
    # narrow by bisection until the shell fits the budget (or the interval is at float resolution)
    while c_hi - c_lo > _PAIR_BUDGET and hi - lo > 1e-12 * hi:
        probe(0.5 * (lo + hi))
    return lo, hi


def _kth_pooled_distances(
    tree: cKDTree, queries: np.ndarray, brackets: list[tuple[float, float]], targets: list[int]
) -> list[float]:
    """Exact target-th smallest pooled query-point distance for each bracket, in one pair pass.

    Every pair with distance <= max(hi) is visited once, queries in chunks of about
    _PAIR_BUDGET pairs; per bracket, pairs <= lo are only counted and pairs in (lo, hi]
    are kept, so memory stays bounded. The counts come from the same distances as the
    kept values, so the rank is consistent even at float ties.
    """
    max_hi = max(hi for _, hi in brackets)
    spread = queries[:: max(1, len(queries) // _GUESS_QUERIES)]
    per_query = max(1.0, _pair_count(tree, spread, max_hi) / len(spread))
    chunk = max(1, int(_PAIR_BUDGET // per_query))
    below = [0] * len(brackets)
    shells: list[list[np.ndarray]] = [[] for _ in brackets]
    for start in range(0, len(queries), chunk):
        pairs = cKDTree(queries[start : start + chunk]).sparse_distance_matrix(tree, max_hi, output_type="ndarray")
        dist = pairs["v"]  # includes the zero distance of each query to itself
        for b, (lo, hi) in enumerate(brackets):
            below[b] += int(np.count_nonzero(dist <= lo))
            shells[b].append(dist[(dist > lo) & (dist <= hi)])
    radii = []
    for b, target in enumerate(targets):
        shell = np.concatenate(shells[b])
        rank = target - below[b]  # 1-based rank inside the shell
        if not 1 <= rank <= len(shell):  # pragma: no cover - only if the tree's counts disagreed with its distances
            raise PointCloudError("radius estimate: inconsistent pair counts (duplicate points at a bracket border?)")
        radii.append(float(np.partition(shell, rank - 1)[rank - 1]))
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
    Memory: KD-tree counts plus at most ~2M pair distances at a time, never Q x N.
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
    tree = cKDTree(points)
    span = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0))) * (1 + 1e-9) + 1e-300
    # the integer pair count needed, in exact arithmetic on the decimal share (5 % of N * Q
    # must not become one pair more because 0.05 is not a binary fraction)
    floor = (1 + max(0, min_neighbours)) * q
    targets = [
        min(n * q, max(floor, math.ceil(Fraction(repr(float(tau))) * n * q / 100))) for tau in shares_percent
    ]
    radii: list[float | None] = [None] * len(targets)
    brackets, open_targets, open_slots = [], [], []
    guesses = _guess_radii(points, queries, [target / (n * q) for target in targets])
    for slot, (target, guess) in enumerate(zip(targets, guesses)):
        bracket = _bracket(tree, queries, target, guess, span)
        if bracket is None:
            radii[slot] = 0.0
        else:
            brackets.append(bracket)
            open_targets.append(target)
            open_slots.append(slot)
    if brackets:
        for slot, radius in zip(open_slots, _kth_pooled_distances(tree, queries, brackets, open_targets)):
            radii[slot] = radius
    return tuple(float(r) for r in radii)
