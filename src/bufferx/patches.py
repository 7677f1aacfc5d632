"""Keypoint patches, their local reference frames and the spherical input grid
(docs/ALGORITHM.md sections 3 and 4.1).

Shapes: M keypoints, P points per patch (512), 420 = 3 shells x 7 polar x 20 azimuth
cells, 10 samples per cell.
"""
from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from .errors import PointCloudError
from .geometry import rotation_taking_to_z, rotation_z
from .kernels import bin_patches, bin_point_features, gather_ball_samples, hash_grid

if TYPE_CHECKING:  # torch is imported only by the functions that return torch tensors
    import torch

# The spherical grid, defined here once for the whole package (binning, networks, yaw, consensus,
# training): cells ordered [shell][polar][azimuth]. The networks' maps are (DESCRIPTOR_DIM, NUM_POLAR,
# NUM_AZIMUTH) = (32, 7, 20) cylinders (H = NUM_POLAR elevation rows, W = NUM_AZIMUTH azimuth bins), and
# one azimuth bin is 2 pi / NUM_AZIMUTH = 18 degrees of yaw.
NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH = 3, 7, 20
NUM_CELLS = NUM_SHELLS * NUM_POLAR * NUM_AZIMUTH  # 420
SAMPLES_PER_CELL = 10
DESCRIPTOR_DIM = 32  # descriptor length = channels of the equivariant maps
CELL_RADIUS = 0.8 / NUM_SHELLS  # 0.2667: a point belongs to a cell when strictly closer than this


class Patches(NamedTuple):
    """offsets (M, P, 3): (p - keypoint) / radius, keypoint (offset 0) in the last slot and as padding;
    neighbour_counts (M,): cloud points strictly within the radius, the keypoint's own copy excluded,
    before the random cap to P - 1."""

    offsets: np.ndarray
    neighbour_counts: np.ndarray


def gather_patches_with_counts(
    points: np.ndarray, keypoints: np.ndarray, radius: float, points_per_patch: int, rng: np.random.Generator,
    skip: int = 0,
) -> Patches:
    """Neighbourhoods of M keypoints in an (N, 3) cloud -> Patches (offsets (M, P, 3) float64).

    A neighbour is a point with |p - k| < radius (strict) and p != k: points that coincide
    with the keypoint (its own copy when it is a cloud point) carry offset 0, which is what
    the last slot and the padding hold already. The neighbours are put in a random order
    (a uniformly random P - 1 of them when there are more): later steps take points in
    patch order, so a fixed order would bias them towards low cloud indices. skip: the keypoints follow
    ``skip`` others of one list, whose draws come first (so a list's patches are the same in one call or in
    a head and a tail).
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
    grid = hash_grid(points, radius)
    # one independent random stream per keypoint: the parallel kernel stays deterministic
    seeds = rng.integers(0, 2**63 - 1, size=skip + m, dtype=np.int64)[skip:]
    gather_ball_samples(
        points, grid.order, grid.keys, grid.starts, grid.low, grid.dims, grid.cell_size,
        np.ascontiguousarray(keypoints), float(radius), seeds, offsets, counts,
    )
    return Patches(offsets, counts)


def gather_patches(
    points: np.ndarray, keypoints: np.ndarray, radius: float, points_per_patch: int, rng: np.random.Generator
) -> np.ndarray:
    """(N, 3) cloud, (M, 3) keypoints -> (M, P, 3) normalised offsets in the unit ball (see Patches)."""
    return gather_patches_with_counts(points, keypoints, radius, points_per_patch, rng).offsets


def lrf_rotations(patches: np.ndarray, view_directions: np.ndarray) -> np.ndarray:
    """PCA local frames A_m (M, 3, 3) with A_m @ z_m = +Z (docs/ALGORITHM.md section 3.2, mode A).

    patches (M, P, 3) offsets about the keypoint; view_directions (M, 3) = keypoint -
    sensor origin. z_m = eigenvector of the smallest eigenvalue of the uncentred scatter
    sum d d^T, flipped so that z_m . view_direction <= 0 (z points toward the sensor).
    The yaw about z stays free (minimal rotation).
    """
    patches = np.asarray(patches, dtype=np.float64)
    view_directions = np.asarray(view_directions, dtype=np.float64)
    scatter = np.matmul(patches.transpose(0, 2, 1), patches)  # batched matmul: ~10x faster than einsum here
    _, vectors = np.linalg.eigh(scatter)  # ascending eigenvalues: column 0 is the normal
    z = vectors[:, :, 0]
    towards_sensor = np.where(np.einsum("mi,mi->m", z, view_directions) > 0.0, -1.0, 1.0)
    return rotation_taking_to_z(z * towards_sensor[:, None]).reshape(-1, 3, 3)


def rotate_patches(patches: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(M, P, 3) patches, (M, 3, 3) frames A -> (M, P, 3) with every point mapped to A @ p."""
    return np.matmul(patches, np.asarray(frames).transpose(0, 2, 1))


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


