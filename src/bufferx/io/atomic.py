"""The package's one atomic writer: ``atomic_write`` (temporary file in the target folder,
fsync, ``os.replace``, then fsync of the folder)."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable

from ..errors import InputFileError


def _new_file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, data: bytes | str | Callable[[BinaryIO], None]) -> Path:
    """Write a file so that readers see the old content or the new, never half of it; returns the path.

    ``data``: bytes, text (written as UTF-8) or a function that writes to a binary handle
    (``lambda f: torch.save(obj, f)``, ``lambda f: fig.savefig(f, format="png")``). It goes to
    a temporary file in ``path``'s folder (same file system, so the rename is atomic), is
    fsynced, then ``os.replace``s ``path``. On any failure, Ctrl-C included, the temporary
    file is removed and an existing ``path`` is left as it was. The package's one atomic
    writer: every file bufferx writes goes through it. Raises ``InputFileError`` for OS errors.
    """
    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    write = data if callable(data) else (lambda handle: handle.write(payload))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write the file: {exc}") from None
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(temporary, _new_file_mode())  # mkstemp makes 0600; give the usual permissions
        os.replace(temporary, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        if isinstance(exc, OSError):
            raise InputFileError(f"{path}: cannot write the file: {exc}") from None
        raise
    _fsync_folder(path.parent)
    return path


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (a crash right after it keeps the new file); best effort."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
