"""Global localisation without a prior: register a local submap against a much larger map.

The kidnapped-robot use of BUFFER-X: the map is cut into overlapping square tiles
in the horizontal plane (z is up, as in LiDAR maps), each a multiple of the
submap's horizontal diameter, so that one of them holds the whole place the
submap shows. The submap is registered against every tile that is not nearly
empty; the tile whose registration has the highest calibrated confidence wins (ties: more
inliers). Tiles are crops of
the map in the map frame, so the winner's ``T_target_source`` is ``T_map_submap``.

Sits on top of the pipeline (the algorithm never imports it).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..config import BufferXConfig, resolve_config
from ..errors import ConfigError, PointCloudError
from ..geometry import make_transform, transform_errors
from ..result import Refinement, RegistrationResult

__all__ = ["LocalizationResult", "TileOutcome", "localize", "plan_tiles", "submap_diameter", "tile_mask"]

# two tile poses closer than this (share of the tile size; degrees) describe the same place
_SAME_PLACE_SHARE = 0.25
_SAME_PLACE_DEGREES = 10.0


@dataclass(frozen=True)
class TileOutcome:
    """One tile: its centre (x, y) in the map frame, its points, and how the submap registered to it."""

    index: int
    center_xy: tuple[float, float]
    num_points: int
    skipped: str | None = None  # why the tile was not registered (nearly empty, same points as another)
    num_inliers: int = 0
    confidence: float = 0.0
    success: bool = False
    seconds: float = 0.0
    error: str | None = None
    T_map_submap: np.ndarray | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {"index": self.index, "center_xy": [float(v) for v in self.center_xy], "num_points": self.num_points,
               "skipped": self.skipped, "num_inliers": self.num_inliers, "confidence": float(self.confidence),
               "success": bool(self.success), "seconds": round(float(self.seconds), 3), "error": self.error}
        if self.T_map_submap is not None:
            out["T_map_submap"] = [[float(v) for v in row] for row in self.T_map_submap]
        return out


@dataclass(frozen=True)
class LocalizationResult:
    """What ``localize`` returns.

    ``T_map_submap`` (4, 4) maps submap points into the map frame. ``success`` / ``confidence`` /
    ``num_inliers``: the winning tile's registration (the one with the highest confidence; ties: more
    inliers). ``runner_up_confidence`` / ``runner_up_inliers``: the highest confidence / the most inliers
    of a tile whose pose puts the submap elsewhere (0 when every registered tile agrees); values close to
    the winner's mean the place is ambiguous. ``registration``: the winning tile's full result
    (its ``T_target_source`` is the global ``T_map_submap``, before any ``refine``).
    """

    T_map_submap: np.ndarray
    success: bool
    confidence: float
    num_inliers: int
    best_tile: int
    tile_center_xy: tuple[float, float]
    tile_size: float
    submap_diameter: float
    runner_up_inliers: int
    runner_up_confidence: float
    tiles: tuple[TileOutcome, ...]
    registration: RegistrationResult
    refinement: Refinement | None = None
    timings: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "T_map_submap": [[float(v) for v in row] for row in self.T_map_submap],
            "success": bool(self.success),
            "confidence": float(self.confidence),
            "num_inliers": int(self.num_inliers),
            "runner_up_inliers": int(self.runner_up_inliers),
            "runner_up_confidence": float(self.runner_up_confidence),
            "best_tile": int(self.best_tile),
            "tile_center_xy": [float(v) for v in self.tile_center_xy],
            "tile_size": float(self.tile_size),
            "submap_diameter": float(self.submap_diameter),
            "tiles": [tile.to_dict() for tile in self.tiles],
            "refinement": self.refinement.to_dict() if self.refinement is not None else None,
            "timings": {k: round(float(v), 6) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
            "registration": self.registration.to_dict(),
        }


# --------------------------------------------------------------------------- #
# tiling: pure functions
# --------------------------------------------------------------------------- #
def submap_diameter(points: np.ndarray, trim_percent: float = 0.5) -> float:
    """Horizontal diameter of a cloud (N, 3): the largest x-y distance between two of its points.

    Points beyond the ``trim_percent`` / ``100 - trim_percent`` percentiles in x or y are left out,
    so a few far stray returns do not inflate the tiles.
    """
    from scipy.spatial import ConvexHull, QhullError

    xy = np.asarray(points, dtype=np.float64)[:, :2]
    low, high = np.percentile(xy, [trim_percent, 100.0 - trim_percent], axis=0)
    xy = xy[np.all((xy >= low) & (xy <= high), axis=1)]
    try:
        rim = xy[ConvexHull(xy).vertices]  # the farthest pair lies on the hull: few points to compare
    except (QhullError, ValueError):  # collinear or too few points: the extent is the diameter
        return float(np.linalg.norm(high - low))
    return float(np.sqrt(((rim[:, None, :] - rim[None, :, :]) ** 2).sum(-1)).max())


def plan_tiles(map_points: np.ndarray, tile_size: float, overlap: float) -> list[tuple[float, float]]:
    """Tile centres (x, y) covering the map's x-y extent with squares of ``tile_size``.

    Neighbouring centres are at most ``tile_size * (1 - overlap)`` apart, so any square of side
    ``tile_size * overlap`` lies entirely in some tile; a map narrower than a tile gets one
    centre along that axis.
    """
    if not tile_size > 0:
        raise ConfigError(f"tile size must be positive, got {tile_size}")
    if not 0.0 <= overlap < 1.0:
        raise ConfigError(f"tile overlap must be in [0, 1), got {overlap}")
    xy = np.asarray(map_points)[:, :2]
    low, high = xy.min(axis=0), xy.max(axis=0)
    stride = tile_size * (1.0 - overlap)
    axes = []
    for lo, hi in zip(low, high):
        span = hi - lo - tile_size
        if span <= 0:
            axes.append(np.array([(lo + hi) / 2.0]))
            continue
        count = int(math.ceil(span / stride)) + 1
        axes.append(np.linspace(lo + tile_size / 2.0, hi - tile_size / 2.0, count))
    return [(float(x), float(y)) for y in axes[1] for x in axes[0]]


def tile_mask(map_points: np.ndarray, center_xy: tuple[float, float], tile_size: float) -> np.ndarray:
    """(N,) bool: the map points inside the square tile (all heights)."""
    xy = np.asarray(map_points)[:, :2]
    return np.all(np.abs(xy - np.asarray(center_xy)) <= tile_size / 2.0, axis=1)


# --------------------------------------------------------------------------- #
# the verb
# --------------------------------------------------------------------------- #
def localize(
    submap: Any,
    map: Any,  # noqa: A002 - the name the API documents: localize(submap, map)
    *,
    preset: str = "default",
    config: BufferXConfig | None = None,
    seed: int = 0,
    weights: str | None = None,
    device: str = "auto",
    tile_factor: float = 1.5,
    overlap: float = 0.5,
    min_tile_share: float = 0.1,
    refine: str | None = None,
    pipeline: Any = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> LocalizationResult:
    """Find ``T_map_submap`` (4, 4) for a submap somewhere in a large map, with no initial guess.

    submap, map: (N, >=3) arrays, torch tensors, open3d clouds or file paths, z up.
    ``tile_factor``: tile side = this x the submap's horizontal diameter; ``overlap``: share of a
    tile its neighbour covers (0.5: centres half a tile apart); ``min_tile_share``: tiles with
    fewer points than this share of the fullest tile are skipped. ``refine="icp"`` refines the
    winner only (Open3D, ``bufferx[open3d]``). ``pipeline``: a ready ``BufferX`` (or anything with
    ``register(source, target, seed=)``) instead of one built from preset/config/weights/device.
    ``progress(done, total, label)`` is called after each tile.
    """
    from ..inputs import as_points

    start = time.perf_counter()
    cfg = resolve_config(preset, config, refine=refine)
    if not tile_factor > 0:
        raise ConfigError(f"tile_factor must be positive, got {tile_factor}")
    warnings: list[str] = []
    submap_in = as_points(submap, name="submap", min_points=cfg.input.min_points)
    map_in = as_points(map, name="map", min_points=cfg.input.min_points)
    warnings += [*submap_in.warnings, *map_in.warnings]
    submap_points, map_points = submap_in.points, map_in.points

    diameter = submap_diameter(submap_points)
    if not diameter > 0:
        raise PointCloudError("submap: no horizontal extent (all points on one vertical line); z must be up")
    tile_size = tile_factor * diameter
    centers = plan_tiles(map_points, tile_size, overlap)
    masks = [tile_mask(map_points, c, tile_size) for c in centers]
    counts = [int(m.sum()) for m in masks]
    floor = max(cfg.input.min_points, int(min_tile_share * max(counts)))

    if pipeline is None:
        pipeline = _build_pipeline(cfg.replace(refine={"method": "none"}), weights, device)  # ICP: winner only

    # first decide which tiles to register, so the progress total is exact
    skip_reasons: dict[int, str] = {}
    seen_tiles: dict[bytes, int] = {}
    for k, (mask, count) in enumerate(zip(masks, counts)):
        identity = np.packbits(mask).tobytes()
        if count < floor:
            skip_reasons[k] = f"nearly empty ({count} < {floor} points)"
        elif identity in seen_tiles:  # a map narrower than the grid: neighbouring tiles can hold the same points
            skip_reasons[k] = f"same points as tile {seen_tiles[identity]}"
        else:
            seen_tiles[identity] = k
    total = len(centers) - len(skip_reasons)

    outcomes: list[TileOutcome] = []
    registrations: dict[int, RegistrationResult] = {}
    for k, (center, mask, count) in enumerate(zip(centers, masks, counts)):
        if k in skip_reasons:
            outcomes.append(TileOutcome(k, center, count, skipped=skip_reasons[k]))
            continue
        outcomes.append(_register_tile(pipeline, submap_points, map_points[mask], k, center, seed, registrations))
        if progress is not None:
            progress(len(registrations) + sum(o.error is not None for o in outcomes), total, f"tile {k}")

    ran = [o for o in outcomes if o.skipped is None and o.error is None]
    if not ran:
        errors = "; ".join(f"tile {o.index}: {o.error}" for o in outcomes if o.error) or "no tile had enough points"
        raise PointCloudError(f"localize: the submap could not be registered against any map tile ({errors})")
    # the calibrated confidence is comparable across tiles (inlier counts grow with a tile's points)
    best = max(ran, key=lambda o: (o.confidence, o.num_inliers))
    elsewhere = [o for o in ran if o.index != best.index
                 and not _same_place(o.T_map_submap, best.T_map_submap, tile_size)]
    runner_up = max((o.num_inliers for o in elsewhere), default=0)
    runner_up_confidence = max((o.confidence for o in elsewhere), default=0.0)
    registration = registrations[best.index]
    T_map_submap = np.asarray(best.T_map_submap, dtype=np.float64)

    refinement = None
    timings = {"tiles": float(sum(o.seconds for o in ran))}
    if cfg.refine.method != "none":
        t_refine = time.perf_counter()
        T_map_submap, refinement, refine_warnings = _refine_winner(
            submap_points, map_points[masks[best.index]], T_map_submap, registration.voxel_size, cfg)
        warnings += refine_warnings
        timings["refine"] = time.perf_counter() - t_refine
    timings["total"] = time.perf_counter() - start
    return LocalizationResult(
        T_map_submap=T_map_submap,
        success=bool(best.success),
        confidence=float(best.confidence),
        num_inliers=int(best.num_inliers),
        best_tile=best.index,
        tile_center_xy=best.center_xy,
        tile_size=float(tile_size),
        submap_diameter=diameter,
        runner_up_inliers=int(runner_up),
        runner_up_confidence=float(runner_up_confidence),
        tiles=tuple(outcomes),
        registration=registration,
        refinement=refinement,
        timings=timings,
        warnings=tuple(warnings) + tuple(registration.warnings),
    )


def _build_pipeline(cfg: BufferXConfig, weights: str | None, device: str):
    from ..pipeline import BufferX

    if cfg.scale != "fixed":  # the map and the submap share one metric scale; the search composes rigid poses
        raise ConfigError(f"localize needs config.scale = 'fixed', got {cfg.scale!r}; register a pair of unknown "
                          "scale with bufferx register --scale estimate")

    return BufferX(resolve_config(config=cfg, weights=weights, device=device)).load()


def _register_tile(pipeline, submap_points, tile_points, index, center, seed, registrations) -> TileOutcome:
    """Register the submap (source) to one tile (target) -> TileOutcome; an error is recorded, not raised.

    The tile goes in with its origin moved to the tile centre (x, y; z kept): the pipeline takes each
    cloud's origin as its sensor position, and the tile centre is a better guess for that than the
    map's origin, which may lie far outside the tile.
    """
    import dataclasses

    from ..errors import BufferXError

    shift = np.array([center[0], center[1], 0.0])
    start = time.perf_counter()
    try:
        result = pipeline.register(submap_points, tile_points - shift, seed=seed)
    except BufferXError as exc:  # e.g. a degenerate tile (a flat patch of ground): the other tiles still count
        return TileOutcome(index, center, len(tile_points), seconds=time.perf_counter() - start, error=str(exc))
    T_map_submap = np.array(result.T_target_source, dtype=np.float64)
    T_map_submap[:3, 3] += shift  # x_map = x_tile + shift
    registrations[index] = dataclasses.replace(result, T_target_source=T_map_submap)
    return TileOutcome(index, center, len(tile_points), num_inliers=int(result.num_inliers),
                       confidence=float(result.confidence), success=bool(result.success),
                       seconds=time.perf_counter() - start, T_map_submap=T_map_submap)


def _same_place(T_a: np.ndarray, T_b: np.ndarray, tile_size: float) -> bool:
    rte, rre = transform_errors(T_a, T_b)
    return rte < _SAME_PLACE_SHARE * tile_size and rre < _SAME_PLACE_DEGREES


def _refine_winner(submap_points, tile_points, T_map_submap, voxel, cfg: BufferXConfig):
    """ICP of the submap onto the winning tile at the registration's voxel size, in a frame centred on the tile."""
    from ..sampling import voxel_downsample
    from ..refinement import refine_icp

    center = tile_points.mean(axis=0)  # far-from-origin maps: fit near the origin, report in the map frame
    source = voxel_downsample(submap_points, voxel)
    target = voxel_downsample(tile_points - center, voxel)
    R = T_map_submap[:3, :3]
    T_local = make_transform(R, T_map_submap[:3, 3] - center)
    out = refine_icp(source, target, T_local, voxel, cfg.refine)
    R_out = out.T_target_source[:3, :3]
    T_refined = make_transform(R_out, out.T_target_source[:3, 3] + center)
    refinement = Refinement.of(out, method=cfg.refine.method, variant=cfg.refine.icp_variant,
                               T_target_source_global=np.asarray(T_map_submap, dtype=np.float64))
    return T_refined, refinement, list(out.warnings)
