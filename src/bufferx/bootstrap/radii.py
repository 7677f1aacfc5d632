"""Patch radii for a pair (docs/ALGORITHM.md section 1.2): which cloud, which region, the cap.

The radius search itself (an exact pooled-distance quantile) is ``patch_radii.estimate_radii``;
the rules around it are here. The 'absolute' ``radius_cap`` (5.0) is a length in metres.
"""
from __future__ import annotations

import numpy as np

from ..config import SCALE_NAMES, BootstrapConfig
from ..errors import ConfigError, PointCloudError
from ..geometry import in_ball
from ..patch_radii import estimate_radii
from .shape import Role, positive_finite, reference_role
from .viewpoint import OverlapRegion

def radius_cap(cfg: BootstrapConfig, voxel_size: float) -> float | None:
    """The radius cap of ``cfg.radius_cap_rule``: 'absolute' (reference 5.0), 'voxel' (k * v), 'none'."""
    if cfg.radius_cap_rule == "absolute":
        return float(cfg.radius_cap)
    if cfg.radius_cap_rule == "voxel":
        return float(cfg.radius_cap_voxels * voxel_size)
    if cfg.radius_cap_rule == "none":
        return None
    raise ConfigError(f"bootstrap.radius_cap_rule: {cfg.radius_cap_rule!r} is not one of absolute, voxel, none")


def pinned_radii(cfg: BootstrapConfig) -> tuple[float, ...] | None:
    if cfg.radii is None:
        return None
    if len(cfg.radii) != len(SCALE_NAMES):
        raise ConfigError(f"bootstrap.radii needs {len(SCALE_NAMES)} values {SCALE_NAMES}, got {cfg.radii!r}")
    return tuple(positive_finite(r, f"bootstrap.radii[{i}]") for i, r in enumerate(cfg.radii))


def pair_radii(source_down: np.ndarray, target_down: np.ndarray, region: OverlapRegion | None, cfg: BootstrapConfig,
           cap: float | None, rng: np.random.Generator) -> tuple[tuple[float, ...], Role, list[str]]:
    """docs/ALGORITHM.md section 1.2 on the denser downsampled cloud, within its keypoint region when there is one.

    -> (radii per scale, the density reference role, notes). Draws: the FPS start of the radius queries.
    """
    clouds = {"source": source_down, "target": target_down}
    if region is not None:  # the radii serve where the keypoints go: the far cloud within its region
        far = clouds[region.far_role]
        clouds[region.far_role] = far[in_ball(far, region.keypoint_region(region.far_role))]
    density_reference = reference_role(len(clouds["source"]), len(clouds["target"]))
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
                f"the {name} patch radius {r_free:.4g} m was capped at {r:.4g} m "  # the working frame: metres
                f"(bootstrap.radius_cap_rule = {cfg.radius_cap_rule!r})"
            )
        if r <= 0.0:
            raise PointCloudError(
                f"the {density_reference} cloud has coincident points after downsampling ({len(dense)} "
                f"points): the {name} patch radius is 0; pin bootstrap.radii or a smaller bootstrap.voxel_size"
            )
    return radii, density_reference, notes

