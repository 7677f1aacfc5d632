"""Geometric bootstrapping (ALGORITHM 1): voxel size from sphericity, patch radii from
density, and the choice between the PCA local frame and gravity alignment. The radius search
itself (an exact pooled-distance quantile) is ``patch_radii.estimate_radii``; the rules are here.

Everything here is estimated from the two clouds alone, in their own units; values
pinned in ``BootstrapConfig`` are used as given (and reported as pinned).

The rules assume metres: v = coef * sqrt(extent) has the unit m^1/2 in its coefficients, and
``voxel_floor`` (1 mm) and the 'absolute' ``radius_cap`` (5.0) are lengths in metres. The input stage
(inputs.prepare_pair, ``input.units``) checks the units and scales other units to metres first.

Warnings are for what the user can fix; what the rules decided on their own (a radius capped, a
share of a tiny cloud rounded up) goes to ``BootstrapEstimate.notes``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from .config import SCALE_NAMES, BootstrapConfig
from .errors import ConfigError, PointCloudError
from .geometry import bounds, in_ball, local_normals, make_transform, pca, rotation_taking_to_z, strided_sample
from .patch_radii import check_cloud, estimate_radii
from .sampling import voxel_downsample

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


def analyse_shape(points: np.ndarray, sample_ratio: float, rng: np.random.Generator, name: str = "cloud") -> CloudShape:
    """PCA on a seeded random ceil(ratio * N) sample (at least 3 points), extent on all points.

    points (N, 3), N >= 3 -> CloudShape.
    """
    points = check_cloud(points, name)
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
    low, high = bounds(points)
    bbox = high - low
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
# the ground-normal start of estimate_up: normals at this many strided points, each from its nearest neighbours
# among at most _NORMAL_CLOUD strided points (a 100k-point scan: 0.03 s instead of 0.12 s for the whole cloud)
_NORMAL_CLOUD = 30_000
_NORMAL_QUERIES = 4000
_NORMAL_NEIGHBOURS = 16
_NORMAL_CONE_DEG = 10.0  # normals within this angle of a direction count for it
_NORMAL_CANDIDATES = 500  # directions tried: strided normals
_MIN_GROUND_NORMALS = 50


def ground_normal_direction(points: np.ndarray, max_tilt_deg: float) -> np.ndarray | None:
    """The most common surface-normal direction (unit (3,), z >= 0) among those within ``max_tilt_deg`` of
    the cloud's own +z, or None when fewer than 50 normals lie there.

    points (N, 3): the voxel-downsampled cloud. Normals at up to 4,000 strided points, each the smallest
    principal axis of its 16 nearest neighbours among up to 30,000 strided points; of 500 of those normals,
    the one with the most normals within 10 deg wins, then the mean of those normals. A LiDAR's ground is
    its largest surface with one normal, wherever the sensor looks: the start of ``estimate_up`` for a cloud
    whose smallest principal axis is no up direction (a near-field scanner seeing walls and its own vehicle:
    37 deg off on the shared Hesai QT, this 1.6 deg).
    Deterministic (no draws).
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < _NORMAL_NEIGHBOURS:
        return None
    cloud = strided_sample(points, _NORMAL_CLOUD)
    _, neighbours = cKDTree(cloud).query(strided_sample(cloud, _NORMAL_QUERIES), k=_NORMAL_NEIGHBOURS)
    normals = local_normals(cloud, neighbours)
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0)[:, None]
    normals = normals[normals[:, 2] >= math.cos(math.radians(max_tilt_deg))]
    if len(normals) < _MIN_GROUND_NORMALS:
        return None
    cone = math.cos(math.radians(_NORMAL_CONE_DEG))
    candidates = strided_sample(normals, _NORMAL_CANDIDATES)
    support = (candidates @ normals.T >= cone).sum(axis=1)
    direction = candidates[int(np.argmax(support))]
    for _ in range(2):  # the mean of the cone's normals, recentred
        mean = normals[normals @ direction >= cone].mean(axis=0)
        direction = mean / np.linalg.norm(mean)
    return direction


