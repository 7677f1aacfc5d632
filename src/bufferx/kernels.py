"""Compiled inner loops (numba) for the stages whose NumPy/PyTorch versions are loop-bound.

Why hand-written loops here and not a library call: the spherical binning ("the first 10
patch points within 0.8 / 3 of each of 420 cell centres") and the bounded random patch
gather have no equivalent in NumPy, SciPy, PyTorch or Open3D; their vectorised versions
spend most of their time building index lists. Measured on this project's 2-core CPU
(BENCHMARKS.md, "Speed"): binning 3,000 KITTI patches 4.1 s (vectorised PyTorch) ->
0.05 s here, with bit-identical output. The two grouping kernels (``voxel_group_sums``,
``nearest_positive_distances``) replace library calls for a measured reason, given in their docstrings:
NumPy's sort-based ``np.unique`` and a SciPy KD-tree do the job with the same results, 3-5x slower.

Every kernel is compiled on first use and cached on disk (``cache=True``), so only the
first run on a machine pays the compile time (10-20 s on a 2-core AVX2 CPU, BENCHMARKS.md
"First call"); later runs load them from the cache. The cache goes where numba puts
it: ``__pycache__`` beside this file, else numba's per-user cache folder, or ``NUMBA_CACHE_DIR``
when set; when none of them is writable (a read-only install and home), a folder in the temp
directory.
A background warm-up thread was tried and not kept: on 2 loaded cores it saved 0-2 s of a 20 s cold
first call, within noise (BENCHMARKS.md "First call").
"""
from __future__ import annotations

import math
import os
import tempfile
from typing import NamedTuple

import numba
import numpy as np

from .geometry import bounds

# OpenMP first: numba's default tries TBB first and warns when the installed TBB is too old
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


def _can_cache() -> bool:
    """Whether numba finds a writable cache location for this file (its own check, no compile)."""
    def probe():  # pragma: no cover - never called, only decorated
        return 0

    try:
        numba.njit(cache=True)(probe)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return False
    return True


def _cache_option() -> bool:
    if _can_cache():
        return True
    numba.config.CACHE_DIR = os.path.join(tempfile.gettempdir(), "bufferx-numba-cache")
    return _can_cache()  # else compile on every run rather than fail on import


_JIT = dict(cache=_cache_option(), nogil=True)


class HashGrid(NamedTuple):
    """Points bucketed by a grid of edge ``cell_size``: order (N,) sorts them by packed cell key,
    keys (K,) the sorted distinct keys, starts (K + 1,) their ranges in order; low (3,) / dims (3,)
    the grid's first cell index and size per axis."""

    order: np.ndarray
    keys: np.ndarray
    starts: np.ndarray
    low: np.ndarray
    dims: np.ndarray
    cell_size: float


def hash_grid(points: np.ndarray, radius: float) -> HashGrid:
    """Bucket (N, 3) points for ball queries of ``radius``: a ball then spans at most 3 x 3 x 3 cells.

    The cell edge grows above the radius when the grid would need more cells than int64 keys
    (or the points) warrant; a ball still spans at most 3 cells per axis.
    """
    low_xyz, high_xyz = bounds(points)
    cell_size = float(radius)
    # keep the packed key below 2^62 and the grid no finer than the cloud needs
    while np.prod(np.floor(high_xyz / cell_size) - np.floor(low_xyz / cell_size) + 1.0) > min(2.0**62, 8.0 * len(points) + 27):
        cell_size *= 2.0
    cells = np.floor(points / cell_size).astype(np.int64)
    low, high = bounds(cells)
    dims = high - low + 1
    shifted = cells - low
    packed = (shifted[:, 0] * dims[1] + shifted[:, 1]) * dims[2] + shifted[:, 2]
    order = np.argsort(packed, kind="stable")
    keys, starts = np.unique(packed[order], return_index=True)
    return HashGrid(order, keys, np.append(starts, len(points)).astype(np.int64), low, dims, cell_size)


