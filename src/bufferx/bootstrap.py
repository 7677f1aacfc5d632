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

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .config import SCALE_NAMES, BootstrapConfig
from .errors import ConfigError, PointCloudError
from .geometry import pca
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
def estimate_up(points: np.ndarray, v3: np.ndarray, lowest_share: float = 0.2, iterations: int = 3) -> np.ndarray:
    """The cloud's up direction (unit, (3,)): the normal of the plane fitted (PCA) to its lowest points.

    Start from ``v3`` turned to +z; ``iterations`` times: take the ``lowest_share`` of the points lowest
    along the current up, and their smallest principal axis (turned to the current up) is the new up.
    Deterministic (no draws) and rotation-equivariant while v3 is within 90 deg of +z. Use it on the
    voxel-downsampled cloud (even density). Measured on the shared LiDAR pairs (benchmarks/tilted_lidar.py
    --up-only): mapped through the ground-truth rotation, the source's up lands within 0.05-0.16 deg of
    the target's (v3: 0.25-1.73 deg; mean of the local normals near v3: 0.09-0.78 deg).
    """
    points = np.asarray(points, dtype=np.float64)
    up = np.asarray(v3, dtype=np.float64)
    up = up / np.linalg.norm(up)
    if up[2] < 0:
        up = -up
    keep = max(3, math.ceil(lowest_share * len(points)))
    if len(points) < 3 or keep >= len(points):
        return up
    for _ in range(iterations):
        height = points @ up
        lowest = points[np.argpartition(height, keep - 1)[:keep]]
        _, axes = pca(lowest)
        normal = axes[:, 2]
        if not np.all(np.isfinite(normal)):
            break
        up = normal if normal @ up >= 0 else -normal
    return up / np.linalg.norm(up)


def up_disagreement_deg(up_source: np.ndarray, up_target: np.ndarray) -> float:
    """The smallest angle (deg) between the two up directions over all yaws about z: |tilt_s - tilt_t|,
    tilt = the angle of a cloud's up from its own z.

    Mode B can only express a yaw, so its rotation is at least this far off; 0 when some yaw aligns the
    two up directions (which it cannot confirm: equally tilted clouds, tilted different ways, give 0).
    """
    tilt_s = math.degrees(math.acos(min(1.0, abs(float(up_source[2])))))
    tilt_t = math.degrees(math.acos(min(1.0, abs(float(up_target[2])))))
    return abs(tilt_s - tilt_t)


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
    PCA sample, target PCA sample, FPS start of the radius queries (the up directions draw nothing).
    """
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
    # the up-direction guard of mode B: deterministic, no draws (the other stages' draws are unchanged)
    ups = {role: estimate_up(down, shapes[role].v3, cfg.up_lowest_share)
           for role, down in (("source", source_down), ("target", target_down))}
    disagreement = up_disagreement_deg(ups["source"], ups["target"])
    mode = choose_mode(shapes["source"], shapes["target"], cfg, disagreement)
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
    )
