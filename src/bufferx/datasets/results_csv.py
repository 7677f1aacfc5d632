"""The one reader / writer of resumable results CSVs: ``bufferx register-many``'s results file and
the benchmark's results.csv, each a ``ResultsCsv`` with its own columns.

A results CSV is a header and one row per finished task, identified by its ``key`` cells. A run
reads the rows already there (``read``) and skips their tasks; it rewrites the whole file
atomically (``write``) or appends each finished row to it (``journal``). An existing file without
the ``required`` columns belongs to something else and is refused, never overwritten. On reading,
a row with another number of cells than the header (a line cut by a killed run) or an empty key
is dropped.
"""
from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from ..errors import BufferXError, InputFileError
from ..io import atomic_write


@dataclass(frozen=True)
class ResultsCsv:
    """The layout of one kind of results CSV.

    name: what it is called in messages ("register-many results file"); columns: written in this
    order (missing cells empty, others ignored); key: the cells that identify a row; required: the
    columns an existing file must hold to be resumed (default: ``columns``); refusal: the error
    raised for a file that is not one.
    """

    name: str
    columns: tuple[str, ...]
    key: tuple[str, ...]
    required: tuple[str, ...] | None = None
    refusal: type[BufferXError] = InputFileError

    def read(self, path: str | os.PathLike) -> list[dict[str, str]]:
        """The complete rows of an existing file, by its own header ([] when there is none or it is empty)."""
        path = Path(path)
        if not path.exists():
            return []
        try:
            with path.open(newline="", encoding="utf-8") as handle:
                reader = csv.reader(handle)
                header = next(reader, None)
                records = list(reader)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise InputFileError(f"{path}: cannot read the {self.name} to resume it: {exc}") from None
        if header is None:
            return []
        required = self.columns if self.required is None else self.required
        if not set(required) <= set(header):
            raise self.refusal(f"{path}: exists but is not a {self.name} (columns {header}; expected "
                               f"{list(required)}); refusing to overwrite it — choose another --out")
        rows = [dict(zip(header, record)) for record in records if len(record) == len(header)]
        return [row for row in rows if all(row[k] for k in self.key)]

    def text(self, rows: Iterable[dict[str, Any]], header: bool = True) -> str:
        """The CSV text of ``rows`` (``columns`` in order), with the header line or without."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
        if header:
            writer.writeheader()
        writer.writerows(rows)
        return buffer.getvalue()

    def write(self, path: str | os.PathLike, rows: Iterable[dict[str, Any]]) -> Path:
        """Rewrite the whole file atomically: the header and ``rows``."""
        return atomic_write(path, self.text(rows))

    def journal(self, path: str | os.PathLike, *side_files: str | os.PathLike) -> "ResultsJournal":
        """An appender of finished rows to ``path`` (already holding its header) and of a line each
        to ``side_files`` (e.g. a details.jsonl)."""
        return ResultsJournal(self, Path(path), tuple(Path(p) for p in side_files))


class ResultsJournal:
    """Appends each finished row to a results CSV, and its side lines to the side files, each
    flushed and fsynced.

    Appended, not rewritten, so that a killed run keeps every finished task; the owner rewrites
    the files atomically at the start and the end, and a line cut by a kill is dropped on resume.
    The CSV row is written last: it marks the task done, so a kill between the lines redoes the
    task instead of losing its side lines.
    """

    def __init__(self, results: ResultsCsv, path: Path, side_files: tuple[Path, ...] = ()) -> None:
        self._results = results
        self._handles = []
        try:
            for file in (*side_files, path):
                self._handles.append(file.open("a", newline="", encoding="utf-8"))
        except OSError:
            self.close()
            raise

    def append(self, row: dict[str, Any], *side_lines: str) -> None:
        """``side_lines``: one text per side file (newline included), written before the row."""
        if len(side_lines) != len(self._handles) - 1:
            raise ValueError(f"{len(side_lines)} side lines for {len(self._handles) - 1} side files")
        for handle, text in zip(self._handles, (*side_lines, self._results.text([row], header=False))):
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())

    def close(self) -> None:
        for handle in self._handles:
            handle.close()

    def __enter__(self) -> "ResultsJournal":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