@numba.njit(**_JIT)
def voxel_group_sums(packed, points):
    """Group points by packed voxel key in one pass: (keys (K,) int64 in order of first appearance, sums (K, 3)
    float64, counts (K,) float64). packed (N,) int64, points (N, 3) float64.

    Each group's sum adds its points in input order starting from 0.0, as ``np.bincount(group, weights)`` does,
    so the centroids match the sort-based grouping bit for bit; only the K distinct keys need sorting after it
    (a 300k-point cloud: 4 ms instead of 20 ms for ``np.unique(..., return_inverse=True)``).
    """
    n = len(packed)
    bits = 1
    while (1 << bits) < 2 * n:
        bits += 1
    size = 1 << bits
    mask = size - 1
    shift = np.uint64(64 - bits)
    slot_key = np.empty(size, np.int64)
    slot_group = np.full(size, -1, np.int64)
    group = np.empty(n, np.int64)
    keys = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        key = packed[i]
        slot = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift)
        while slot_group[slot] >= 0 and slot_key[slot] != key:
            slot = (slot + 1) & mask
        if slot_group[slot] < 0:
            slot_group[slot] = count
            slot_key[slot] = key
            keys[count] = key
            count += 1
        group[i] = slot_group[slot]
    sums = np.zeros((count, 3))
    counts = np.zeros(count)
    for i in range(n):
        g = group[i]
        sums[g, 0] += points[i, 0]
        sums[g, 1] += points[i, 1]
        sums[g, 2] += points[i, 2]
        counts[g] += 1.0
    return keys[:count].copy(), sums, counts


@numba.njit(inline="always")
def _cell_slot(key, slot_key, slot_used, mask, shift):
    """The open-addressed table's slot of ``key``: where it is, or the free slot it would take."""
    slot = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift)
    while slot_used[slot] and slot_key[slot] != key:
        slot = (slot + 1) & mask
    return slot


