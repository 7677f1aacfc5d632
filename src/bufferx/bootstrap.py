"""Geometric bootstrapping (ALGORITHM 1): voxel size from sphericity, patch radii from
density, and the choice between the PCA local frame and gravity alignment.

Everything here is estimated from the two clouds alone, in their own units; values
pinned in ``BootstrapConfig`` are used as given (and reported as pinned).

The rules assume metres: v = coef * sqrt(extent) has the unit m^1/2 in its coefficients, and
``voxel_floor`` (1 mm) and the 'absolute' ``radius_cap`` (5.0) are lengths in metres. The input stage
(inputs.prepare_pair, ``input.units``) checks the units and scales other units to metres first.

Warnings are for what the user can fix; what the rules decided on their own (a radius capped, a
share of a tiny cloud rounded up) goes to ``BootstrapEstimate.notes``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .config import SCALE_NAMES, BootstrapConfig
from .errors import ConfigError, PointCloudError
from .geometry import pca
from .sampling import farthest_point_sampling, voxel_downsample

Mode = Literal["lrf", "gravity"]
Role = Literal["source", "target"]

# --------------------------------------------------------------------------- #
# Shape of one cloud
# --------------------------------------------------------------------------- #
@dataclass(frozen=True, eq=False)
class CloudShape:
    """PCA shape of one cloud (ALGORITHM 1.1 steps 2-3).

    eigenvalues (3,) descending l1 >= l2 >= l3 of the sample's covariance; v3 (3,) the
    unit axis of l3; extent_v3 = max - min of ALL points projected on v3;
    bounding_box_diagonal of all points (for the voxel cap).
    """

    num_points: int
    eigenvalues: np.ndarray
    v3: np.ndarray
    sphericity: float  # l3 / l1
    extent_v3: float
    abs_cos_v3_z: float  # |v3 . e_z|: 1 when the smallest axis is vertical
    bounding_box_diagonal: float

    def is_disc_like(self, threshold: float) -> bool:
        """Sphericity below ``threshold`` (LiDAR-like scans)."""
        return self.sphericity < threshold

    def is_level(self, min_abs_cos: float) -> bool:
        """Smallest principal axis within arccos(min_abs_cos) of global z."""
        return self.abs_cos_v3_z > min_abs_cos


def _check_cloud(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{name}: expected an (N, 3) array, got shape {points.shape}")
    if len(points) < 3:
        raise PointCloudError(f"{name}: needs at least 3 points for the shape analysis, got {len(points)}")
    if not np.all(np.isfinite(points)):
        raise PointCloudError(f"{name}: contains NaN or infinite coordinates")
    return points


def analyse_shape(points: np.ndarray, sample_ratio: float, rng: np.random.Generator, name: str = "cloud") -> CloudShape:
    """PCA on a seeded random ceil(ratio * N) sample (at least 3 points), extent on all points.

    points (N, 3), N >= 3 -> CloudShape.
    """
    points = _check_cloud(points, name)
    if not (0.0 < sample_ratio <= 1.0):
        raise ConfigError(f"bootstrap.sample_ratio must be in (0, 1], got {sample_ratio!r}")
    n = len(points)
    sample_size = min(n, max(3, math.ceil(sample_ratio * n)))
    sample = points if sample_size == n else points[rng.choice(n, size=sample_size, replace=False)]
    eigenvalues, eigenvectors = pca(sample)
    if not eigenvalues[0] > 0.0:
        raise PointCloudError(f"{name}: degenerate cloud, all sampled points coincide")
    v3 = eigenvectors[:, 2].copy()
    projection = points @ v3
    bbox = points.max(axis=0) - points.min(axis=0)
    eigenvalues = np.maximum(eigenvalues, 0.0)  # eigh can return -1e-19 for flat clouds
    eigenvalues.flags.writeable = False
    v3.flags.writeable = False
    return CloudShape(
        num_points=n,
        eigenvalues=eigenvalues,
        v3=v3,
        sphericity=float(eigenvalues[2] / eigenvalues[0]),
        extent_v3=float(projection.max() - projection.min()),
        abs_cos_v3_z=float(abs(v3[2])),
        bounding_box_diagonal=float(np.linalg.norm(bbox)),
    )


def voxel_size_from_shape(shape: CloudShape, cfg: BootstrapConfig) -> float:
    """v = coef * sqrt(extent along v3), coef_disc if sphericity < threshold else coef_spheric; floored at
    ``voxel_floor``, then capped at ``voxel_max_diagonal_fraction`` of the bounding-box diagonal."""
    coef = cfg.voxel_coef_disc if shape.is_disc_like(cfg.sphericity_threshold) else cfg.voxel_coef_spheric
    voxel = max(coef * math.sqrt(shape.extent_v3), cfg.voxel_floor)
    cap = cfg.voxel_max_diagonal_fraction * shape.bounding_box_diagonal
    return min(voxel, cap) if cap > 0 else voxel


# --------------------------------------------------------------------------- #
# Radii from density (ALGORITHM 1.2)
# --------------------------------------------------------------------------- #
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
    """Patch radius per neighbourhood share tau (ALGORITHM 1.2), exact, one per share.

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
    points = _check_cloud(points_down, "estimate_radii points")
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


