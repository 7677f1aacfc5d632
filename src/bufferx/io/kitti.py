"""KITTI-style .bin scans: little-endian float32 records, by default 4 values per point (KITTI
x, y, z, reflectance); 3 for the processed WOD layout. The package's one .bin reader."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import fail

KITTI_BIN_COLUMNS = 4


def read_kitti_bin(path: Path, columns: int = KITTI_BIN_COLUMNS) -> np.ndarray:
    """float32 records of ``columns`` values per point -> (N, 3) float64 (the first three: x, y, z)."""
    record = 4 * columns
    size = path.stat().st_size
    if size % record:
        layout = ("a KITTI .bin holds float32 x, y, z, reflectance per point" if columns == KITTI_BIN_COLUMNS
                  else f"expected float32 records of {columns} values per point")
        raise fail(path, f"size {size} bytes is not a multiple of {record}; {layout}")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)[:, :3].astype(np.float64)
