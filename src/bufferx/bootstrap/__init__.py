"""Geometric bootstrapping (docs/ALGORITHM.md section 1): everything the later stages need to know
about a pair that can be read off the two clouds alone, with nothing to tune.

One module per job, the stage on top:

- ``shape``: each cloud's PCA shape and the voxel size from its sphericity;
- ``radii``: the patch radii from the density of the denser cloud (the search: ``patch_radii``);
- ``gravity``: up directions, levelling of tilted scanners, the mode (LRF or gravity);
- ``viewpoint``: where a scanner stood, and the overlap region of two co-located scans;
- ``estimate``: ``BootstrapEstimate``, what the stage decides;
- ``stage``: ``run_bootstrap``, the stage itself;
- ``retry``: the second try of a pair whose pose is not judged a success.
"""
from __future__ import annotations

from .estimate import BootstrapEstimate
from .gravity import (choose_mode, estimate_up, ground_flatness, ground_normal_direction, levelling_motion, tilt_deg,
                      up_disagreement_deg)
from .radii import pair_radii, radius_cap
from .retry import Retry, in_lrf_mode, retry_estimate, whole_clouds
from .shape import CloudShape, Mode, Role, analyse_shape, voxel_size_from_shape
from .stage import run_bootstrap
from .viewpoint import OverlapRegion, estimate_viewpoint, overlap_region

__all__ = [
    "BootstrapEstimate",
    "CloudShape",
    "Mode",
    "OverlapRegion",
    "Retry",
    "Role",
    "analyse_shape",
    "choose_mode",
    "estimate_up",
    "estimate_viewpoint",
    "ground_flatness",
    "ground_normal_direction",
    "in_lrf_mode",
    "levelling_motion",
    "overlap_region",
    "pair_radii",
    "radius_cap",
    "retry_estimate",
    "run_bootstrap",
    "tilt_deg",
    "up_disagreement_deg",
    "voxel_size_from_shape",
    "whole_clouds",
]