def radius_cap(cfg: BootstrapConfig, voxel_size: float) -> float | None:
    """The radius cap of ``cfg.radius_cap_rule``: 'absolute' (reference 5.0), 'voxel' (k * v), 'none'."""
    if cfg.radius_cap_rule == "absolute":
        return float(cfg.radius_cap)
    if cfg.radius_cap_rule == "voxel":
        return float(cfg.radius_cap_voxels * voxel_size)
    if cfg.radius_cap_rule == "none":
        return None
    raise ConfigError(f"bootstrap.radius_cap_rule: {cfg.radius_cap_rule!r} is not one of absolute, voxel, none")


# --------------------------------------------------------------------------- #
# Mode (ALGORITHM 3)
# --------------------------------------------------------------------------- #
def _reference_role(num_source: int, num_target: int) -> Role:
    """The cloud with more points; ties go to the target."""
    return "source" if num_source > num_target else "target"


def choose_mode(shape_source: CloudShape, shape_target: CloudShape, cfg: BootstrapConfig) -> Mode:
    """'gravity' (mode B) or 'lrf' (mode A); ``cfg.gravity_aligned`` pins it.

    Rule 'both' [ours]: gravity only when both clouds are disc-like and level.
    Rule 'reference_cloud': look only at the cloud with more raw points (ties: target).
    """
    if cfg.gravity_aligned is not None:
        return "gravity" if cfg.gravity_aligned else "lrf"

    def gravity_ok(shape: CloudShape) -> bool:
        return shape.is_disc_like(cfg.sphericity_threshold) and shape.is_level(cfg.gravity_min_abs_cos)

    if cfg.gravity_rule == "both":
        looked_at = (shape_source, shape_target)
    elif cfg.gravity_rule == "reference_cloud":
        role = _reference_role(shape_source.num_points, shape_target.num_points)
        looked_at = (shape_source if role == "source" else shape_target,)
    else:
        raise ConfigError(f"bootstrap.gravity_rule: {cfg.gravity_rule!r} is not one of both, reference_cloud")
    return "gravity" if all(gravity_ok(s) for s in looked_at) else "lrf"


# --------------------------------------------------------------------------- #
# The whole stage
# --------------------------------------------------------------------------- #
@dataclass(frozen=True, eq=False)
class BootstrapEstimate:
    """Everything ALGORITHM 1 decides for a pair.

    radii: scale name -> radius, keys in SCALE_NAMES order (global, middle, local).
    source_down (K, 3), target_down (K', 3): the voxel-downsampled clouds.
    estimated: which of voxel_size / radii / mode were estimated (True) or pinned (False).
    warnings: what the user can act on; notes: what the rules decided (a radius capped, ...), informational.
    """

    voxel_size: float
    radii: dict[str, float]
    mode: Mode
    shapes: dict[str, CloudShape]
    reference: Role  # the cloud with more raw points: its shape gives the voxel size
    density_reference: Role  # the denser downsampled cloud: its density gives the radii
    radius_cap: float | None
    source_down: np.ndarray
    target_down: np.ndarray
    warnings: tuple[str, ...]
    estimated: dict[str, bool]
    notes: tuple[str, ...] = ()


def _positive_finite(value: float, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where} must be a positive finite number, got {value!r}")
    return float(value)


