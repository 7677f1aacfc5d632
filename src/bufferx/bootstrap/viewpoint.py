"""Where a scanner stood, and the region two co-located scans can share ([ours], docs/ALGORITHM.md sections 1.3 and 1.4)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import BootstrapConfig
from ..errors import ConfigError
from ..geometry import bounds, in_frame
from .shape import Role, positive_finite

REACH_QUANTILE = 0.99  # a cloud's reach: this quantile of its downsampled points' distances from its viewpoint
VIEWPOINT_CELL_FRACTION = 0.05  # viewpoint cells: this share of the bounding-box diagonal (at most 21 a side)
VIEWPOINT_CELLS = 5  # the viewpoint: the median of the raw points in this many densest cells
VIEWPOINT_MIN_SHARE = 0.25  # a scanner's cloud: its densest cells hold at least this share of the points


def estimate_viewpoint(points: np.ndarray, frame: tuple[np.ndarray, np.ndarray] | None = None,
                       local: np.ndarray | None = None) -> np.ndarray | None:
    """Where a scanning sensor stood, from its raw points alone: (N, 3) -> (3,), or None for a cloud of
    even density (no single scanner: fused RGB-D, CAD, an object merged from views).

    A scanner's returns thin out with range (about 1 / r^2), so its raw points are densest next to it: the
    median of the points in the ``VIEWPOINT_CELLS`` fullest cells of a grid of ``VIEWPOINT_CELL_FRACTION`` x
    the bounding-box diagonal, when those cells hold at least ``VIEWPOINT_MIN_SHARE`` of the points. Reads no
    frame origin, so it moves with the cloud (any pose). Measured on the 25 shared clouds: the 14 LiDAR scans'
    densest 5 cells hold 41-73 % of their points and the estimate (canonical frame) lies 0.25-4.1 m from the
    sensor; the bunny, CAD and RGB-D clouds' hold 5-7 %. frame: (centre, axes) to lay
    the grid out in (``geometry.canonical_frame``: the estimate then moves with the cloud exactly); None: the
    input axes. local: the points already in that frame (``geometry.in_frame``), when the caller has them.
    """
    points = np.asarray(points, dtype=np.float64)
    if local is None:
        local = points if frame is None else in_frame(points, frame)
    low, high = bounds(local)
    diagonal = float(np.linalg.norm(high - low))
    if not diagonal > 0.0:
        return None
    keys = np.floor((local - low) / (VIEWPOINT_CELL_FRACTION * diagonal)).astype(np.int64)
    cell = (keys[:, 0] * 32 + keys[:, 1]) * 32 + keys[:, 2]  # cells per axis <= 1 / fraction + 1 = 21
    counts = np.bincount(cell, minlength=32**3)
    densest = np.argsort(-counts, kind="stable")[:VIEWPOINT_CELLS]
    if counts[densest].sum() < VIEWPOINT_MIN_SHARE * len(points):
        return None
    chosen = np.zeros(len(counts), dtype=bool)
    chosen[densest] = True  # a table lookup: np.isin sorts all N cell ids
    median = np.median(local[chosen[cell]], axis=0)  # per axis of the grid's frame, so it moves too
    return median if frame is None else frame[0] + frame[1] @ median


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
        # lengths of the working frame, which is in metres (inputs.PreparedPair)
        return (f"overlap region: the {self.far_role} reaches {self.reach[self.far_role]:.3g} m from its viewpoint, "
                f"the {self.near_role} {self.reach[self.near_role]:.3g} m, so the {self.far_role}'s keypoints and "
                f"the patch radii come from its points within {self.radius:.3g} m of its viewpoint "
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
        if positive_finite(getattr(cfg, name), f"bootstrap.{name}") < 1.0:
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