def estimate_up(points: np.ndarray, start: np.ndarray, lowest_share: float = 0.2, iterations: int = 3) -> np.ndarray:
    """The cloud's up direction (unit, (3,)): the normal of the plane fitted (PCA) to its lowest points.

    Start from ``start`` turned to +z (``ground_normal_direction``, or the smallest principal axis v3);
    ``iterations`` times: take the ``lowest_share`` of the points lowest along the current up, and their
    smallest principal axis (turned to the current up) is the new up. Deterministic (no draws) and
    rotation-equivariant while the start is. Use it on the voxel-downsampled cloud (even density). Measured
    on the shared LiDAR pairs from v3 (benchmarks/tilted_lidar.py --up-only): mapped through the ground-truth
    rotation, the source's up lands within 0.05-0.16 deg of the target's (v3: 0.25-1.73 deg; mean of the
    local normals near v3: 0.09-0.78 deg).
    """
    points = np.asarray(points, dtype=np.float64)
    up = np.asarray(start, dtype=np.float64)
    up = up / np.linalg.norm(up)
    if up[2] < 0:
        up = -up
    for _ in range(iterations):
        lowest = _lowest_points(points, up, lowest_share)
        if lowest is None:  # too few points for a share (the count does not change: only on the first pass)
            return up
        _, axes = pca(lowest)
        normal = axes[:, 2]
        if not np.all(np.isfinite(normal)):
            break
        up = normal if normal @ up >= 0 else -normal
    return up / np.linalg.norm(up)


def ground_flatness(points: np.ndarray, up: np.ndarray, lowest_share: float = 0.2) -> float:
    """How far the lowest points along ``up`` are from one plane: l3 / l2 of their covariance (0: a plane).

    points (N, 3), the voxel-downsampled cloud; up (3,) from ``estimate_up``. A LiDAR's ground gives
    under 0.004 (shared LiDAR scans, level or tilted); lowest points that are no ground (a slope, a wall,
    a near-field shell) give 0.01-0.07, and then their normal is no up direction (measured: 13-39 deg off
    the target's up under the ground truth; BENCHMARKS.md "Levelling tilted scanners").
    """
    lowest = _lowest_points(np.asarray(points, dtype=np.float64), up, lowest_share)
    if lowest is None:
        return 1.0
    eigenvalues, _ = pca(lowest)
    return float(eigenvalues[2] / eigenvalues[1]) if eigenvalues[1] > 0 else 1.0


def _lowest_points(points: np.ndarray, up: np.ndarray, share: float) -> np.ndarray | None:
    """The ``share`` of (N, 3) points lowest along ``up`` (at least 3), or None when that is all of them."""
    keep = max(3, math.ceil(share * len(points)))
    if keep >= len(points):
        return None
    return points[np.argpartition(points @ up, keep - 1)[:keep]]


def tilt_deg(up: np.ndarray) -> float:
    """The angle (deg) of an up direction (unit (3,)) from its cloud's own +z."""
    return math.degrees(math.acos(min(1.0, abs(float(up[2])))))


def up_disagreement_deg(up_source: np.ndarray, up_target: np.ndarray) -> float:
    """The smallest angle (deg) between the two up directions over all yaws about z: |tilt_s - tilt_t|,
    tilt = the angle of a cloud's up from its own z.

    Mode B can only express a yaw, so its rotation is at least this far off; 0 when some yaw aligns the
    two up directions (which it cannot confirm: equally tilted clouds, tilted different ways, give 0).
    """
    return abs(tilt_deg(up_source) - tilt_deg(up_target))


def _reference_role(num_source: int, num_target: int) -> Role:
    """The cloud with more points; ties go to the target."""
    return "source" if num_source > num_target else "target"