def _pinned_radii(cfg: BootstrapConfig) -> tuple[float, ...] | None:
    if cfg.radii is None:
        return None
    if len(cfg.radii) != len(SCALE_NAMES):
        raise ConfigError(f"bootstrap.radii needs {len(SCALE_NAMES)} values {SCALE_NAMES}, got {cfg.radii!r}")
    return tuple(_positive_finite(r, f"bootstrap.radii[{i}]") for i, r in enumerate(cfg.radii))


def run_bootstrap(
    source: np.ndarray, target: np.ndarray, cfg: BootstrapConfig, rng: np.random.Generator
) -> BootstrapEstimate:
    """ALGORITHM 1 for a pair: shapes, voxel size, downsampled clouds, radii, mode.

    source (N, 3), target (M, 3) in the same units. Random draws, in order: source
    PCA sample, target PCA sample, FPS start of the radius queries.
    """
    source = _check_cloud(source, "source")
    target = _check_cloud(target, "target")
    pinned_voxel = None if cfg.voxel_size is None else _positive_finite(cfg.voxel_size, "bootstrap.voxel_size")
    pinned_radii = _pinned_radii(cfg)
    if len(cfg.scale_shares_percent) != len(SCALE_NAMES):
        raise ConfigError(
            f"bootstrap.scale_shares_percent needs {len(SCALE_NAMES)} values, got {cfg.scale_shares_percent!r}"
        )

    shapes = {
        "source": analyse_shape(source, cfg.sample_ratio, rng, name="source"),
        "target": analyse_shape(target, cfg.sample_ratio, rng, name="target"),
    }
    reference = _reference_role(len(source), len(target))
    notes: list[str] = []
    voxel = pinned_voxel if pinned_voxel is not None else voxel_size_from_shape(shapes[reference], cfg)

    source_down = voxel_downsample(source, voxel)
    target_down = voxel_downsample(target, voxel)
    density_reference = _reference_role(len(source_down), len(target_down))
    cap = radius_cap(cfg, voxel)
    if pinned_radii is not None:
        radii = pinned_radii
    else:
        dense = source_down if density_reference == "source" else target_down
        if len(dense) < 3:
            raise PointCloudError(
                f"the {density_reference} cloud has {len(dense)} point(s) after voxel downsampling with "
                f"v = {voxel:.4g}; too few to estimate patch radii (pin bootstrap.voxel_size smaller)"
            )
        # min_neighbours=1: a ball must hold at least one neighbour besides the query
        uncapped = estimate_radii(
            dense, cfg.scale_shares_percent, cfg.radius_queries, rng, min_neighbours=1,
            count_sample=cfg.radius_sample_points,
        )
        radii = tuple(r if cap is None else min(r, cap) for r in uncapped)
        for name, tau, r_free, r in zip(SCALE_NAMES, cfg.scale_shares_percent, uncapped, radii):
            if tau / 100.0 * len(dense) < 2.0:
                notes.append(
                    f"the {density_reference} cloud has only {len(dense)} points after downsampling: {tau:g} % of "
                    f"them is under 2 points, so the {name} radius holds 2 points on average instead"
                )
            if r < r_free:
                notes.append(
                    f"the {name} patch radius {r_free:.4g} was capped at {r:.4g} "
                    f"(bootstrap.radius_cap_rule = {cfg.radius_cap_rule!r})"
                )
            if r <= 0.0:
                raise PointCloudError(
                    f"the {density_reference} cloud has coincident points after downsampling ({len(dense)} "
                    f"points): the {name} patch radius is 0; pin bootstrap.radii or a smaller bootstrap.voxel_size"
                )
    return BootstrapEstimate(
        voxel_size=float(voxel),
        radii=dict(zip(SCALE_NAMES, (float(r) for r in radii))),
        mode=choose_mode(shapes["source"], shapes["target"], cfg),
        shapes=shapes,
        reference=reference,
        density_reference=density_reference,
        radius_cap=cap,
        source_down=source_down,
        target_down=target_down,
        warnings=(),  # nothing here the user must fix: the units are the input stage's check
        notes=tuple(notes),
        estimated={
            "voxel_size": pinned_voxel is None,
            "radii": pinned_radii is None,
            "mode": cfg.gravity_aligned is None,
        },
    )
