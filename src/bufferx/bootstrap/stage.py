"""The bootstrap stage for a pair (docs/ALGORITHM.md section 1): shapes, voxel size, downsampled
clouds, up directions and mode, levelling, view points and overlap region, radii.

Everything is estimated from the two clouds alone, in their own units; values pinned in
``BootstrapConfig`` are used as given (and reported as pinned). Warnings are for what the user can
fix; what the rules decided on their own (a radius capped, a share of a tiny cloud rounded up) goes
to ``BootstrapEstimate.notes``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..config import SCALE_NAMES, BootstrapConfig
from ..errors import ConfigError
from ..geometry import canonical_frame, in_frame
from ..patch_radii import check_cloud
from ..sampling import voxel_downsample
from .estimate import BootstrapEstimate
from .gravity import (choose_mode, estimate_up, levelling_applies, levelling_motion, tilt_deg, up_disagreement_deg,
                      up_start, ups_decide)
from .radii import pair_radii, pinned_radii, radius_cap
from .shape import CloudShape, Mode, analyse_shape, positive_finite, reference_role, voxel_size_from_shape
from .viewpoint import estimate_viewpoint, overlap_region


@dataclass(frozen=True, eq=False)
class _Shapes:
    """The first half of the stage on one pair of clouds: what decides the voxel, the mode and levelling."""

    shapes: dict[str, CloudShape]
    reference: str
    voxel: float
    downs: dict[str, np.ndarray]
    disc_like: int
    ups: dict[str, np.ndarray]
    disagreement: float
    mode: Mode
    frames: dict[str, tuple[np.ndarray, np.ndarray]]  # per role: geometry.canonical_frame of its cloud
    local: dict[str, np.ndarray]  # per role: its cloud in that frame (geometry.in_frame), for the grid and viewpoint


def run_bootstrap(
    source: np.ndarray, target: np.ndarray, cfg: BootstrapConfig, rng: np.random.Generator,
    sensor_origin: np.ndarray | None = None,
) -> BootstrapEstimate:
    """docs/ALGORITHM.md section 1 for a pair: shapes, voxel size, downsampled clouds, overlap region, radii, mode.

    source (N, 3), target (M, 3) in the same units; sensor_origin (3,): where both frames' sensors sit
    (default: the working origin), the point a levelled cloud turns about (``bootstrap.tilt_rule``).
    Random draws, in order: source PCA sample, target PCA sample, FPS start of the radius queries (the
    overlap region and the up directions draw nothing); a levelled pair draws the two PCA samples again
    on the levelled clouds, before the radius queries.
    """
    sensor_origin = np.zeros(3) if sensor_origin is None else np.asarray(sensor_origin, dtype=np.float64)
    clouds = {"source": check_cloud(source, "source"), "target": check_cloud(target, "target")}
    pinned_voxel = None if cfg.voxel_size is None else positive_finite(cfg.voxel_size, "bootstrap.voxel_size")
    pinned = pinned_radii(cfg)
    if len(cfg.scale_shares_percent) != len(SCALE_NAMES):
        raise ConfigError(
            f"bootstrap.scale_shares_percent needs {len(SCALE_NAMES)} values, got {cfg.scale_shares_percent!r}"
        )
    first = _analyse(clouds, cfg, rng, pinned_voxel)
    if not levelling_applies(first.disc_like, first.downs, first.ups, first.mode, cfg):
        return _estimate(clouds, first, cfg, rng, pinned_voxel, pinned)
    # levelled, the clouds share +z as up; their smallest principal axis need not be it (a side scanner
    # sees more wall than ground), so mode B is pinned rather than tested again
    motions = {role: levelling_motion(first.ups[role], sensor_origin) for role in clouds}
    levelled = {role: points @ motions[role][:3, :3].T + motions[role][:3, 3] for role, points in clouds.items()}
    levelled_cfg = dataclasses.replace(cfg, tilt_rule="lrf", gravity_aligned=True)
    boot = _estimate(levelled, _analyse(levelled, levelled_cfg, rng, pinned_voxel), levelled_cfg, rng, pinned_voxel,
                     pinned)
    for motion in motions.values():
        motion.flags.writeable = False
    note = (f"each cloud levelled by its own up direction (source tilted {tilt_deg(first.ups['source']):.1f} deg, "
            f"target {tilt_deg(first.ups['target']):.1f} deg; bootstrap.tilt_rule = 'level'): solved in gravity mode")
    return dataclasses.replace(boot, levelling=motions, notes=(note,) + boot.notes,
                               estimated={**boot.estimated, "mode": True},
                               unlevelled=(clouds["source"], clouds["target"], sensor_origin))


def _analyse(clouds: dict[str, np.ndarray], cfg: BootstrapConfig, rng: np.random.Generator,
             pinned_voxel: float | None) -> _Shapes:
    """Shapes (draws: the source's then the target's PCA sample), voxel, downsampled clouds, ups and mode."""
    shapes = {role: analyse_shape(points, cfg.sample_ratio, rng, name=role) for role, points in clouds.items()}
    reference = reference_role(len(clouds["source"]), len(clouds["target"]))
    voxel = pinned_voxel if pinned_voxel is not None else voxel_size_from_shape(shapes[reference], cfg)
    # grids laid out in each cloud's own frame: how the cloud was placed does not change what they keep
    frames = {role: canonical_frame(points) for role, points in clouds.items()}
    local = {role: in_frame(points, frames[role]) for role, points in clouds.items()}
    downs = {role: voxel_downsample(points, voxel, frames[role], local[role]) for role, points in clouds.items()}
    # the up-direction guard of mode B: deterministic, no draws (the other stages' draws are unchanged)
    disc_like = sum(shape.is_disc_like(cfg.sphericity_threshold) for shape in shapes.values())
    ground_normals = ups_decide(disc_like, cfg)  # else the ups are only reported: the cheap start will do
    ups = {role: estimate_up(down, up_start(down, shapes[role], cfg, ground_normals), cfg.up_lowest_share)
           for role, down in downs.items()}
    disagreement = up_disagreement_deg(ups["source"], ups["target"])
    mode = choose_mode(shapes["source"], shapes["target"], cfg, disagreement)
    return _Shapes(shapes, reference, voxel, downs, disc_like, ups, disagreement, mode, frames, local)


def _estimate(clouds: dict[str, np.ndarray], first: _Shapes, cfg: BootstrapConfig, rng: np.random.Generator,
              pinned_voxel: float | None, pinned: tuple[float, ...] | None) -> BootstrapEstimate:
    """The second half: view points, overlap region, radii (draws: the FPS start of the radius queries)."""
    viewpoint = {role: estimate_viewpoint(points, first.frames[role], first.local[role])
                 for role, points in clouds.items()}
    for point in viewpoint.values():
        if point is not None:
            point.flags.writeable = False
    source_down, target_down = first.downs["source"], first.downs["target"]
    region = overlap_region(viewpoint, source_down, target_down, cfg)
    cap = radius_cap(cfg, first.voxel)
    radius_notes: list[str] = []
    if pinned is not None:
        radii, density_reference = pinned, reference_role(len(source_down), len(target_down))
    else:
        radii, density_reference, radius_notes = pair_radii(source_down, target_down, region, cfg, cap, rng)
    notes = ([region.describe()] if region is not None else []) + radius_notes
    if first.mode == "lrf" and choose_mode(first.shapes["source"], first.shapes["target"], cfg) == "gravity":
        notes.append(
            f"the clouds' up directions differ by {first.disagreement:.1f} deg (no yaw aligns them; limit "
            f"bootstrap.gravity_max_up_disagreement_deg = {cfg.gravity_max_up_disagreement_deg:g}): "
            f"solved in LRF mode, not gravity mode"
        )
    for up in first.ups.values():
        up.flags.writeable = False
    return BootstrapEstimate(
        voxel_size=float(first.voxel),
        radii=dict(zip(SCALE_NAMES, (float(r) for r in radii))),
        mode=first.mode,
        shapes=first.shapes,
        reference=first.reference,
        density_reference=density_reference,
        radius_cap=cap,
        source_down=source_down,
        target_down=target_down,
        warnings=(),  # nothing here the user must fix: the units are the input stage's check
        notes=tuple(notes),
        estimated={
            "voxel_size": pinned_voxel is None,
            "radii": pinned is None,
            "mode": cfg.gravity_aligned is None,
        },
        up=first.ups,
        up_disagreement_deg=float(first.disagreement),
        region=region,
        viewpoint=viewpoint,
        radius_notes=tuple(radius_notes),
    )
