"""Keypoint patches, their local reference frames and the spherical input grid
(ALGORITHM 3 and the input side of 4).

Shapes: M keypoints, P points per patch (512), 420 = 3 shells x 7 polar x 20 azimuth
cells, 10 samples per cell.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from .errors import PointCloudError
from .geometry import rotation_taking_to_z

NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH = 3, 7, 20
NUM_CELLS = NUM_SHELLS * NUM_POLAR * NUM_AZIMUTH  # 420
SAMPLES_PER_CELL = 10
CELL_RADIUS = 0.8 / NUM_SHELLS  # 0.2667: a point belongs to a cell when strictly closer than this
_KEYPOINT_CHUNK = 256  # keypoints per KD-tree ball query (bounds the neighbour lists in memory)
_BINNING_CHUNK = 128  # patches per binning block: ~2M member pairs for P = 512; 128 x 420 < 2^16


class Patches(NamedTuple):
    """offsets (M, P, 3): (p - keypoint) / radius, keypoint (offset 0) in the last slot and as padding;
    neighbour_counts (M,): cloud points strictly within the radius, the keypoint's own copy excluded,
    before the random cap to P - 1."""

    offsets: np.ndarray
    neighbour_counts: np.ndarray


def gather_patches_with_counts(
    points: np.ndarray, keypoints: np.ndarray, radius: float, points_per_patch: int, rng: np.random.Generator
) -> Patches:
    """Neighbourhoods of M keypoints in an (N, 3) cloud -> Patches (offsets (M, P, 3) float64).

    A neighbour is a point with |p - k| < radius (strict) and p != k: points that coincide
    with the keypoint (its own copy when it is a cloud point) carry offset 0, which is what
    the last slot and the padding hold already. The neighbours are put in a random order
    (a uniformly random P - 1 of them when there are more): later steps take points in
    patch order, so a fixed order would bias them towards low cloud indices.
    """
    points = np.asarray(points, dtype=np.float64)
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or keypoints.ndim != 2 or keypoints.shape[1] != 3:
        raise PointCloudError(
            f"gather_patches: expected (N, 3) points and (M, 3) keypoints, got {points.shape} and {keypoints.shape}"
        )
    if not (math.isfinite(radius) and radius > 0):
        raise PointCloudError(f"gather_patches: radius must be a positive finite number, got {radius!r}")
    if points_per_patch < 1:
        raise PointCloudError(f"gather_patches: points_per_patch must be >= 1, got {points_per_patch}")
    m = len(keypoints)
    offsets = np.zeros((m, points_per_patch, 3))
    counts = np.zeros(m, dtype=np.int64)
    if m == 0 or len(points) == 0:
        return Patches(offsets, counts)
    tree = cKDTree(points)
    keep = points_per_patch - 1
    for start in range(0, m, _KEYPOINT_CHUNK):
        chunk = keypoints[start : start + _KEYPOINT_CHUNK]
        # the tree's ball is closed (<=); the strict test below is on our own distances
        balls = tree.query_ball_point(chunk, radius, return_sorted=False)
        for row, (centre, candidates) in enumerate(zip(chunk, balls), start):
            d = points[np.asarray(candidates, dtype=np.int64)] - centre
            norm = np.linalg.norm(d, axis=1)
            d = d[(norm < radius) & (norm > 0.0)]
            counts[row] = len(d)
            order = rng.permutation(len(d))[:keep]
            offsets[row, : len(order)] = d[order] / radius
    return Patches(offsets, counts)


def gather_patches(
    points: np.ndarray, keypoints: np.ndarray, radius: float, points_per_patch: int, rng: np.random.Generator
) -> np.ndarray:
    """(N, 3) cloud, (M, 3) keypoints -> (M, P, 3) normalised offsets in the unit ball (see Patches)."""
    return gather_patches_with_counts(points, keypoints, radius, points_per_patch, rng).offsets


def lrf_rotations(patches: np.ndarray, view_directions: np.ndarray) -> np.ndarray:
    """PCA local frames A_m (M, 3, 3) with A_m @ z_m = +Z (ALGORITHM 3, mode A).

    patches (M, P, 3) offsets about the keypoint; view_directions (M, 3) = keypoint -
    sensor origin. z_m = eigenvector of the smallest eigenvalue of the uncentred scatter
    sum d d^T, flipped so that z_m . view_direction <= 0 (z points toward the sensor).
    The yaw about z stays free (minimal rotation).
    """
    patches = np.asarray(patches, dtype=np.float64)
    view_directions = np.asarray(view_directions, dtype=np.float64)
    scatter = np.einsum("mpi,mpj->mij", patches, patches)
    _, vectors = np.linalg.eigh(scatter)  # ascending eigenvalues: column 0 is the normal
    z = vectors[:, :, 0]
    towards_sensor = np.where(np.einsum("mi,mi->m", z, view_directions) > 0.0, -1.0, 1.0)
    return rotation_taking_to_z(z * towards_sensor[:, None]).reshape(-1, 3, 3)


def rotate_patches(patches: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(M, P, 3) patches, (M, 3, 3) rotations A -> (M, P, 3) with every point mapped to A @ p."""
    return np.einsum("mij,mpj->mpi", rotations, patches)