@numba.njit(**_JIT)
def nearest_positive_distances(points, queries, max_coincident, cell_size):
    """Per query (Q, 3), NaN where unsettled (below): the distance to its nearest point of points (N, 3) at a positive distance, or inf when
    ``max_coincident`` or more points coincide with it (a k-nearest query of k = max_coincident would see only
    copies of it). Exact whatever ``cell_size``; only the speed depends on it (a few points a cell is best).

    Only the grid cells next to a query are kept (3 x 3 x 3 around each, a small table that stays in cache):
    one pass over the points buckets those that fall in them, and each query reads its 27 cells. A query
    whose nearest positive distance exceeds ``cell_size`` is not settled by them (a point outside them may be
    nearer) and gets NaN: ask again for those with a larger cell.
    Distances are sqrt(dx^2 + dy^2 + dz^2), summed in that order as SciPy's KD-tree does.
    """
    n = len(points)
    low = np.empty(3)
    high = np.empty(3)
    for k in range(3):
        low[k] = points[0, k]
        high[k] = points[0, k]
    for i in range(n):
        for k in range(3):
            low[k] = min(low[k], points[i, k])
            high[k] = max(high[k], points[i, k])
    dims = np.empty(3, np.int64)
    for k in range(3):
        dims[k] = np.int64(math.floor((high[k] - low[k]) / cell_size)) + 1
    bits = 1
    while (1 << bits) < 2 * 27 * len(queries) + 2:
        bits += 1
    size = 1 << bits
    mask = size - 1
    shift = np.uint64(64 - bits)
    slot_key = np.empty(size, np.int64)
    slot_used = np.zeros(size, np.bool_)
    query_cell = np.empty((len(queries), 3), np.int64)
    for qi in range(len(queries)):
        for k in range(3):
            query_cell[qi, k] = min(max(np.int64(math.floor((queries[qi, k] - low[k]) / cell_size)), 0), dims[k] - 1)
        for ix in range(max(query_cell[qi, 0] - 1, 0), min(query_cell[qi, 0] + 2, dims[0])):
            for iy in range(max(query_cell[qi, 1] - 1, 0), min(query_cell[qi, 1] + 2, dims[1])):
                for iz in range(max(query_cell[qi, 2] - 1, 0), min(query_cell[qi, 2] + 2, dims[2])):
                    key = (ix * dims[1] + iy) * dims[2] + iz
                    slot = _cell_slot(key, slot_key, slot_used, mask, shift)
                    slot_used[slot] = True
                    slot_key[slot] = key
    counts = np.zeros(size + 1, np.int64)
    point_slot = np.full(n, -1, np.int64)
    for i in range(n):
        cx = min(np.int64((points[i, 0] - low[0]) / cell_size), dims[0] - 1)
        cy = min(np.int64((points[i, 1] - low[1]) / cell_size), dims[1] - 1)
        cz = min(np.int64((points[i, 2] - low[2]) / cell_size), dims[2] - 1)
        slot = _cell_slot((cx * dims[1] + cy) * dims[2] + cz, slot_key, slot_used, mask, shift)
        if slot_used[slot]:
            point_slot[i] = slot
            counts[slot + 1] += 1
    for slot in range(size):
        counts[slot + 1] += counts[slot]
    fill = counts[:-1].copy()
    members = np.empty(counts[size], np.int64)
    for i in range(n):
        slot = point_slot[i]
        if slot >= 0:
            members[fill[slot]] = i
            fill[slot] += 1
    out = np.empty(len(queries))
    for qi in range(len(queries)):
        qx, qy, qz = queries[qi, 0], queries[qi, 1], queries[qi, 2]
        best = np.inf
        coincident = 0
        for ix in range(max(query_cell[qi, 0] - 1, 0), min(query_cell[qi, 0] + 2, dims[0])):
            for iy in range(max(query_cell[qi, 1] - 1, 0), min(query_cell[qi, 1] + 2, dims[1])):
                for iz in range(max(query_cell[qi, 2] - 1, 0), min(query_cell[qi, 2] + 2, dims[2])):
                    slot = _cell_slot((ix * dims[1] + iy) * dims[2] + iz, slot_key, slot_used, mask, shift)
                    for m in range(counts[slot], counts[slot + 1]):
                        j = members[m]
                        dx = points[j, 0] - qx
                        dy = points[j, 1] - qy
                        dz = points[j, 2] - qz
                        d = math.sqrt(dx * dx + dy * dy + dz * dz)
                        if d > 0.0:
                            best = min(best, d)
                        else:
                            coincident += 1
        covers_all = True
        for k in range(3):
            covers_all = covers_all and query_cell[qi, k] <= 1 and query_cell[qi, k] >= dims[k] - 2
        if not (best <= cell_size or covers_all):  # a point outside the 27 cells may be nearer
            out[qi] = np.nan
            continue
        out[qi] = best if coincident < max_coincident else np.inf
    return out


@numba.njit(inline="always")
def _bin_one_patch(
    points, centres, cand_offsets, cand_cells, grid, grid_half, cell_radius_sq, samples_per_cell, num_azimuth,
    cos_table, sin_table, values, filled,
):
    """Bin one (P, 3) patch: values (C, S, 3) float32 and filled (C,) int32 (zero on entry).

    For each cell c (C = len(centres)), the first S points in patch order with
    |p - centre_c|^2 < cell_radius_sq, rotated by Rz(-j * 360 / num_azimuth) for the cell's
    azimuth bin j = c % num_azimuth. Candidate cells per voxel of a grid^3 grid over
    [-grid_half, grid_half]^3 come in CSR form (cand_offsets (grid^3 + 1,), cand_cells).
    """
    scale = grid / (2.0 * grid_half)
    open_cells = centres.shape[0]
    for k in range(points.shape[0]):
        if open_cells == 0:
            break
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        ix = int(np.floor((x + grid_half) * scale))
        iy = int(np.floor((y + grid_half) * scale))
        iz = int(np.floor((z + grid_half) * scale))
        if ix < 0 or iy < 0 or iz < 0 or ix >= grid or iy >= grid or iz >= grid:
            continue  # outside the grid no cell can be reached
        voxel = (ix * grid + iy) * grid + iz
        for slot in range(cand_offsets[voxel], cand_offsets[voxel + 1]):
            c = cand_cells[slot]
            n = filled[c]
            if n >= samples_per_cell:
                continue
            dx = x - centres[c, 0]
            dy = y - centres[c, 1]
            dz = z - centres[c, 2]
            if dx * dx + dy * dy + dz * dz < cell_radius_sq:
                j = c % num_azimuth
                co, si = cos_table[j], sin_table[j]
                values[c, n, 0] = co * x - si * y
                values[c, n, 1] = si * x + co * y
                values[c, n, 2] = z
                filled[c] = n + 1
                if n + 1 == samples_per_cell:
                    open_cells -= 1