def choose_mode(shape_source: CloudShape, shape_target: CloudShape, cfg: BootstrapConfig,
                up_disagreement: float | None = None) -> Mode:
    """'gravity' (mode B) or 'lrf' (mode A); ``cfg.gravity_aligned`` pins it.

    Rule 'both' [ours]: gravity only when both clouds are disc-like and level.
    Rule 'reference_cloud': look only at the cloud with more raw points (ties: target).
    Then [ours] the up-direction guard (either rule): never gravity when ``up_disagreement``
    (deg, ``up_disagreement_deg``) exceeds ``cfg.gravity_max_up_disagreement_deg`` (None: no guard).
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
    if not all(gravity_ok(s) for s in looked_at):
        return "lrf"
    return "lrf" if _up_guard_trips(up_disagreement, cfg) else "gravity"


def _up_guard_trips(up_disagreement: float | None, cfg: BootstrapConfig) -> bool:
    limit = cfg.gravity_max_up_disagreement_deg
    return limit is not None and up_disagreement is not None and up_disagreement > limit


# --------------------------------------------------------------------------- #
# Overlap region [ours] (config.bootstrap.overlap_region)
# --------------------------------------------------------------------------- #
REACH_QUANTILE = 0.99  # a cloud's reach: this quantile of its downsampled points' distances from its viewpoint
VIEWPOINT_CELL_FRACTION = 0.05  # viewpoint cells: this share of the bounding-box diagonal (at most 21 a side)
VIEWPOINT_CELLS = 5  # the viewpoint: the median of the raw points in this many densest cells
VIEWPOINT_MIN_SHARE = 0.25  # a scanner's cloud: its densest cells hold at least this share of the points


def estimate_viewpoint(points: np.ndarray) -> np.ndarray | None:
    """Where a scanning sensor stood, from its raw points alone: (N, 3) -> (3,), or None for a cloud of
    even density (no single scanner: fused RGB-D, CAD, an object merged from views).

    A scanner's returns thin out with range (about 1 / r^2), so its raw points are densest next to it: the
    median of the points in the ``VIEWPOINT_CELLS`` fullest cells of a grid of ``VIEWPOINT_CELL_FRACTION`` x
    the bounding-box diagonal, when those cells hold at least ``VIEWPOINT_MIN_SHARE`` of the points. Reads no
    frame origin, so it moves with the cloud (any pose). Measured on the 25 shared clouds: the 14 LiDAR scans'
    densest 5 cells hold 41-73 % of their points and the estimate lies 0.2-5.8 m (at most 1.3 % of the
    diagonal) from the true sensor; the bunny, CAD and RGB-D clouds' hold 5-7 %.
    """
    points = np.asarray(points, dtype=np.float64)
    low, high = bounds(points)
    diagonal = float(np.linalg.norm(high - low))
    if not diagonal > 0.0:
        return None
    keys = np.floor((points - low) / (VIEWPOINT_CELL_FRACTION * diagonal)).astype(np.int64)
    cell = (keys[:, 0] * 32 + keys[:, 1]) * 32 + keys[:, 2]  # cells per axis <= 1 / fraction + 1 = 21
    counts = np.bincount(cell, minlength=32**3)
    densest = np.argsort(-counts, kind="stable")[:VIEWPOINT_CELLS]
    if counts[densest].sum() < VIEWPOINT_MIN_SHARE * len(points):
        return None
    return np.median(points[np.isin(cell, densest)], axis=0)


@dataclass(frozen=True)
class OverlapRegion:
    """Where two scans taken from one place can overlap (working frame; [ours], bootstrap.overlap_region).

    far_role: the cloud that reaches farther; its keypoints (and the radius estimate) come from its points
    within ``radius`` of ``centre``, its estimated viewpoint (``estimate_viewpoint``). reach: per role, the
    99th percentile of the downsampled cloud's distances from its viewpoint.
    """

    far_role: Role
    radius: float
    centre: np.ndarray
    reach: dict[str, float]

    @property
    def near_role(self) -> Role:
        return "target" if self.far_role == "source" else "source"

    def keypoint_region(self, role: Role) -> tuple[float, float, float, float] | None:
        """(x, y, z, radius): the ball ``role``'s keypoints are drawn in; None: anywhere."""
        return (*(float(c) for c in self.centre), float(self.radius)) if role == self.far_role else None

    def describe(self) -> str:
        return (f"overlap region: the {self.far_role} reaches {self.reach[self.far_role]:.3g} from its viewpoint, "
                f"the {self.near_role} {self.reach[self.near_role]:.3g}, so the {self.far_role}'s keypoints and "
                f"the patch radii come from its points within {self.radius:.3g} of its viewpoint "
                f"(bootstrap.overlap_region)")


