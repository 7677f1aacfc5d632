"""The files a command writes: checked before the slow part, written together after it.

A registration takes seconds to minutes, so ``check_outputs`` refuses a bad output path
before it starts (wrong extension, an input file, two outputs into one file, a folder that
cannot be created or written into: a temporary file is created and removed there). After
it, ``write_together`` writes every output to a hidden staging file next to its final path
(each through its own atomic writer), then moves them all into place; if any of them fails,
every staged file and every folder it created is removed, so either all outputs appear or
none does, and the error says which failed and that nothing was written.
"""
from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

from ..errors import BufferXError

__all__ = ["Output", "check_outputs", "write_together"]


@dataclass(frozen=True)
class Output:
    """One output file of a command: the option that names it, its path, the allowed extensions (() = any)."""

    option: str
    path: Optional[Path]
    suffixes: tuple[str, ...] = ()

    def __str__(self) -> str:
        return f"{self.option} {self.path}"


def check_outputs(outputs: Iterable[Output], inputs: Iterable[Any] = ()) -> list[Output]:
    """Refuse, before any slow work, outputs that could not be written; returns the ones that are set.

    Refused: an extension not in ``suffixes``, a path that is one of ``inputs`` (paths; other
    objects are ignored) or another output, an existing folder, and a path whose folder neither
    exists as a writable folder nor can be created (its nearest existing parent is not a folder
    or cannot be written into).
    """
    resolved_inputs = {Path(p).resolve() for p in inputs if isinstance(p, (str, os.PathLike))}
    seen: dict[Path, str] = {}
    wanted = []
    for output in outputs:
        if output.path is None:
            continue
        path = Path(output.path)
        if output.suffixes and path.suffix.lower() not in output.suffixes:
            raise BufferXError(f"{output}: the file name must end in {' or '.join(output.suffixes)}")
        resolved = path.resolve()
        if resolved in resolved_inputs:
            raise BufferXError(f"{output}: refusing to overwrite an input cloud")
        if resolved in seen:
            raise BufferXError(f"{output}: the same file is already the {seen[resolved]} output")
        if path.is_dir():
            raise BufferXError(f"{output}: is a folder; give a file name")
        _check_folder(output, resolved.parent)
        seen[resolved] = output.option
        wanted.append(output)
    return wanted


def _check_folder(output: Output, folder: Path) -> None:
    """The folder exists and takes a new file, or its nearest existing parent does (it will be created)."""
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise BufferXError(f"{output}: cannot write there: {existing} is not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):  # created and removed: the probe of writability
            pass
    except OSError as exc:
        where = f"the folder {folder}" if existing == folder else f"the folder {folder} (it does not exist and {existing} takes no new files)"
        raise BufferXError(f"{output}: cannot write into {where}: {exc.strerror or exc}") from None


def write_together(items: Sequence[tuple[Output, Callable[[Path], Any]]]) -> list[Path]:
    """Write every output or none: each ``write(path)`` goes to a staging file, then all are moved into place.

    ``items``: (output, a function writing the file at the path it is given, e.g.
    ``lambda p: write_transform(p, T)``). Returns the final paths. On any failure every
    staged file and every folder made here is removed and a ``BufferXError`` names the
    output that failed and says that no output was written (Ctrl-C: cleaned up, re-raised).
    """
    token = secrets.token_hex(4)
    staged: list[tuple[Path, Path]] = []
    made: list[Path] = []
    current: Optional[Output] = None
    try:
        for output, write in items:
            current = output
            final = Path(output.path)
            made.extend(_make_folders(final.parent))
            staging = final.with_name(f".{final.stem}.bufferx-{token}{final.suffix}")
            staged.append((staging, final))
            write(staging)
        for staging, final in staged:
            os.replace(staging, final)  # same folder: an atomic rename of a complete file
    except BaseException as exc:
        for staging, _ in staged:
            with contextlib.suppress(OSError):
                os.unlink(staging)
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
        if not isinstance(exc, Exception):
            raise
        others = [str(o) for o, _ in items if o is not current]
        also = f" ({', '.join(others)} not written either)" if others else ""
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise BufferXError(f"{current}: could not be written ({detail}); no output file was written{also}") from None
    return [final for _, final in staged]


def _make_folders(folder: Path) -> list[Path]:
    """mkdir -p ``folder``; returns the folders it created, outermost first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        path.mkdir()
    return list(reversed(missing))