@numba.njit(parallel=True, **_JIT)
def bin_patches(
    patches, centres, cand_offsets, cand_cells, grid, grid_half, cell_radius_sq, samples_per_cell, num_azimuth,
    cos_table, sin_table, out,
) -> None:
    """Spherical binning (see _bin_one_patch), in place: patches (M, P, 3) float64 -> out (M, 3, C, S)
    float32, zeros in the empty slots."""
    num_cells = centres.shape[0]
    for patch in numba.prange(patches.shape[0]):
        values = np.zeros((num_cells, samples_per_cell, 3), dtype=np.float32)
        filled = np.zeros(num_cells, dtype=np.int32)
        _bin_one_patch(patches[patch], centres, cand_offsets, cand_cells, grid, grid_half, cell_radius_sq,
                       samples_per_cell, num_azimuth, cos_table, sin_table, values, filled)
        for c in range(num_cells):
            for n in range(filled[c]):
                for axis in range(3):
                    out[patch, axis, c, n] = values[c, n, axis]


@numba.njit(parallel=True, **_JIT)
def bin_point_features(
    patches, centres, cand_offsets, cand_cells, grid, grid_half, cell_radius_sq, samples_per_cell, num_azimuth,
    cos_table, sin_table, weight, bias, out,
) -> None:
    """Binning fused with Mini-SpinNet's point layer, in place: patches (M, P, 3) float64 ->
    out (M, C, F) float32 = ReLU(max over the cell's S slots of weight @ value + bias).

    weight (F, 3) / bias (F,) are the 1x1 convolution with its BatchNorm folded in. An empty
    slot holds the zero vector, whose pre-bias response is 0: it joins the max whenever a cell
    has fewer than S members. Equal to binning and then the layer (ReLU after the max: ReLU is
    monotonic), without the (M, 3, C, S) grid in memory.
    """
    num_cells = centres.shape[0]
    features = weight.shape[0]
    weight_t = np.ascontiguousarray(weight.T)  # (3, F): the inner loop over F is contiguous and vectorises
    for patch in numba.prange(patches.shape[0]):
        values = np.empty((num_cells, samples_per_cell, 3), dtype=np.float32)  # only filled slots are read
        filled = np.zeros(num_cells, dtype=np.int32)
        best = np.empty(features, dtype=np.float32)
        _bin_one_patch(patches[patch], centres, cand_offsets, cand_cells, grid, grid_half, cell_radius_sq,
                       samples_per_cell, num_azimuth, cos_table, sin_table, values, filled)
        for c in range(num_cells):
            n = filled[c]
            start = np.float32(0.0) if n < samples_per_cell else np.float32(-np.inf)
            for f in range(features):
                best[f] = start
            for slot in range(n):
                v0, v1, v2 = values[c, slot, 0], values[c, slot, 1], values[c, slot, 2]
                for f in range(features):
                    response = weight_t[0, f] * v0 + weight_t[1, f] * v1 + weight_t[2, f] * v2
                    if response > best[f]:
                        best[f] = response
            for f in range(features):
                value = best[f] + bias[f]
                out[patch, c, f] = value if value > 0 else np.float32(0.0)


@numba.njit(inline="always")
def _splitmix64(state: np.uint64) -> tuple[np.uint64, np.uint64]:
    """One step of splitmix64: (new state, 64 random bits). Hashing (keypoint seed, point index) keeps the
    parallel gather deterministic whatever the thread count and the grid."""
    state = state + np.uint64(0x9E3779B97F4A7C15)
    z = state
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return state, z ^ (z >> np.uint64(31))