def overlap_region(viewpoint: dict[str, np.ndarray], source_down: np.ndarray, target_down: np.ndarray,
                   cfg: BootstrapConfig) -> OverlapRegion | None:
    """The co-located-scan region of ``cfg.overlap_region`` (None: keypoints over the whole clouds).

    viewpoint: source / target -> (3,) ``estimate_viewpoint`` of the raw cloud (None: no scanner, and the
    rule does not fire); source_down, target_down: downsampled (even density, so a dense shell of returns
    from the sensor's own platform counts by its area, not its points). Fires when one cloud's reach is at least
    ``overlap_min_reach_ratio`` times the other's: if the two sensors stood together (one rig, one
    place), nothing of the far cloud beyond ``overlap_margin`` x the near reach of its viewpoint can
    overlap. Deterministic, no draws, and independent of the input poses.
    """
    if cfg.overlap_region == "whole":
        return None
    if cfg.overlap_region != "co_located":
        raise ConfigError(f"bootstrap.overlap_region: {cfg.overlap_region!r} is not one of co_located, whole")
    for name in ("overlap_min_reach_ratio", "overlap_margin"):
        if _positive_finite(getattr(cfg, name), f"bootstrap.{name}") < 1.0:
            raise ConfigError(f"bootstrap.{name} must be at least 1, got {getattr(cfg, name)!r}")
    if any(point is None for point in viewpoint.values()):
        return None
    reach = {role: float(np.quantile(np.linalg.norm(down - viewpoint[role], axis=1), REACH_QUANTILE))
             for role, down in (("source", source_down), ("target", target_down))}
    far: Role = "source" if reach["source"] > reach["target"] else "target"
    near: Role = "target" if far == "source" else "source"
    if not reach[near] > 0.0 or reach[far] < cfg.overlap_min_reach_ratio * reach[near]:
        return None
    return OverlapRegion(far, cfg.overlap_margin * reach[near], viewpoint[far], reach)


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
    up: source / target -> the cloud's estimated up direction; up_disagreement_deg: their disagreement.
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
    # [ours] each cloud's up direction (estimate_up, unit (3,), working frame) and their disagreement
    # (deg, up_disagreement_deg): what the mode's up-direction guard looked at
    up: dict[str, np.ndarray] = field(default_factory=dict)
    up_disagreement_deg: float | None = None
    # [ours] where the keypoints go (overlap_region); None: over the whole clouds
    region: OverlapRegion | None = None
    # per role, estimate_viewpoint (working frame; None: no single scanner)
    viewpoint: dict[str, np.ndarray | None] = field(default_factory=dict)
    radius_notes: tuple[str, ...] = ()  # the notes of the radius estimate (also in notes)
    # [ours] bootstrap.tilt_rule "level": per role the rigid motion (4, 4) that levelled the cloud (working
    # frame -> levelled frame); every later stage works in the levelled frames. None: not levelled
    levelling: dict[str, np.ndarray] | None = None
    # a levelled pair's inputs (source, target, sensor origin; working frame): ``retry_estimate`` bootstraps
    # them as given when the levelled pose is not judged a success (built only then: it costs a bootstrap)
    unlevelled: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def to_working_frame(self, T_levelled: np.ndarray) -> np.ndarray:
        """A pose between the levelled clouds (4, 4) -> the same pose between the working frames."""
        if self.levelling is None:
            return np.asarray(T_levelled, dtype=np.float64)
        return np.linalg.inv(self.levelling["target"]) @ T_levelled @ self.levelling["source"]

    def keypoint_region(self, role: Role) -> tuple[float, float, float, float] | None:
        """(x, y, z, radius): the ball ``role``'s keypoints are drawn in; None: anywhere."""
        return None if self.region is None else self.region.keypoint_region(role)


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


