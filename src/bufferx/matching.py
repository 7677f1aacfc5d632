"""Mutual nearest-neighbour matching of descriptors (docs/ALGORITHM.md section 5.1).

Euclidean distance between descriptors, no ratio test. The distance matrix is
built in row blocks so memory stays bounded (about ``_BLOCK_BYTES``) for tens of
thousands of descriptors per side.
"""
from __future__ import annotations

import numpy as np

from .errors import PointCloudError

_BLOCK_BYTES = 64 * 2**20  # size of one block of the (M, K) distance matrix


def mutual_nearest_neighbours(desc_source: np.ndarray, desc_target: np.ndarray) -> np.ndarray:
    """Index pairs [i_source, j_target] that are each other's nearest neighbour.

    desc_source (M, D), desc_target (K, D): descriptors (unit vectors in the
    pipeline, but any finite vectors work: the full squared distance is used).
    Returns (L, 2) int64, sorted by source index; (0, 2) when either side is empty.
    Ties go to the lowest index on both sides, so the result is deterministic.
    """
    a = _as_descriptors(desc_source, "desc_source")
    b = _as_descriptors(desc_target, "desc_target")
    if a.shape[1] != b.shape[1]:
        raise PointCloudError(
            f"desc_source has {a.shape[1]} channels but desc_target has {b.shape[1]}; they must match"
        )
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)

    dtype = np.result_type(a.dtype, b.dtype, np.float32)
    a, b = a.astype(dtype, copy=False), b.astype(dtype, copy=False)
    sq_a = np.einsum("md,md->m", a, a)
    sq_b = np.einsum("kd,kd->k", b, b)

    nn_of_source = np.empty(len(a), dtype=np.int64)
    best_dist_of_target = np.full(len(b), np.inf, dtype=dtype)
    nn_of_target = np.zeros(len(b), dtype=np.int64)
    rows = max(1, _BLOCK_BYTES // (len(b) * np.dtype(dtype).itemsize))
    for start in range(0, len(a), rows):
        stop = min(start + rows, len(a))
        # squared distances of this block of source rows to every target (rows, K)
        dist = sq_a[start:stop, None] + sq_b[None, :] - 2.0 * (a[start:stop] @ b.T)
        nn_of_source[start:stop] = np.argmin(dist, axis=1)  # first minimum: lowest target index
        block_best = np.argmin(dist, axis=0)
        block_dist = dist[block_best, np.arange(len(b))]
        # strict <: an earlier block (lower source index) keeps a tie
        better = block_dist < best_dist_of_target
        best_dist_of_target[better] = block_dist[better]
        nn_of_target[better] = block_best[better] + start

    source_index = np.arange(len(a), dtype=np.int64)
    mutual = nn_of_target[nn_of_source] == source_index
    return np.stack([source_index[mutual], nn_of_source[mutual]], axis=1)


def _as_descriptors(desc, name: str) -> np.ndarray:
    """Any array-like (numpy, CPU torch) -> (N, D) float numpy array, checked."""
    if hasattr(desc, "detach"):  # torch tensor, possibly on a GPU
        desc = desc.detach().cpu().numpy()
    arr = np.asarray(desc)
    if arr.ndim != 2:
        raise PointCloudError(f"{name} must be a 2-D (N, D) array of descriptors, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if arr.size and not np.all(np.isfinite(arr)):
        raise PointCloudError(f"{name} contains non-finite values (NaN or inf)")
    return arr
