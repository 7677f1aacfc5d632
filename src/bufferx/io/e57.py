"""E57 through the optional pye57: every scan's cartesian points, each placed by its pose."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import require
from .common import fail


def read_e57(path: Path) -> np.ndarray:
    pye57 = require("pye57", "e57", "reading .e57 files")
    try:
        e57 = pye57.E57(str(path))
        # All scans, each placed in the file's common frame by its pose.
        scans = [e57.read_scan(i, ignore_missing_fields=True, transform=True) for i in range(e57.scan_count)]
    except Exception as exc:  # pye57 raises RuntimeError/E57Exception variants
        raise fail(path, f"not a readable E57 file with cartesian points: {exc}") from None
    if not scans:
        return np.empty((0, 3))
    return np.concatenate([np.column_stack([s["cartesianX"], s["cartesianY"], s["cartesianZ"]]) for s in scans]).astype(np.float64)
