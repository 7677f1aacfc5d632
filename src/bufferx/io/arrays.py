"""NumPy files: .npy (an (N, >=3) array or a structured array with x, y, z fields) and .npz
(its 'points' or 'xyz' array, or its only one), and the .npy writer."""
from __future__ import annotations

from pathlib import Path
from typing import BinaryIO, Callable

import numpy as np

from ..errors import InputFileError
from .common import fail


def _array_to_points(path: Path, array: np.ndarray, what: str) -> np.ndarray:
    if array.dtype.names and {"x", "y", "z"} <= set(array.dtype.names) and array.ndim == 1:
        try:
            return np.column_stack([array["x"], array["y"], array["z"]]).astype(np.float64)
        except (ValueError, TypeError):
            raise fail(path, f"{what} has non-numeric x/y/z fields ({array.dtype})") from None
    if array.ndim != 2 or array.shape[1] < 3:
        raise fail(path, f"{what} has shape {array.shape}; expected (N, >=3) with x, y, z in the first columns")
    if array.dtype.kind not in "iuf":
        raise fail(path, f"{what} has non-numeric dtype {array.dtype}")
    return np.array(array[:, :3], dtype=np.float64)


def read_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # ValueError, EOFError, and a garbled header's tokenize.TokenError / SyntaxError
        raise fail(path, f"not a readable .npy array (corrupt, truncated or holding Python objects): {exc}") from None
    return _array_to_points(path, array, "the array")


def read_npz(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.keys())
            key = next((k for k in ("points", "xyz") if k in keys), keys[0] if len(keys) == 1 else None)
            if key is None:
                raise fail(path, f"no 'points' or 'xyz' array and not exactly one array (arrays: {', '.join(keys) or 'none'})")
            array = archive[key]
    except InputFileError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, ValueError, EOFError, ...
        raise fail(path, f"not a readable .npz archive: {exc}") from None
    return _array_to_points(path, array, f"array '{key}'")


def npy_payload(points: np.ndarray, dtype: np.dtype) -> Callable[[BinaryIO], None]:
    """(N, 3) points -> what ``atomic_write`` calls to write them as a .npy array of ``dtype``."""
    return lambda handle: np.save(handle, points.astype(dtype))