def cell_centres() -> np.ndarray:
    """(420, 3) cell centres, ordered [shell][polar][azimuth] (index (s * 7 + k) * 20 + j).

    Shell radii 1/6, 1/2, 5/6; polar angle from +z (k + 0.5) pi / 7; azimuth counter-
    clockwise from +x, (j + 0.5) 2 pi / 20.
    """
    radius = (np.arange(NUM_SHELLS) + 0.5) / NUM_SHELLS
    polar = (np.arange(NUM_POLAR) + 0.5) * np.pi / NUM_POLAR
    azimuth = (np.arange(NUM_AZIMUTH) + 0.5) * 2 * np.pi / NUM_AZIMUTH
    r, th, ph = np.meshgrid(radius, polar, azimuth, indexing="ij")
    xyz = np.stack([r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)], axis=-1)
    return xyz.reshape(NUM_CELLS, 3)


# Candidate cells per voxel of a G^3 grid over the cube that holds every possible cell
# member (|coordinate| < 5/6 + 0.8/3): each point is then tested against a few cells, not 420.
_GRID = 32
_GRID_HALF = 5.0 / 6.0 + CELL_RADIUS + 1e-6
_CELLS_PER_SHELL = NUM_POLAR * NUM_AZIMUTH  # 140
# Patch positions are binned in blocks; after each block, cells that hold 10 points already
# (and whole shells, when all their 140 cells do) are skipped for later points: the inner
# cells around the keypoint fill first. About 15 % faster on real 3DMatch/KITTI patches.
_POSITION_BLOCKS = (0, 32, 96, 224)


class _CandidateTable(NamedTuple):
    """Per shell s, CSR lists voxel -> cells of shell s whose ball reaches the voxel."""

    counts: tuple[torch.Tensor, ...]  # (G^3,) per shell
    offsets: tuple[torch.Tensor, ...]  # (G^3 + 1,) per shell
    cells: tuple[torch.Tensor, ...]  # global cell indices per shell


@functools.lru_cache(maxsize=1)
def _candidate_table() -> _CandidateTable:
    edge = 2 * _GRID_HALF / _GRID
    low = -_GRID_HALF + edge * np.arange(_GRID)
    centres = cell_centres()
    # squared gap between each cell centre and each voxel slab, per axis (the box test is separable)
    gap = np.maximum(0.0, np.maximum(low[:, None, None] - centres[None], centres[None] - (low[:, None, None] + edge)))
    gap_sq = gap**2  # (G, 420, 3)
    total = gap_sq[:, None, None, :, 0] + gap_sq[None, :, None, :, 1] + gap_sq[None, None, :, :, 2]
    reaches = total.reshape(_GRID**3, NUM_CELLS) < (CELL_RADIUS + 1e-9) ** 2  # conservative; exact test later
    counts, offsets, cells = [], [], []
    for shell in range(NUM_SHELLS):
        part = reaches[:, shell * _CELLS_PER_SHELL : (shell + 1) * _CELLS_PER_SHELL]
        counts.append(torch.from_numpy(part.sum(axis=1)))
        offsets.append(torch.from_numpy(np.concatenate([[0], np.cumsum(part.sum(axis=1))])))
        cells.append(torch.from_numpy(np.nonzero(part)[1] + shell * _CELLS_PER_SHELL))
    return _CandidateTable(tuple(counts), tuple(offsets), tuple(cells))


