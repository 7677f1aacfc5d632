"""Up directions, levelling and the mode: LRF (mode A) or gravity (mode B) (docs/ALGORITHM.md section 3).

Everything here is deterministic (no draws) and reads only the downsampled clouds and their shapes.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from ..config import BootstrapConfig
from ..errors import ConfigError
from ..geometry import local_normals, make_transform, pca, rotation_taking_to_z, strided_sample
from .shape import CloudShape, Mode, reference_role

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
    the target's up under the ground truth; BENCHMARKS.md "Tilted sensors").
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
        role = reference_role(shape_source.num_points, shape_target.num_points)
        looked_at = (shape_source if role == "source" else shape_target,)
    else:
        raise ConfigError(f"bootstrap.gravity_rule: {cfg.gravity_rule!r} is not one of both, reference_cloud")
    if not all(gravity_ok(s) for s in looked_at):
        return "lrf"
    return "lrf" if _up_guard_trips(up_disagreement, cfg) else "gravity"


def _up_guard_trips(up_disagreement: float | None, cfg: BootstrapConfig) -> bool:
    limit = cfg.gravity_max_up_disagreement_deg
    return limit is not None and up_disagreement is not None and up_disagreement > limit


def levelling_motion(up: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) that turns ``up`` (unit (3,)) to +z about ``pivot`` (3,), by the least rotation
    (no yaw of its own: mode B finds the yaw)."""
    R = rotation_taking_to_z(up if up[2] >= 0 else -up)
    pivot = np.asarray(pivot, dtype=np.float64)
    return make_transform(R, pivot - R @ pivot)


def ups_decide(disc_like: int, cfg: BootstrapConfig) -> bool:
    """Can the up directions change the mode? ``disc_like``: how many of the two clouds are. Gravity mode
    needs both disc-like, levelling ``level_min_disc_like`` of them; with fewer, the ups are only reported."""
    return disc_like == 2 or (cfg.tilt_rule == "level" and disc_like >= cfg.level_min_disc_like)


def up_start(down: np.ndarray, shape: CloudShape, cfg: BootstrapConfig, ground_normals: bool) -> np.ndarray:
    """Where ``estimate_up`` starts (``bootstrap.up_start``): the ground's normal direction (when
    ``ground_normals``), else v3."""
    if cfg.up_start not in ("ground_normals", "v3"):
        raise ConfigError(f"bootstrap.up_start: {cfg.up_start!r} is not one of ground_normals, v3")
    if cfg.up_start == "ground_normals" and ground_normals:
        direction = ground_normal_direction(down, cfg.level_max_tilt_deg)
        if direction is not None:
            return direction
    return shape.v3


def levelling_applies(disc_like: int, downs: dict[str, np.ndarray], ups: dict[str, np.ndarray], mode: Mode,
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

