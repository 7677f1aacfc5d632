"""4 x 4 rigid transforms as text: ``write_transform`` / ``read_transform`` (a file of 4 rows of 4
numbers under the ``TRANSFORM_HEADER`` line), ``parse_transform_text`` (16 numbers on one line, a
pairs.csv cell) and the one check both readers apply, ``checked_rigid_transform``."""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import BufferXError, InputFileError
from .atomic import atomic_write
from .common import check_readable_file

TRANSFORM_HEADER = "# T_target_source: maps source points into the target frame"
LAST_ROW_TOLERANCE = 1e-6  # |T[3] - (0, 0, 0, 1)|
ORTHONORMAL_TOLERANCE = 1e-4  # |R^T R - I|: text with 6 to 9 significant digits passes


def checked_rigid_transform(T: np.ndarray, where: str, what: str = "the transform") -> np.ndarray:
    """``T`` (4, 4) if it is a finite rigid transform: last row 0 0 0 1, orthonormal rotation part.

    Raises ``InputFileError`` "``where``: ``what`` ..." naming what is wrong.
    """
    if not np.isfinite(T).all():
        raise InputFileError(f"{where}: {what} holds NaN/Inf values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=LAST_ROW_TOLERANCE):
        raise InputFileError(f"{where}: {what} is not a rigid transform: the last row must be 0 0 0 1, "
                             f"got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=ORTHONORMAL_TOLERANCE):
        raise InputFileError(f"{where}: {what} is not a rigid transform: its 3 x 3 rotation part is not "
                             "orthonormal (R^T R != I)")
    return T


def write_transform(path: str | os.PathLike, T_target_source: Any) -> Path:
    """Write a (4, 4) transform atomically as text: a '#' header line, then 4 rows of 4 numbers.

    Numbers use ``repr`` precision so ``read_transform`` gives back the exact floats.
    """
    path = Path(path)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise BufferXError(f"{path}: a transform to write must be a finite (4, 4) matrix, got shape {T.shape}")
    text = TRANSFORM_HEADER + "\n" + "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in T)
    atomic_write(path, text)
    return path


def parse_transform_text(text: str | None, where: str) -> np.ndarray | None:
    """16 numbers of a row-major 4 x 4 rigid transform on one line (space or comma separated; a
    pairs.csv cell) -> (4, 4) float64, or None for an empty cell.

    Raises ``InputFileError`` naming ``where`` for non-numeric text, a count other than 16, or a
    matrix ``checked_rigid_transform`` refuses.
    """
    if not (text or "").strip():
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise InputFileError(f"{where}: T_target_source is not numeric") from None
    if len(values) != 16:
        raise InputFileError(f"{where}: T_target_source holds {len(values)} numbers, expected 16 (row-major 4x4)")
    return checked_rigid_transform(np.array(values).reshape(4, 4), where, "T_target_source")


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """Read a (4, 4) transform written as 4 rows of 4 numbers (space or comma separated; '#' lines skipped).

    Raises ``InputFileError`` for a missing file, non-numeric values, a shape other than 4 x 4,
    or a matrix ``checked_rigid_transform`` refuses (NaN/Inf, last row other than 0 0 0 1,
    rotation part not orthonormal).
    """
    path = Path(path)
    check_readable_file(path, "transform file")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the file: {exc}") from None
    rows = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append([float(token) for token in re.split(r"[,\s]+", line) if token])
        except ValueError:
            raise InputFileError(f"{path}: non-numeric value in line {line_number}: '{line[:80]}'") from None
    if len(rows) != 4 or any(len(row) != 4 for row in rows):
        raise InputFileError(f"{path}: expected a 4 x 4 matrix (4 rows of 4 numbers), "
                             f"got {len(rows)} rows of lengths {[len(r) for r in rows]}")
    return checked_rigid_transform(np.array(rows, dtype=np.float64), str(path))