@functools.lru_cache(maxsize=1)
def _cell_centres_tensor() -> torch.Tensor:
    return torch.from_numpy(cell_centres())


def _cell_members(
    points: torch.Tensor, open_shells: torch.Tensor, group_base: torch.Tensor, filled: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(point, cell) pairs with |point - centre| < 0.8 / 3 for the cells that still need points.

    points (n, 3) float64, open_shells (n, 3) bool, group_base (n,) = patch * 420,
    filled (m * 420,) members found so far -> (point index (L,), cell index (L,)),
    ordered by shell, then point, then cell; cells with 10 members already are skipped.
    """
    table = _candidate_table()
    voxel = torch.floor((points + _GRID_HALF) * (_GRID / (2 * _GRID_HALF))).long()
    in_grid = ((voxel >= 0) & (voxel < _GRID)).all(dim=1)  # outside the grid no cell can be reached
    voxel_id = torch.where(in_grid, (voxel[:, 0] * _GRID + voxel[:, 1]) * _GRID + voxel[:, 2], 0)
    point_parts, cell_parts = [], []
    for shell in range(NUM_SHELLS):
        num = torch.where(in_grid & open_shells[:, shell], table.counts[shell][voxel_id], 0)
        point = torch.repeat_interleave(torch.arange(len(points)), num)
        first_pair = torch.cumsum(num, 0) - num
        cell = table.cells[shell][table.offsets[shell][voxel_id[point]] + torch.arange(len(point)) - first_pair[point]]
        wanted = filled[group_base[point] + cell] < SAMPLES_PER_CELL
        point, cell = point[wanted], cell[wanted]
        diff = points[point] - _cell_centres_tensor()[cell]
        inside = diff.square().sum(dim=1) < CELL_RADIUS**2
        point_parts.append(point[inside])
        cell_parts.append(cell[inside])
    return torch.cat(point_parts), torch.cat(cell_parts)


def _rank_in_group(group: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable order by group and each element's 0-based rank inside its group (original order kept).

    group (L,) int64 in [0, num_groups) -> (order (L,), rank (L,) aligned with order).
    """
    if num_groups <= np.iinfo(np.uint16).max:
        # numpy's stable sort is a radix sort for 16-bit keys: linear time
        order = torch.from_numpy(np.argsort(group.numpy().astype(np.uint16), kind="stable"))
        sorted_group = group[order]
    else:
        sorted_group, order = torch.sort(group, stable=True)
    position = torch.arange(len(group))
    starts = torch.ones(len(group), dtype=torch.bool)
    starts[1:] = sorted_group[1:] != sorted_group[:-1]
    first = torch.cummax(torch.where(starts, position, 0), dim=0).values
    return order, position - first


def _bin_chunk(patches: torch.Tensor) -> torch.Tensor:
    """(m, P, 3) float64 -> (m, 420, 10, 3) float32; see spherical_binning."""
    m, p, _ = patches.shape
    flat = patches.reshape(-1, 3)
    # Padding repeats the keypoint (offset 0), which lies in all 140 inner cells; copies
    # after a patch's first 10 zeros can never be among a cell's first 10, so drop them.
    is_zero = (patches == 0).all(dim=2)
    useful = ~(is_zero & (is_zero.cumsum(dim=1) > SAMPLES_PER_CELL))
    filled = torch.zeros(m * NUM_CELLS, dtype=torch.int64)  # members found so far per (patch, cell)
    open_shells = torch.ones((m, NUM_SHELLS), dtype=torch.bool)
    found_point, found_group = [], []
    bounds = [b for b in _POSITION_BLOCKS if b < p] + [p]
    for start, stop in zip(bounds[:-1], bounds[1:]):
        patch, position = torch.nonzero(useful[:, start:stop], as_tuple=True)  # by patch, then position
        index = patch * p + start + position
        # cells already full ignore later points
        point, cell = _cell_members(flat[index], open_shells[patch], patch * NUM_CELLS, filled)
        group = patch[point] * NUM_CELLS + cell
        found_point.append(index[point])
        found_group.append(group)
        filled += torch.bincount(group, minlength=m * NUM_CELLS)
        open_shells = (filled.view(m, NUM_SHELLS, _CELLS_PER_SHELL) < SAMPLES_PER_CELL).any(dim=2)
    # blocks are in position order and, inside a block, each shell's pairs are in patch order:
    # a stable sort by group therefore ranks each cell's members by patch order
    point = torch.cat(found_point)
    group = torch.cat(found_group)
    order, rank = _rank_in_group(group, m * NUM_CELLS)
    first_ten = rank < SAMPLES_PER_CELL
    keep = order[first_ten]
    point, group, rank = point[keep], group[keep], rank[first_ten]
    # express each point in sector 0's frame: Rz(-j * 18 deg) for the cell's azimuth bin j
    angle = -(group % NUM_AZIMUTH).double() * (2 * math.pi / NUM_AZIMUTH)
    c, s = torch.cos(angle), torch.sin(angle)
    x, y, z = flat[point].unbind(dim=1)
    values = torch.stack([c * x - s * y, s * x + c * y, z], dim=1)
    out = torch.zeros((m * NUM_CELLS, SAMPLES_PER_CELL, 3), dtype=torch.float32)
    out[group, rank] = values.to(torch.float32)
    return out.view(m, NUM_CELLS, SAMPLES_PER_CELL, 3)


def spherical_binning(patches: np.ndarray | torch.Tensor, chunk: int = _BINNING_CHUNK) -> torch.Tensor:
    """Spherical input grid of ALGORITHM 4: (M, P, 3) unit-ball patches -> (M, 3, 420, 10) float32.

    For each of the 420 cell centres, the first (in patch order) up to 10 points strictly
    within 0.8 / 3 of it; missing slots are zero vectors. Values are the points'
    coordinates, rotated by Rz(-j * 18 deg) for azimuth bin j, so a rotation of the patch
    by 18 deg about z shifts the grid by exactly one azimuth bin. Sparse: each point is
    tested only against the cells that can reach its voxel of a 32^3 grid; chunks of
    ``chunk`` patches bound the memory.
    """
    data = torch.as_tensor(patches, dtype=torch.float64)
    if data.ndim != 3 or data.shape[2] != 3:
        raise PointCloudError(f"spherical_binning: expected (M, P, 3) patches, got shape {tuple(data.shape)}")
    m, p, _ = data.shape
    out = torch.zeros((m, NUM_CELLS, SAMPLES_PER_CELL, 3), dtype=torch.float32)
    if m and p:
        for start in range(0, m, chunk):
            out[start : start + chunk] = _bin_chunk(data[start : start + chunk])
    return out.permute(0, 3, 1, 2).contiguous()


class PatchTensor(NamedTuple):
    """binned (M, 3, 420, 10) float32 network input; rotations (M, 3, 3) the frames A (identity in
    gravity mode); neighbour_counts (M,) as in Patches."""

    binned: torch.Tensor
    rotations: np.ndarray
    neighbour_counts: np.ndarray


def build_patch_tensor(
    points: np.ndarray,
    keypoints: np.ndarray,
    radius: float,
    points_per_patch: int,
    mode: str,
    sensor_origin: np.ndarray,
    rng: np.random.Generator,
) -> PatchTensor:
    """gather -> frame ('lrf': PCA LRF; 'gravity': identity) -> rotate -> bin, for M keypoints."""
    patches = gather_patches_with_counts(points, keypoints, radius, points_per_patch, rng)
    if mode == "lrf":
        rotations = lrf_rotations(patches.offsets, np.asarray(keypoints) - np.asarray(sensor_origin))
        offsets = rotate_patches(patches.offsets, rotations)
    elif mode == "gravity":
        rotations = np.repeat(np.eye(3)[None], len(keypoints), axis=0)
        offsets = patches.offsets
    else:
        raise PointCloudError(f"build_patch_tensor: mode must be 'lrf' or 'gravity', got {mode!r}")
    return PatchTensor(spherical_binning(offsets), rotations, patches.neighbour_counts)