@numba.njit(inline="always")
def _ball_cells(q, cell_size, cell_low, cell_dims, cell_keys, out):
    """The slots (into cell_keys) of the occupied cells among the 3 x 3 x 3 around point q -> how many."""
    cx = int(np.floor(q[0] / cell_size))
    cy = int(np.floor(q[1] / cell_size))
    cz = int(np.floor(q[2] / cell_size))
    found = 0
    for ix in range(cx - 1, cx + 2):
        sx = ix - cell_low[0]
        if sx < 0 or sx >= cell_dims[0]:
            continue
        for iy in range(cy - 1, cy + 2):
            sy = iy - cell_low[1]
            if sy < 0 or sy >= cell_dims[1]:
                continue
            for iz in range(cz - 1, cz + 2):
                sz = iz - cell_low[2]
                if sz < 0 or sz >= cell_dims[2]:
                    continue
                key = (sx * cell_dims[1] + sy) * cell_dims[2] + sz
                slot = np.searchsorted(cell_keys, key)
                if slot < cell_keys.shape[0] and cell_keys[slot] == key:
                    out[found] = slot
                    found += 1
    return found


@numba.njit(parallel=True, **_JIT)
def gather_ball_samples(
    points: np.ndarray,
    order: np.ndarray,
    cell_keys: np.ndarray,
    cell_starts: np.ndarray,
    cell_low: np.ndarray,
    cell_dims: np.ndarray,
    cell_size: float,
    keypoints: np.ndarray,
    radius: float,
    seeds: np.ndarray,
    offsets: np.ndarray,
    counts: np.ndarray,
) -> None:
    """Random bounded ball neighbourhoods, in place (see patches.gather_patches_with_counts).

    points (N, 3) float64 hashed into a grid of edge ``cell_size`` >= radius: ``order`` (N,)
    sorts the points by packed cell key, ``cell_keys`` (K,) are the sorted distinct keys and
    ``cell_starts`` (K + 1,) their ranges in ``order``; key = ((ix - lx) * dy + (iy - ly)) * dz + (iz - lz)
    with (lx, ly, lz) = cell_low and (dx, dy, dz) = cell_dims. For keypoint m, every point with
    0 < |p - k_m| < radius is a member; a uniformly random min(count, P - 1) of them, in random
    order, go to offsets[m, :len] as (p - k_m) / radius. offsets (M, P, 3) must be zero on entry; counts (M,)
    receives the member counts.

    The draw gives each point a priority that is a hash of (seeds[m], its index) and keeps the members of
    lowest priority, in priority order (a bottom-k sample): it depends on which points are members and on
    their indices, not on the order the grid walk visits them in, so a moved copy of the cloud (whose grid
    cells are others) gets the same patch (docs/ALGORITHM.md section 1.7).
    """
    m = keypoints.shape[0]
    keep = offsets.shape[1] - 1
    radius_sq = radius * radius
    for row in numba.prange(m):
        kx, ky, kz = keypoints[row, 0], keypoints[row, 1], keypoints[row, 2]
        seed = np.uint64(seeds[row])
        heap_priority = np.empty(max(keep, 1), dtype=np.uint64)  # a max-heap of the lowest priorities so far
        heap_index = np.empty(max(keep, 1), dtype=np.int64)
        size = 0
        seen = 0
        slots = np.empty(27, dtype=np.int64)
        found = _ball_cells(keypoints[row], cell_size, cell_low, cell_dims, cell_keys, slots)
        for s in range(found):
            slot = slots[s]
            for at in range(cell_starts[slot], cell_starts[slot + 1]):
                index = order[at]
                dx = points[index, 0] - kx
                dy = points[index, 1] - ky
                dz = points[index, 2] - kz
                d_sq = dx * dx + dy * dy + dz * dz
                if d_sq >= radius_sq or d_sq == 0.0:
                    continue
                seen += 1
                if keep == 0:
                    continue
                _, priority = _splitmix64(seed ^ (np.uint64(index) * np.uint64(0xD1B54A32D192ED03)))
                if size < keep:  # push, sift up
                    j = size
                    size += 1
                    while j > 0:
                        parent = (j - 1) // 2
                        if heap_priority[parent] >= priority:
                            break
                        heap_priority[j], heap_index[j] = heap_priority[parent], heap_index[parent]
                        j = parent
                    heap_priority[j], heap_index[j] = priority, index
                elif priority < heap_priority[0]:  # replace the largest, sift down
                    j = 0
                    while True:
                        child = 2 * j + 1
                        if child >= size:
                            break
                        if child + 1 < size and heap_priority[child + 1] > heap_priority[child]:
                            child += 1
                        if heap_priority[child] <= priority:
                            break
                        heap_priority[j], heap_index[j] = heap_priority[child], heap_index[child]
                        j = child
                    heap_priority[j], heap_index[j] = priority, index
        counts[row] = seen
        ranked = np.argsort(heap_priority[:size])
        for i in range(size):
            index = heap_index[ranked[i]]
            offsets[row, i, 0] = (points[index, 0] - kx) / radius
            offsets[row, i, 1] = (points[index, 1] - ky) / radius
            offsets[row, i, 2] = (points[index, 2] - kz) / radius