def _radii(source_down: np.ndarray, target_down: np.ndarray, region: OverlapRegion | None, cfg: BootstrapConfig,
           cap: float | None, rng: np.random.Generator) -> tuple[tuple[float, ...], Role, list[str]]:
    """ALGORITHM 1.2 on the denser downsampled cloud, within its keypoint region when there is one.

    -> (radii per scale, the density reference role, notes). Draws: the FPS start of the radius queries.
    """
    clouds = {"source": source_down, "target": target_down}
    if region is not None:  # the radii serve where the keypoints go: the far cloud within its region
        far = clouds[region.far_role]
        clouds[region.far_role] = far[in_ball(far, region.keypoint_region(region.far_role))]
    density_reference = _reference_role(len(clouds["source"]), len(clouds["target"]))
    dense = clouds[density_reference]
    if len(dense) < 3:
        raise PointCloudError(
            f"the {density_reference} cloud has {len(dense)} point(s) after voxel downsampling; too few to "
            f"estimate patch radii (pin bootstrap.voxel_size smaller)"
        )
    # min_neighbours=1: a ball must hold at least one neighbour besides the query
    uncapped = estimate_radii(
        dense, cfg.scale_shares_percent, cfg.radius_queries, rng, min_neighbours=1,
        count_sample=cfg.radius_sample_points,
    )
    radii = tuple(r if cap is None else min(r, cap) for r in uncapped)
    notes: list[str] = []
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
    return radii, density_reference, notes


