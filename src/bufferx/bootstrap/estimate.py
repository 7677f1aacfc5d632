"""What the bootstrap decides for a pair (docs/ALGORITHM.md section 1): ``BootstrapEstimate``."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import BootstrapConfig
from ..errors import ConfigError
from .shape import CloudShape, Mode, Role
from .viewpoint import OverlapRegion


@dataclass(frozen=True, eq=False)
class BootstrapEstimate:
    """Everything docs/ALGORITHM.md section 1 decides for a pair.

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

    def view_point(self, role: Role, origin: np.ndarray, cfg: BootstrapConfig) -> np.ndarray:
        """Where ``role``'s sensor stood (working frame, (3,)), per ``bootstrap.viewpoint``: the sensor ``origin``,
        or the cloud's estimated viewpoint when it has one; without one, ``bootstrap.viewpoint_fallback``."""
        if cfg.viewpoint not in ("origin", "estimated"):
            raise ConfigError(f"bootstrap.viewpoint: {cfg.viewpoint!r} is not one of origin, estimated")
        if cfg.viewpoint_fallback not in ("origin", "centroid"):
            raise ConfigError(f"bootstrap.viewpoint_fallback: {cfg.viewpoint_fallback!r} is not one of origin, centroid")
        estimate = self.viewpoint.get(role)
        if cfg.viewpoint == "origin":  # the reference, for every cloud
            return origin
        if estimate is not None:
            return estimate
        if cfg.viewpoint_fallback == "centroid":
            return (self.source_down if role == "source" else self.target_down).mean(axis=0)
        return origin
