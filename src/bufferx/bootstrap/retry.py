"""The second try of a pair whose pose is not judged a success (docs/ALGORITHM.md section 1.6):
the bootstrap without the assumption the first one made (levelling, the overlap region, or gravity mode)."""
from __future__ import annotations

import dataclasses

import numpy as np

from ..config import SCALE_NAMES, BootstrapConfig
from .estimate import BootstrapEstimate
from .radii import pair_radii
from .stage import run_bootstrap


def retry_estimate(boot: BootstrapEstimate, cfg: BootstrapConfig, rng: np.random.Generator
                   ) -> tuple[BootstrapEstimate | None, str]:
    """What to solve when ``boot``'s pose is not judged a success -> (estimate or None, what it is, for a note):
    the unlevelled pair (LRF mode) after a levelled one, the whole clouds after an overlap region, the same clouds
    in LRF mode after gravity mode the mode test chose (two ups that agree can both be wrong: a tilted handheld
    scanner in a room whose floor is a small share of its points)."""
    if boot.unlevelled is not None:
        source, target, sensor_origin = boot.unlevelled
        return run_bootstrap(source, target, dataclasses.replace(cfg, tilt_rule="lrf"), rng, sensor_origin), \
            "the clouds as given"
    if boot.region is not None:
        return whole_clouds(boot, cfg, rng), "the whole clouds"
    if boot.mode == "gravity" and boot.estimated["mode"]:
        return in_lrf_mode(boot), "the clouds in LRF mode"
    return None, ""


def first_assumption(boot: BootstrapEstimate) -> str:
    """What ``retry_estimate`` drops from ``boot``, in words for the result's note."""
    if boot.levelling is not None:
        return "the levelled clouds"
    if boot.region is not None:
        return "the overlap region"
    return "gravity mode"


def in_lrf_mode(boot: BootstrapEstimate) -> BootstrapEstimate:
    """The same estimate in LRF mode (mode A): voxel, radii and clouds do not depend on the mode."""
    return dataclasses.replace(boot, mode="lrf", notes=boot.notes + (
        "gravity mode gave no pose judged a success: solved again in LRF mode",))


def whole_clouds(boot: BootstrapEstimate, cfg: BootstrapConfig, rng: np.random.Generator) -> BootstrapEstimate:
    """The same estimate with no overlap region: keypoints anywhere, radii from the whole denser cloud
    (the reference). ``boot`` itself when it has no region. Draws: the FPS start of the radius queries."""
    if boot.region is None:
        return boot
    if not boot.estimated["radii"]:
        radii, density_reference, notes = tuple(boot.radii.values()), boot.density_reference, []
    else:
        radii, density_reference, notes = pair_radii(boot.source_down, boot.target_down, None, cfg, boot.radius_cap, rng)
    dropped = {boot.region.describe(), *boot.radius_notes}
    kept = tuple(n for n in boot.notes if n not in dropped)
    return dataclasses.replace(boot, radii=dict(zip(SCALE_NAMES, (float(r) for r in radii))),
                               density_reference=density_reference, region=None, notes=kept + tuple(notes),
                               radius_notes=tuple(notes))
