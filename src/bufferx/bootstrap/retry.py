"""The second try of a pair whose pose is not judged a success (docs/ALGORITHM.md section 1.6):
the bootstrap without the assumption the first one made (levelling, the overlap region, or gravity mode)."""
from __future__ import annotations

import dataclasses

import numpy as np

from ..config import SCALE_NAMES, BootstrapConfig
from .estimate import BootstrapEstimate
from .radii import pair_radii
from .stage import run_bootstrap


@dataclasses.dataclass(frozen=True, eq=False)
class Retry:
    """The second try ``retry_estimate`` gives: the estimate to solve, the first try's assumption it drops and
    what it solves instead, both in words for the result's note ("the pose from the levelled clouds ... on the
    clouds as given")."""

    estimate: BootstrapEstimate
    dropped: str
    instead: str


def retry_estimate(boot: BootstrapEstimate, cfg: BootstrapConfig, rng: np.random.Generator) -> Retry | None:
    """What to solve when ``boot``'s pose is not judged a success, or None: the unlevelled pair (LRF mode) after a
    levelled one, the whole clouds after an overlap region, the same clouds in LRF mode after gravity mode the mode
    test chose (two ups that agree can both be wrong: a tilted handheld scanner in a room whose floor is a small
    share of its points)."""
    if boot.unlevelled is not None:
        source, target, sensor_origin = boot.unlevelled
        return Retry(run_bootstrap(source, target, dataclasses.replace(cfg, tilt_rule="lrf"), rng, sensor_origin),
                     "the levelled clouds", "the clouds as given")
    if boot.region is not None:
        return Retry(whole_clouds(boot, cfg, rng), "the overlap region", "the whole clouds")
    if boot.mode == "gravity" and boot.estimated["mode"]:
        return Retry(in_lrf_mode(boot), "gravity mode", "the clouds in LRF mode")
    return None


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
