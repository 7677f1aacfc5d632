"""Voxel downsampling and farthest point sampling (docs/ALGORITHM.md sections 1.1 and 2).

Both are deterministic: the voxel centroids come out sorted by voxel key, and FPS
draws its start from an explicit ``numpy.random.Generator``.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import PointCloudError
from .geometry import bounds, in_frame
from .kernels import farthest_points, hash_grid, voxel_group_sums

# floor(p / v) must fit in int64 with room for the key arithmetic below.
_MAX_VOXEL_INDEX = 2.0**61


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"{name}: expected an (N, 3) array, got shape {points.shape}")
    return points


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates floor(p / v): (N, 3) float -> (N, 3) int64."""
    scaled = np.floor(points / voxel_size)
    if scaled.size and not np.all(np.abs(scaled) < _MAX_VOXEL_INDEX):
        raise PointCloudError(
            f"voxel_downsample: voxel size {voxel_size:g} is too small for coordinates up to "
            f"{np.abs(points).max():g} (voxel indices overflow int64)"
        )
    return scaled.astype(np.int64)


def _packed_keys(keys: np.ndarray) -> np.ndarray | None:
    """(N, 3) int64 keys -> (N,) int64, one packed key per point in lexicographic (x, y, z) order, or None when
    the key ranges do not fit in 62 bits."""
    low, high = bounds(keys)
    shifted = keys - low
    extent = (high - low).astype(np.float64) + 1.0
    if extent[0] * extent[1] * extent[2] >= 2.0**62:
        return None
    ny, nz = int(extent[1]), int(extent[2])
    return (shifted[:, 0] * ny + shifted[:, 1]) * nz + shifted[:, 2]


def voxel_downsample(points: np.ndarray, voxel_size: float,
                     frame: tuple[np.ndarray, np.ndarray] | None = None, local: np.ndarray | None = None) -> np.ndarray:
    """Centroid of the points in each occupied voxel of edge ``voxel_size``.

    points (N, 3) float -> (K, 3) float64, K = occupied voxels, ordered by voxel key
    (x, then y, then z of floor(p / v)). Memory is O(N): no dense grid. frame: (centre (3,), axes (3, 3)) to lay
    the grid out in (``geometry.canonical_frame``: then a moved copy of the cloud gives the moved centroids, in
    the same order); None: the input axes from the origin. The centroids are means of the input coordinates.
    local (N, 3): the points already in the frame's coordinates, ``geometry.in_frame(points, frame)`` (the
    bootstrap computes them once for the grid and the viewpoint); None: computed here.
    """
    points = _as_points(points, "voxel_downsample points")
    if not (math.isfinite(voxel_size) and voxel_size > 0):
        raise PointCloudError(f"voxel_downsample: voxel size must be a positive finite number, got {voxel_size!r}")
    if len(points) == 0:
        return np.empty((0, 3))
    if not np.all(np.isfinite(points)):
        raise PointCloudError("voxel_downsample: points contain NaN or infinite coordinates")
    if local is None:
        local = points if frame is None else in_frame(points, frame)
    keys = voxel_keys(local, voxel_size)
    packed = _packed_keys(keys)
    if packed is not None:  # the common case: a hash pass, then only the distinct keys sorted
        distinct, sums, occupancy = voxel_group_sums(packed, np.ascontiguousarray(points))
        order = np.argsort(distinct)
        return sums[order] / occupancy[order, None]
    _, group = np.unique(keys, axis=0, return_inverse=True)  # lexicographic too
    group = group.reshape(-1)
    count = int(group.max()) + 1
    occupancy = np.bincount(group, minlength=count).astype(np.float64)
    sums = np.stack([np.bincount(group, weights=points[:, axis], minlength=count) for axis in range(3)], axis=1)
    return sums / occupancy[:, None]


def farthest_point_sampling(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Classic iterative FPS from a random start -> (min(k, N),) int64 indices, no repeats.

    Each step adds the point farthest from the points chosen so far (ties: lowest index;
    exact duplicates of chosen points come last, so indices never repeat).
    If N <= k all indices are returned in order (np.arange(N)) and ``rng`` is not used.

    Exact and fast (kernels.farthest_points): after a step only points closer to the new
    centre than the current maximum distance can change, and a hash grid finds them.
    """
    points = _as_points(points, "farthest_point_sampling points")
    if k < 0:
        raise PointCloudError(f"farthest_point_sampling: k must be >= 0, got {k}")
    n = len(points)
    if n <= k:
        return np.arange(n, dtype=np.int64)
    if k == 0:
        return np.empty(0, dtype=np.int64)
    start = int(rng.integers(n))
    points = np.ascontiguousarray(points)
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    # about (N / 4)^(2/3) occupied cells on a surface, N / 4 in a volume
    grid = hash_grid(points, max(diagonal / np.cbrt(n / 4.0), 1e-300))
    return farthest_points(points, int(k), start, grid.order, grid.keys, grid.starts, grid.low, grid.dims, grid.cell_size)