def levelling_motion(up: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) that turns ``up`` (unit (3,)) to +z about ``pivot`` (3,), by the least rotation
    (no yaw of its own: mode B finds the yaw)."""
    R = rotation_taking_to_z(up if up[2] >= 0 else -up)
    pivot = np.asarray(pivot, dtype=np.float64)
    return make_transform(R, pivot - R @ pivot)


def _ups_decide(disc_like: int, cfg: BootstrapConfig) -> bool:
    """Can the up directions change the mode? ``disc_like``: how many of the two clouds are. Gravity mode
    needs both disc-like, levelling ``level_min_disc_like`` of them; with fewer, the ups are only reported."""
    return disc_like == 2 or (cfg.tilt_rule == "level" and disc_like >= cfg.level_min_disc_like)


def _up_start(down: np.ndarray, shape: CloudShape, cfg: BootstrapConfig, ground_normals: bool) -> np.ndarray:
    """Where ``estimate_up`` starts (``bootstrap.up_start``): the ground's normal direction (when
    ``ground_normals``), else v3."""
    if cfg.up_start not in ("ground_normals", "v3"):
        raise ConfigError(f"bootstrap.up_start: {cfg.up_start!r} is not one of ground_normals, v3")
    if cfg.up_start == "ground_normals" and ground_normals:
        direction = ground_normal_direction(down, cfg.level_max_tilt_deg)
        if direction is not None:
            return direction
    return shape.v3


def _levelling_applies(disc_like: int, downs: dict[str, np.ndarray], ups: dict[str, np.ndarray], mode: Mode,
                       cfg: BootstrapConfig) -> bool:
    """bootstrap.tilt_rule "level", the mode not pinned: mode B refused, or accepted with a cloud tilted more than
    ``level_above_tilt_deg`` (two clouds tilted alike in different directions pass the up-direction guard, and
    yaw-only cannot recover their relative tilt); at least ``level_min_disc_like`` of the two clouds disc-like (a
    ground scanner's); each tilted at most ``level_max_tilt_deg`` with its up from a flat ground
    (``ground_flatness``)."""
    if cfg.tilt_rule not in ("level", "lrf"):
        raise ConfigError(f"bootstrap.tilt_rule: {cfg.tilt_rule!r} is not one of level, lrf")
    if cfg.tilt_rule == "lrf" or cfg.gravity_aligned is not None:
        return False
    roles = ("source", "target")
    if mode == "gravity" and (cfg.level_above_tilt_deg is None
                              or max(tilt_deg(ups[role]) for role in roles) <= cfg.level_above_tilt_deg):
        return False
    if disc_like < cfg.level_min_disc_like:
        return False
    return all(
        tilt_deg(ups[role]) <= cfg.level_max_tilt_deg
        and ground_flatness(downs[role], ups[role], cfg.up_lowest_share) <= cfg.level_max_ground_flatness
        for role in roles)


def run_bootstrap(
    source: np.ndarray, target: np.ndarray, cfg: BootstrapConfig, rng: np.random.Generator,
    sensor_origin: np.ndarray | None = None,
) -> BootstrapEstimate:
    """ALGORITHM 1 for a pair: shapes, voxel size, downsampled clouds, overlap region, radii, mode.

    source (N, 3), target (M, 3) in the same units; sensor_origin (3,): where both frames' sensors sit
    (default: the working origin), the point a levelled cloud turns about (``bootstrap.tilt_rule``).
    Random draws, in order: source PCA sample, target PCA sample, FPS start of the radius queries (the
    overlap region and the up directions draw nothing); a levelled pair draws them again on the levelled
    clouds.
    """
    sensor_origin = np.zeros(3) if sensor_origin is None else np.asarray(sensor_origin, dtype=np.float64)
    source = check_cloud(source, "source")
    target = check_cloud(target, "target")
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
    voxel = pinned_voxel if pinned_voxel is not None else voxel_size_from_shape(shapes[reference], cfg)

    source_down = voxel_downsample(source, voxel)
    target_down = voxel_downsample(target, voxel)
    # the up-direction guard of mode B: deterministic, no draws (the other stages' draws are unchanged)
    disc_like = sum(shape.is_disc_like(cfg.sphericity_threshold) for shape in shapes.values())
    ground_normals = _ups_decide(disc_like, cfg)  # else the ups are only reported: the cheap start will do
    ups = {role: estimate_up(down, _up_start(down, shapes[role], cfg, ground_normals), cfg.up_lowest_share)
           for role, down in (("source", source_down), ("target", target_down))}
    disagreement = up_disagreement_deg(ups["source"], ups["target"])
    mode = choose_mode(shapes["source"], shapes["target"], cfg, disagreement)
    if _levelling_applies(disc_like, {"source": source_down, "target": target_down}, ups, mode, cfg):
        return _levelled(source, target, ups, cfg, rng, sensor_origin)  # estimates its own view points
    viewpoint = {"source": estimate_viewpoint(source), "target": estimate_viewpoint(target)}
    for point in viewpoint.values():
        if point is not None:
            point.flags.writeable = False
    region = overlap_region(viewpoint, source_down, target_down, cfg)
    cap = radius_cap(cfg, voxel)
    radius_notes: list[str] = []
    if pinned_radii is not None:
        radii, density_reference = pinned_radii, _reference_role(len(source_down), len(target_down))
    else:
        radii, density_reference, radius_notes = _radii(source_down, target_down, region, cfg, cap, rng)
    notes = ([region.describe()] if region is not None else []) + radius_notes
    if mode == "lrf" and choose_mode(shapes["source"], shapes["target"], cfg) == "gravity":
        notes.append(
            f"the clouds' up directions differ by {disagreement:.1f} deg (no yaw aligns them; limit "
            f"bootstrap.gravity_max_up_disagreement_deg = {cfg.gravity_max_up_disagreement_deg:g}): "
            f"solved in LRF mode, not gravity mode"
        )
    for up in ups.values():
        up.flags.writeable = False
    return BootstrapEstimate(
        voxel_size=float(voxel),
        radii=dict(zip(SCALE_NAMES, (float(r) for r in radii))),
        mode=mode,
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
        up=ups,
        up_disagreement_deg=float(disagreement),
        region=region,
        viewpoint=viewpoint,
        radius_notes=tuple(radius_notes),
    )


def _levelled(source: np.ndarray, target: np.ndarray, ups: dict[str, np.ndarray], cfg: BootstrapConfig,
              rng: np.random.Generator, sensor_origin: np.ndarray) -> BootstrapEstimate:
    """The bootstrap of the pair with each cloud levelled by its own up direction (``levelling_motion``);
    the estimate keeps the motions so the pose can be composed back (``BootstrapEstimate.to_working_frame``)."""
    motions = {role: levelling_motion(ups[role], sensor_origin) for role in ("source", "target")}
    clouds = {role: points @ motions[role][:3, :3].T + motions[role][:3, 3]
              for role, points in (("source", source), ("target", target))}
    # levelled, the clouds share +z as up; their smallest principal axis need not be it (a side scanner
    # sees more wall than ground), so mode B is pinned rather than tested again
    boot = run_bootstrap(clouds["source"], clouds["target"], dataclasses.replace(cfg, tilt_rule="lrf", gravity_aligned=True),
                         rng, sensor_origin)
    for motion in motions.values():
        motion.flags.writeable = False
    note = (f"each cloud levelled by its own up direction (source tilted {tilt_deg(ups['source']):.1f} deg, target "
            f"{tilt_deg(ups['target']):.1f} deg; bootstrap.tilt_rule = 'level'): solved in gravity mode")
    return dataclasses.replace(boot, levelling=motions, notes=(note,) + boot.notes,
                               estimated={**boot.estimated, "mode": True}, unlevelled=(source, target, sensor_origin))


def retry_estimate(boot: BootstrapEstimate, cfg: BootstrapConfig, rng: np.random.Generator
                   ) -> tuple[BootstrapEstimate | None, str]:
    """What to solve when ``boot``'s pose is not judged a success -> (estimate or None, what it is, for a note):
    the unlevelled pair (LRF mode) after a levelled one, the whole clouds after an overlap region."""
    if boot.unlevelled is not None:
        source, target, sensor_origin = boot.unlevelled
        return run_bootstrap(source, target, dataclasses.replace(cfg, tilt_rule="lrf"), rng, sensor_origin), \
            "the clouds as given"
    if boot.region is not None:
        return whole_clouds(boot, cfg, rng), "the whole clouds"
    return None, ""


def whole_clouds(boot: BootstrapEstimate, cfg: BootstrapConfig, rng: np.random.Generator) -> BootstrapEstimate:
    """The same estimate with no overlap region: keypoints anywhere, radii from the whole denser cloud
    (the reference). ``boot`` itself when it has no region. Draws: the FPS start of the radius queries."""
    if boot.region is None:
        return boot
    if not boot.estimated["radii"]:
        radii, density_reference, notes = tuple(boot.radii.values()), boot.density_reference, []
    else:
        radii, density_reference, notes = _radii(boot.source_down, boot.target_down, None, cfg, boot.radius_cap, rng)
    dropped = {boot.region.describe(), *boot.radius_notes}
    kept = tuple(n for n in boot.notes if n not in dropped)
    return dataclasses.replace(boot, radii=dict(zip(SCALE_NAMES, (float(r) for r in radii))),
                               density_reference=density_reference, region=None, notes=kept + tuple(notes),
                               radius_notes=tuple(notes))