@numba.njit(**_JIT)
def _refresh_cell_max(nearest_sq, order, starts, cell, cell_max, cell_arg):
    """Maximum of nearest_sq over one cell's points, and the lowest point index that holds it."""
    best, arg = -np.inf, -1
    for at in range(starts[cell], starts[cell + 1]):
        i = order[at]
        v = nearest_sq[i]
        if v > best or (v == best and i < arg):
            best, arg = v, i
    cell_max[cell], cell_arg[cell] = best, arg


@numba.njit(**_JIT)
def farthest_points(
    points: np.ndarray,
    k: int,
    start: int,
    order: np.ndarray,
    cell_keys: np.ndarray,
    cell_starts: np.ndarray,
    cell_low: np.ndarray,
    cell_dims: np.ndarray,
    cell_size: float,
) -> np.ndarray:
    """Classic FPS -> (k,) int64 indices, exactly: each step adds the point farthest from those
    chosen (ties: the lowest index); chosen points get distance -1, so duplicates of them never
    bring an index back.

    Fast because after a step only points closer to the new centre than the current maximum
    distance can change: those are found through the hash grid (``order``, ``cell_keys``,
    ``cell_starts``, ``cell_low``, ``cell_dims``, ``cell_size``, as in gather_ball_samples), and
    the argmax runs over per-cell maxima instead of all N points.
    """
    n = points.shape[0]
    num_cells = cell_keys.shape[0]
    nearest_sq = np.full(n, np.inf)
    cell_of = np.empty(n, dtype=np.int64)
    for cell in range(num_cells):
        for at in range(cell_starts[cell], cell_starts[cell + 1]):
            cell_of[order[at]] = cell
    cell_max = np.full(num_cells, np.inf)
    cell_arg = np.empty(num_cells, dtype=np.int64)
    for cell in range(num_cells):
        cell_arg[cell] = order[cell_starts[cell]]  # every point is at +inf: the lowest index wins
        for at in range(cell_starts[cell], cell_starts[cell + 1]):
            cell_arg[cell] = min(cell_arg[cell], order[at])
    chosen = np.empty(k, dtype=np.int64)
    current = start
    max_sq = np.inf
    for step in range(k):
        chosen[step] = current
        cx, cy, cz = points[current, 0], points[current, 1], points[current, 2]
        reach = int(np.ceil(np.sqrt(max_sq) / cell_size)) if np.isfinite(max_sq) else cell_dims.max()
        span = 2 * reach + 1
        if span * span * span >= num_cells:  # the ball covers most of the grid: one pass over all
            for i in range(n):
                d = (points[i, 0] - cx) ** 2 + (points[i, 1] - cy) ** 2 + (points[i, 2] - cz) ** 2
                if d < nearest_sq[i]:
                    nearest_sq[i] = d
            nearest_sq[current] = -1.0
            for cell in range(num_cells):
                _refresh_cell_max(nearest_sq, order, cell_starts, cell, cell_max, cell_arg)
        else:
            gx = int(np.floor(cx / cell_size)) - cell_low[0]
            gy = int(np.floor(cy / cell_size)) - cell_low[1]
            gz = int(np.floor(cz / cell_size)) - cell_low[2]
            for sx in range(max(0, gx - reach), min(cell_dims[0], gx + reach + 1)):
                for sy in range(max(0, gy - reach), min(cell_dims[1], gy + reach + 1)):
                    for sz in range(max(0, gz - reach), min(cell_dims[2], gz + reach + 1)):
                        key = (sx * cell_dims[1] + sy) * cell_dims[2] + sz
                        cell = np.searchsorted(cell_keys, key)
                        if cell >= num_cells or cell_keys[cell] != key:
                            continue
                        changed = False
                        for at in range(cell_starts[cell], cell_starts[cell + 1]):
                            i = order[at]
                            d = (points[i, 0] - cx) ** 2 + (points[i, 1] - cy) ** 2 + (points[i, 2] - cz) ** 2
                            if d < nearest_sq[i]:
                                nearest_sq[i] = d
                                changed = True
                        if changed:
                            _refresh_cell_max(nearest_sq, order, cell_starts, cell, cell_max, cell_arg)
            nearest_sq[current] = -1.0
            _refresh_cell_max(nearest_sq, order, cell_starts, cell_of[current], cell_max, cell_arg)
        best_cell = 0
        for cell in range(1, num_cells):
            if cell_max[cell] > cell_max[best_cell] or (
                cell_max[cell] == cell_max[best_cell] and cell_arg[cell] < cell_arg[best_cell]
            ):
                best_cell = cell
        current = cell_arg[best_cell]
        max_sq = cell_max[best_cell]
    return chosen