class _BinningTables(NamedTuple):
    """Constant inputs of the binning kernel (see kernels.bin_patches)."""

    centres: np.ndarray  # (420, 3) float64
    candidate_offsets: np.ndarray  # (G^3 + 1,) int64, CSR voxel -> candidate cells
    candidate_cells: np.ndarray  # int64 cell indices
    cos_table: np.ndarray  # (20,) cos(-j * 18 deg)
    sin_table: np.ndarray  # (20,) sin(-j * 18 deg)


@functools.lru_cache(maxsize=1)
def _binning_tables() -> _BinningTables:
    edge = 2 * _GRID_HALF / _GRID
    low = -_GRID_HALF + edge * np.arange(_GRID)
    centres = cell_centres()
    # squared gap between each cell centre and each voxel slab, per axis (the box test is separable)
    gap = np.maximum(0.0, np.maximum(low[:, None, None] - centres[None], centres[None] - (low[:, None, None] + edge)))
    gap_sq = gap**2  # (G, 420, 3)
    total = gap_sq[:, None, None, :, 0] + gap_sq[None, :, None, :, 1] + gap_sq[None, None, :, :, 2]
    reaches = total.reshape(_GRID**3, NUM_CELLS) < (CELL_RADIUS + 1e-9) ** 2  # conservative; exact test later
    offsets = np.concatenate([[0], np.cumsum(reaches.sum(axis=1))]).astype(np.int64)
    cells = np.nonzero(reaches)[1].astype(np.int64)
    angle = -np.arange(NUM_AZIMUTH) * (2 * math.pi / NUM_AZIMUTH)
    return _BinningTables(centres, offsets, cells, np.cos(angle), np.sin(angle))


