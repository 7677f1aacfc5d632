"""LAS / LAZ through the optional laspy (LAZ also needs its lazrs decompressor)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError, require
from .common import fail


def read_las(path: Path) -> np.ndarray:
    laspy = require("laspy", "las", f"reading {path.suffix} files")
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        # laspy alone reads only uncompressed LAS; without this the error would call a good file unreadable.
        raise MissingDependencyError(f"{path}: reading .laz files needs a LAZ decompressor (lazrs); "
                                     "install it with: pip install 'bufferx[las]'")
    try:
        las = laspy.read(str(path))
    except Exception as exc:  # laspy raises its own LaspyException and plain OSErrors
        raise fail(path, f"not a readable LAS/LAZ file: {exc}") from None
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
