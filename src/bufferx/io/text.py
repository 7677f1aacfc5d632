"""Text clouds (.xyz .txt .csv .pts): one point per line, comma or white-space separated, and the
text writer.

Lines before the first numeric row are a header: blank lines, comments (``#``, ``//``), a lone
point count (.pts) or text. The line of column names is the header's last uncommented text line,
else its last comment naming x, y and z (CloudCompare's ``//X,Y,Z,R,G,B``). When it names x, y
and z (any case), those columns are read; when it holds as many names as the first row holds
numbers but not x, y and z, the file is refused (``InputFileError`` naming the file and the
header). Otherwise (no header, or a title) the first three columns are x, y, z.
"""
from __future__ import annotations

import re
from io import BytesIO
from pathlib import Path
from typing import BinaryIO, Callable

import numpy as np

from .common import fail, loadtxt

TEXT_EXTENSIONS = (".xyz", ".txt", ".csv", ".pts")
_MAX_TEXT_HEADER_LINES = 1000
_COMMENT_MARKERS = ("#", "//")
_AXES = ("x", "y", "z")


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _fields(line: str) -> list[str]:
    """The cells of a line: split at commas when it has any, else at white space; trailing empties dropped."""
    cells = [cell.strip() for cell in line.split(",")] if "," in line else line.split()
    while cells and not cells[-1]:
        cells.pop()
    return cells


def _names(line: str) -> list[str]:
    return [name.strip("\"' ").lower() for name in _fields(line.lstrip("#/ \t"))]


def _xyz_columns(path: Path, header: list[str], first_row: str) -> tuple[int, ...]:
    """Indices of x, y, z: by name where the header names the columns, else (0, 1, 2).

    The line of names is the last uncommented text line of the header, else the last comment
    that names x, y and z.
    """
    plain = [line for line in header if not line.startswith(_COMMENT_MARKERS)]
    named = [line for line in header if all(axis in _names(line) for axis in _AXES)]
    line = plain[-1] if plain else (named[-1] if named else None)
    if line is None:
        return (0, 1, 2)
    names = _names(line)
    if all(axis in names for axis in _AXES):
        return tuple(names.index(axis) for axis in _AXES)
    values = len(_fields(first_row.split("#", 1)[0]))
    if len(names) != values:
        return (0, 1, 2)  # a title, not a line of column names
    missing = ", ".join(axis for axis in _AXES if axis not in names)
    raise fail(path, f"the header '{line}' names {values} columns but no {missing} column; "
                     "name the coordinate columns x, y, z (any case) or remove the header line")


def read_text(path: Path) -> np.ndarray:
    """The x, y, z columns of a text cloud (see the module docstring) -> (N, 3) float64."""
    data = path.read_bytes()
    position, line_number, data_line, header = 0, 0, None, []
    while position < len(data) and line_number < _MAX_TEXT_HEADER_LINES:
        newline = data.find(b"\n", position)
        end = len(data) if newline < 0 else newline
        line = data[position:end].decode("latin-1").strip()
        line_number += 1
        # Header lines are non-numeric text (or a lone count as in .pts); the first other line is data.
        tokens = [t for t in re.split(r"[,\s]+", line) if t]
        lone_count = len(tokens) == 1 and tokens[0].isdigit()
        is_header = not tokens or line.startswith(_COMMENT_MARKERS) or lone_count or not any(map(_is_number, tokens))
        if not is_header:
            data_line = line
            break
        if tokens and not lone_count:
            header.append(line)  # text lines: one of them may name the columns
        position = end + 1
    if data_line is None:
        if position >= len(data):
            raise fail(path, "the file holds no numeric rows (only header or blank lines)")
        raise fail(path, f"non-numeric data: no numeric row in the first {_MAX_TEXT_HEADER_LINES} lines")
    columns = _xyz_columns(path, header, data_line)
    delimiter = "," if "," in data_line else None
    try:
        return loadtxt(BytesIO(data[position:]), dtype=np.float64, delimiter=delimiter, usecols=columns,
                       ndmin=2, comments="#")
    except ValueError as exc:
        raise fail(path, f"non-numeric or malformed data (rows counted from line {line_number}, "
                         f"the first data line): {exc}") from None


def text_payload(points: np.ndarray, dtype: np.dtype) -> Callable[[BinaryIO], None]:
    """(N, 3) points -> what ``atomic_write`` calls to write them as space-separated text with enough
    digits to round-trip ``dtype`` (9 for float32, 17 for float64)."""
    fmt = "%.9g" if dtype == np.float32 else "%.17g"
    return lambda handle: np.savetxt(handle, points.astype(dtype), fmt=fmt, delimiter=" ")