def spherical_binning(patches: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Spherical input grid of docs/ALGORITHM.md section 4.1: (M, P, 3) unit-ball patches -> (M, 3, 420, 10) float32.

    For each of the 420 cell centres, the first (in patch order) up to 10 points strictly
    within 0.8 / 3 of it; missing slots are zero vectors. Values are the points'
    coordinates, rotated by Rz(-j * 18 deg) for azimuth bin j, so a rotation of the patch
    by 18 deg about z shifts the grid by exactly one azimuth bin. Sparse: each point is
    tested only against the cells that can reach its voxel of a 32^3 grid; a compiled
    loop (kernels.bin_patches) runs the patches in parallel.
    """
    import torch

    data = _as_patch_array(patches, "spherical_binning")
    out = np.zeros((data.shape[0], 3, NUM_CELLS, SAMPLES_PER_CELL), dtype=np.float32)
    if data.size:
        bin_patches(data, *_binning_arguments(), out)
    return torch.from_numpy(out)


def spherical_point_features(patches: np.ndarray | torch.Tensor, weight: np.ndarray, bias: np.ndarray) -> torch.Tensor:
    """The binning fused with a point layer: (M, P, 3) patches -> (M, 420, F) float32 features
    ReLU(max over each cell's 10 slots of weight @ value + bias), weight (F, 3), bias (F,).

    Equal to ``spherical_binning`` followed by a 1x1 convolution, ReLU and the max over the
    slots (kernels.bin_point_features), without the (M, 3, 420, 10) grid in memory.
    """
    import torch

    return torch.from_numpy(spherical_point_features_array(patches, weight, bias))


def spherical_point_features_array(patches: np.ndarray | torch.Tensor, weight: np.ndarray, bias: np.ndarray
                                   ) -> np.ndarray:
    """``spherical_point_features`` as a numpy array (M, 420, F) float32: the input of the ONNX Runtime
    encoders (nn/onnx_runtime.py), which need no torch tensor."""
    data = _as_patch_array(patches, "spherical_point_features")
    weight = np.ascontiguousarray(weight, dtype=np.float32)
    bias = np.ascontiguousarray(bias, dtype=np.float32)
    if weight.ndim != 2 or weight.shape[1] != 3 or bias.shape != (weight.shape[0],):
        raise PointCloudError(f"spherical_point_features: weight must be (F, 3) and bias (F,), got {weight.shape} and {bias.shape}")
    out = np.zeros((data.shape[0], NUM_CELLS, weight.shape[0]), dtype=np.float32)
    if data.size:
        bin_point_features(data, *_binning_arguments(), weight, bias, out)
    return out


def _as_patch_array(patches: np.ndarray | torch.Tensor, where: str) -> np.ndarray:
    if hasattr(patches, "detach"):  # a torch tensor (duck-typed: no torch import for numpy input)
        patches = patches.detach().cpu().numpy()
    data = np.ascontiguousarray(patches, dtype=np.float64)
    if data.ndim != 3 or data.shape[2] != 3:
        raise PointCloudError(f"{where}: expected (M, P, 3) patches, got shape {tuple(data.shape)}")
    return data


def _binning_arguments() -> tuple:
    """The constant leading arguments of the binning kernels."""
    tables = _binning_tables()
    return (tables.centres, tables.candidate_offsets, tables.candidate_cells, _GRID, _GRID_HALF, CELL_RADIUS**2,
            SAMPLES_PER_CELL, NUM_AZIMUTH, tables.cos_table, tables.sin_table)


class FramedPatches(NamedTuple):
    """offsets (M, P, 3): unit-ball patches in their local frames (the binning's input);
    frames (M, 3, 3) the rotations A taking each local z to +Z, then about +Z by the patch's canonical yaw (patches.framed_patches; gravity mode: that yaw only);
    neighbour_counts (M,) as in Patches."""

    offsets: np.ndarray
    frames: np.ndarray
    neighbour_counts: np.ndarray


def framed_patches(
    points: np.ndarray,
    keypoints: np.ndarray,
    radius: float,
    points_per_patch: int,
    mode: str,
    sensor_origin: np.ndarray,
    rng: np.random.Generator,
    skip: int = 0,
) -> FramedPatches:
    """gather -> frame ('lrf': PCA LRF; 'gravity': the vertical) -> canonical yaw -> rotate, for M keypoints
    (skip: as in ``gather_patches_with_counts``; every other step is per patch)."""
    patches = gather_patches_with_counts(points, keypoints, radius, points_per_patch, rng, skip)
    if mode == "lrf":
        frames = lrf_rotations(patches.offsets, np.asarray(keypoints) - np.asarray(sensor_origin))
    elif mode == "gravity":
        frames = np.repeat(np.eye(3)[None], len(keypoints), axis=0)
    else:
        raise PointCloudError(f"framed_patches: mode must be 'lrf' or 'gravity', got {mode!r}")
    framed = rotate_patches(patches.offsets, frames)
    yaw = canonical_yaw(framed)  # then the whole frame follows from the patch (docs/ALGORITHM.md section 1.7)
    return FramedPatches(rotate_patches(framed, yaw), yaw @ frames, patches.neighbour_counts)


def canonical_yaw(framed: np.ndarray) -> np.ndarray:
    """The yaw that takes each patch's weighted centre to the +x half-plane: (M, P, 3) patches already in their
    z-up frames -> (M, 3, 3) rotations about +z (docs/ALGORITHM.md section 1.7).

    Centre: the sum of the points' (x, y) weighted by 1 - |offset| (near points count most; the ball's rim,
    where sampling changes which points are in, least). The frame then depends on the patch alone, not on the
    orientation of the input axes, so the descriptors of a moved cloud are the same, not only alike up to the
    network's yaw bins. A patch whose centre is at the axis (a symmetric patch) gets whatever yaw its points
    give: still the same for a moved copy, and the descriptor is yaw-invariant by design either way.
    """
    framed = np.asarray(framed, dtype=np.float64)
    weight = np.clip(1.0 - np.linalg.norm(framed, axis=2), 0.0, None)  # (M, P); the zero padding weighs 1 at 0
    yaw = np.arctan2(np.einsum("mp,mp->m", weight, framed[:, :, 1]), np.einsum("mp,mp->m", weight, framed[:, :, 0]))
    return rotation_z(-yaw).reshape(-1, 3, 3)


class PatchTensor(NamedTuple):
    """binned (M, 3, 420, 10) float32 network input; frames (M, 3, 3) as in FramedPatches;
    neighbour_counts (M,) as in Patches."""

    binned: torch.Tensor
    frames: np.ndarray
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
    """framed_patches -> bin: the dense network input for M keypoints (training uses it)."""
    framed = framed_patches(points, keypoints, radius, points_per_patch, mode, sensor_origin, rng)
    return PatchTensor(spherical_binning(framed.offsets), framed.frames, framed.neighbour_counts)
