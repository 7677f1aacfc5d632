"""The one reader of pairs CSVs (``read_pairs_csv``), and the ``pairs`` loader built on it.

The shared format (../shared/data/pairs.csv) has the columns ``PAIRS_COLUMNS``:
case_id, domain, source, target, T_target_source (16 numbers, row-major; empty = no ground
truth), gt_kind, success_rte, success_rre_deg (metres, degrees), note. ``bufferx register-many``
also accepts any header with ``source`` and ``target`` (the others optional), and a CSV without
a header of exactly two columns per line, read as source, target.

One set of rules for every caller: column names case-insensitive (a UTF-8 byte-order mark is
ignored); blank lines skipped; cells stripped; paths relative to the CSV's folder unless
absolute; ``case_id`` defaults to "SOURCE -> TARGET" and must be unique; ``T_target_source``
(or ``T_target_source_gt``) checked to be rigid; thresholds by ``thresholds.pair_thresholds``
(the row's own, else the protocol of its domain, else None). Errors name the file and the line.
"""
from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import InputFileError
from ..io import parse_transform_text
from . import ListDataset, Pair, register_dataset
from .thresholds import pair_thresholds

PAIRS_COLUMNS = ("case_id", "domain", "source", "target", "T_target_source",
                 "gt_kind", "success_rte", "success_rre_deg", "note")
_TRANSFORM_COLUMNS = ("t_target_source", "t_target_source_gt")  # the second: an older name


@dataclass(frozen=True)
class PairRow:
    """One row of a pairs CSV: register ``source`` into ``target``'s frame.

    source / target: the paths resolved against the CSV's folder; source_text / target_text:
    as written (a results file repeats them); T_target_source_gt: (4, 4) or None;
    thresholds: (RTE, RRE degrees) or None; line: where the row starts in the file.
    """

    case_id: str
    source: Path
    target: Path
    source_text: str
    target_text: str
    T_target_source_gt: np.ndarray | None = None
    thresholds: tuple[float, float] | None = None
    domain: str = ""
    gt_kind: str = ""
    note: str = ""
    line: int = 0


def read_pairs_csv(path: str | os.PathLike, required: Iterable[str] = ("source", "target")) -> list[PairRow]:
    """The pairs of a CSV (see the module docstring) -> list of ``PairRow`` in file order.

    ``required``: the columns the header must hold; with only source and target required, a
    headerless file of two columns per line is read as source, target.
    """
    path = Path(path)
    required = [column.lower() for column in required]
    records = _records(path)
    if not records:
        raise InputFileError(f"{path}: the pairs CSV is empty; expected a header with source,target columns")
    header = [cell.strip().lower() for cell in records[0][1]]
    missing = [column for column in required if column not in header]
    headerless = set(required) <= {"source", "target"} and all(len(cells) == 2 for _, cells in records)
    if not missing:
        rows = [(line, dict(zip(header, cells))) for line, cells in records[1:]]
    elif headerless:
        rows = [(line, {"source": cells[0], "target": cells[1]}) for line, cells in records]
    else:
        alternative = " or two columns per line (source, target) without a header" if set(required) <= {"source", "target"} else ""
        raise InputFileError(f"{path}: missing columns {missing} in the header {records[0][1]}; "
                             f"expected {', '.join(PAIRS_COLUMNS)} (source and target at least){alternative}")
    pairs: list[PairRow] = []
    seen: dict[str, int] = {}
    for line, record in rows:
        pair = _pair_row(path, record, line)
        if pair.case_id in seen:
            raise InputFileError(f"{path}: line {line}: case {pair.case_id!r} repeats line {seen[pair.case_id]}; "
                                 "each pair must be unique (results are keyed by case_id)")
        seen[pair.case_id] = line
        pairs.append(pair)
    if not pairs:
        raise InputFileError(f"{path}: the pairs CSV has a header but no pairs")
    return pairs


def _records(path: Path) -> list[tuple[int, list[str]]]:
    """The non-blank CSV records of the file with the line each starts on."""
    if not path.is_file():
        raise InputFileError(f"{path}: pairs CSV not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read the pairs CSV: {exc}") from None
    reader = csv.reader(io.StringIO(text, newline=""))
    records = []
    while True:
        start = reader.line_num + 1
        try:
            cells = next(reader)
        except StopIteration:
            return records
        except csv.Error as exc:
            raise InputFileError(f"{path}: line {start}: not valid CSV: {exc}") from None
        if any(cell.strip() for cell in cells):
            records.append((start, cells))


def _pair_row(csv_path: Path, record: dict[str, str], line: int) -> PairRow:
    source_text, target_text = (record.get("source") or "").strip(), (record.get("target") or "").strip()
    case_id = (record.get("case_id") or "").strip()
    where = f"{csv_path}: line {line}" + (f" ({case_id!r})" if case_id else "")
    if not source_text or not target_text:
        raise InputFileError(f"{where}: empty source or target path")
    base = csv_path.parent
    source, target = (Path(p) if Path(p).is_absolute() else base / p for p in (source_text, target_text))
    gt_text = next((record[c] for c in _TRANSFORM_COLUMNS if (record.get(c) or "").strip()), "")
    return PairRow(
        case_id=case_id or f"{source_text} -> {target_text}",
        source=source,
        target=target,
        source_text=source_text,
        target_text=target_text,
        T_target_source_gt=parse_transform_text(gt_text, where),
        thresholds=pair_thresholds(record, where),
        domain=(record.get("domain") or "").strip(),
        gt_kind=record.get("gt_kind") or "",
        note=record.get("note") or "",
        line=line,
    )


@register_dataset("pairs")
class PairsCsv(ListDataset):
    """A pairs CSV in the shared format (``PAIRS_COLUMNS``; case_id, domain, source, target and
    T_target_source required), read by ``read_pairs_csv``. Every row needs thresholds: its own
    success_rte / success_rre_deg, or a domain that names a known protocol family.
    """

    REQUIRED = ("case_id", "domain", "source", "target", "T_target_source")

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        super().__init__([self._pair(row) for row in read_pairs_csv(self.root, self.REQUIRED)])

    def _pair(self, row: PairRow) -> Pair:
        if row.thresholds is None:
            raise InputFileError(f"{self.root}: line {row.line} ({row.case_id!r}): no success_rte / success_rre_deg "
                                 f"and domain {row.domain!r} names no known protocol (rgbd, lidar, modelnet, eth)")
        return Pair(
            case_id=row.case_id,
            domain=row.domain,
            source=row.source,
            target=row.target,
            T_target_source_gt=row.T_target_source_gt,
            thresholds=row.thresholds,
            meta={"gt_kind": row.gt_kind, "note": row.note, "line": row.line},
        )

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root)}
