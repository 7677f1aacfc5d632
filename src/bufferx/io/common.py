"""What every reader shares: one-line errors naming the file, the readable-file check, quiet
``np.loadtxt``, and the line cutter of the ASCII PLY / PCD bodies."""
from __future__ import annotations

import warnings as python_warnings  # aliased: 'warnings' also names the hygiene notes of bufferx.inputs
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputFileError


def fail(path: Path, problem: str) -> InputFileError:
    # one line: the CLI prints it as is, and some libraries' messages carry a debug dump after a newline
    first_line = next((line.strip() for line in problem.splitlines() if line.strip()), problem)
    return InputFileError(f"{path}: {first_line}")


def loadtxt(*args: Any, **kwargs: Any) -> np.ndarray:
    """``np.loadtxt`` without its "input contained no data" warning: the callers report an empty body themselves."""
    with python_warnings.catch_warnings():
        python_warnings.simplefilter("ignore", UserWarning)
        return np.loadtxt(*args, **kwargs)


def truncated(path: Path, promised: int, held: int) -> InputFileError:
    return fail(path, f"truncated: header promises {promised} points but the file holds only {held}")


def ascii_rows(path: Path, body: bytes, skip: int, n: int, what: str) -> list[bytes]:
    """The ``n`` lines after ``skip`` lines of ``body``; ``InputFileError`` if the file ends before them."""
    parts = body.split(b"\n", skip + n)
    rows = parts[skip : skip + n]
    if len(rows) < n or (rows and not rows[-1].strip()):
        if len(parts) <= skip:
            raise fail(path, f"truncated: the file ends inside the {what} before the vertices")
        complete = sum(1 for row in rows[:-1] if row.strip())  # the last part may be a cut-off line
        raise truncated(path, n, complete)
    return rows


def check_readable_file(path: Path, what: str) -> None:
    try:
        if not path.exists():
            raise InputFileError(f"{path}: {what} not found")
        if path.is_dir():
            raise InputFileError(f"{path}: is a directory, not a {what}")
        if path.stat().st_size == 0:
            raise InputFileError(f"{path}: the file is empty (0 bytes)")
    except OSError as exc:  # e.g. a folder on the way that we may not enter
        raise InputFileError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