@numba.njit(parallel=True, **_JIT)
def pooled_distance_pass(
    points: np.ndarray,
    order: np.ndarray,
    cell_keys: np.ndarray,
    cell_starts: np.ndarray,
    cell_low: np.ndarray,
    cell_dims: np.ndarray,
    cell_size: float,
    queries: np.ndarray,
    max_sq: float,
    hist: np.ndarray,
    slot_of_bin: np.ndarray,
    start_of: np.ndarray,
    out: np.ndarray,
    fill: bool,
) -> None:
    """One pass over the squared query-point distances up to ``max_sq``, in place (patch_radii's quantile).

    points (N, 3) hashed as in ``gather_ball_samples`` with cell_size >= sqrt(max_sq); queries (Q, 3); hist
    (C, B) int64: the queries in C contiguous chunks, a distance d_sq in bin floor(d_sq / max_sq * B) (d_sq =
    max_sq in the last bin). ``fill`` False: count, hist zero on entry (row c counts chunk c's pairs). ``fill``
    True: hist is that count, and the values of the wanted bins go to ``out``: slot_of_bin (B,) is -1 for a
    bin not wanted, else its slot w, and start_of (C, W) where chunk c's values of slot w begin in ``out``.
    The two passes bin alike, so every wanted value lands in its reserved place.
    """
    num_chunks, num_bins = hist.shape
    q = queries.shape[0]
    scale = num_bins / max_sq
    for c in numba.prange(num_chunks):
        slots = np.empty(27, dtype=np.int64)
        fill_at = start_of[c].copy() if fill else start_of[0].copy()
        for row in range(c * q // num_chunks, (c + 1) * q // num_chunks):
            qx, qy, qz = queries[row, 0], queries[row, 1], queries[row, 2]
            found = _ball_cells(queries[row], cell_size, cell_low, cell_dims, cell_keys, slots)
            for s in range(found):
                slot = slots[s]
                for at in range(cell_starts[slot], cell_starts[slot + 1]):
                    index = order[at]
                    dx = qx - points[index, 0]
                    dy = qy - points[index, 1]
                    dz = qz - points[index, 2]
                    d_sq = dx * dx + dy * dy + dz * dz
                    if d_sq > max_sq:
                        continue
                    b = min(int(d_sq * scale), num_bins - 1)
                    if not fill:
                        hist[c, b] += 1
                    elif slot_of_bin[b] >= 0:
                        w = slot_of_bin[b]
                        out[fill_at[w]] = d_sq
                        fill_at[w] += 1
