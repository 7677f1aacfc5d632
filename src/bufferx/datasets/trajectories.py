"""Trajectory text formats and pair selection along a trajectory.

Redwood / 3DMatch trajectory logs (``gt.log``, ``gt.info``), KITTI pose files and the KITTI
calibration's ``Tr`` line; ``fcgf_pairs`` (the FCGF / BUFFER-X test-pair rule) and
``distance_range_pairs``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import InputFileError


def read_log(path: Path, dim: int) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """Redwood trajectory file (3DMatch ``gt.log`` with dim 4, ``gt.info`` with dim 6).

    Each entry: a line "i j n" (fragment indices and the fragment count) and then
    ``dim`` lines of ``dim`` numbers. Returns [((i, j, n), (dim, dim) matrix)].
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such trajectory file")
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % (dim + 1):
        raise InputFileError(f"{path}: {len(lines)} non-empty lines is not a multiple of {dim + 1} "
                             f"(a header 'i j n' and {dim} rows of {dim} numbers per entry)")
    entries = []
    for start in range(0, len(lines), dim + 1):
        header, rows = lines[start], lines[start + 1: start + 1 + dim]
        try:
            key = tuple(int(v) for v in header[:3])
            matrix = np.array([[float(v) for v in row[:dim]] for row in rows], dtype=np.float64)
        except ValueError:
            raise InputFileError(f"{path}: entry at line {start + 1} is not numeric") from None
        if len(key) != 3 or matrix.shape != (dim, dim):
            raise InputFileError(f"{path}: entry at line {start + 1} is not 'i j n' + {dim}x{dim} numbers")
        entries.append((key, matrix))
    return entries


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI-style pose file: 12 numbers per line (row-major 3x4) -> (F, 4, 4) world_T_frame."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such pose file")
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputFileError(f"{path}: not a table of numbers: {exc}") from None
    if values.shape[1] != 12:
        raise InputFileError(f"{path}: {values.shape[1]} numbers per line; a KITTI pose line holds 12 (3x4)")
    poses = np.repeat(np.eye(4)[None], len(values), axis=0)
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    return poses


def parse_kitti_calib(path: Path) -> np.ndarray:
    """The ``Tr:`` line of a KITTI odometry ``calib.txt`` -> (4, 4) cam0_T_velodyne."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such calibration file")
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            numbers = rest.split()
            if len(numbers) != 12:
                raise InputFileError(f"{path}: the Tr line holds {len(numbers)} numbers, expected 12")
            T = np.eye(4)
            T[:3, :4] = np.array([float(v) for v in numbers]).reshape(3, 4)
            return T
    raise InputFileError(f"{path}: no 'Tr:' line (velodyne-to-camera calibration)")


def fcgf_pairs(positions: np.ndarray, frames: Sequence[int], min_distance: float, window: int = 100) -> list[tuple[int, int]]:
    """KITTI test pairs as FCGF / D3Feat / Predator / BUFFER-X choose them.

    Follows FCGF ``lib/data_loaders.py`` (KITTINMPairDataset), itself after
    3DFeatNet ``process_kitti_data.m``: from frame ``curr``, look at the next
    ``window`` frames for the first one farther than ``min_distance``; the pair is
    (curr, that frame - 1), i.e. the last frame still within ``min_distance``; then
    continue from the frame after the pair, so no frame is used twice. Frames whose
    window holds no far frame are skipped.

    positions: (F, 3) sensor positions indexed by frame number; frames: the frame
    numbers that have a scan. Returns [(source frame, target frame)].
    """
    available = set(int(f) for f in frames)
    pairs: list[tuple[int, int]] = []
    if not available:
        return pairs
    curr = min(available)
    while curr in available:
        distances = np.linalg.norm(positions[curr: curr + window] - positions[curr], axis=1)
        far = np.flatnonzero(distances > min_distance)
        if len(far) == 0:
            curr += 1
            continue
        nxt = curr + int(far[0]) - 1
        if nxt > curr and nxt in available:
            pairs.append((curr, nxt))
            curr = nxt + 1
        else:
            # FCGF would pair a frame with itself (nxt == curr) or loop forever on a
            # missing partner; neither happens on KITTI, and here the frame is skipped.
            curr += 1
    return pairs


def distance_range_pairs(
    positions: np.ndarray, frames: Sequence[int], min_distance: float, max_distance: float, window: int = 100
) -> list[tuple[int, int]]:
    """Pairs whose sensor positions lie between ``min_distance`` and ``max_distance`` apart.

    From frame ``curr``: the first later frame (within ``window`` frames) whose
    distance is in [min_distance, max_distance] is its partner; continue after the
    partner (no frame reused). positions: (F, 3) indexed by frame number.
    """
    ordered = sorted(int(f) for f in frames)
    pairs: list[tuple[int, int]] = []
    k = 0
    while k < len(ordered):
        curr = ordered[k]
        partner_index = None
        for m in range(k + 1, len(ordered)):
            if ordered[m] - curr > window:
                break
            d = float(np.linalg.norm(positions[ordered[m]] - positions[curr]))
            if min_distance <= d <= max_distance:
                partner_index = m
                break
        if partner_index is None:
            k += 1
            continue
        pairs.append((curr, ordered[partner_index]))
        k = partner_index + 1
    return pairs
