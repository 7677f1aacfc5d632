"""The bookkeeping of ``DIR/edges.csv`` during an alignment: one row per registered pair, by scan names.

``EdgeRows`` resumes the finished pairs of an earlier run (a pair that ended in an error is tried
again; given edges are never read back, they come from the caller every time), records every new row
as it finishes (rewriting the file atomically, so an interrupted run loses at most the pairs in flight),
and turns the rows into graph ``Edge``s. ``final_rows`` is the file as the run leaves it: every edge
judged by the graph (``used``, ``reason``) with the registration's bookkeeping.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .graph import Edge
from ...io import parse_transform_text
from .outputs import edge_row, read_edges_csv, write_edges_csv

__all__ = ["EdgeRows", "final_rows", "given_edges"]


class EdgeRows:
    """Rows {(source name, target name): edges.csv row} of one alignment; ``path`` None keeps them in memory."""

    def __init__(self, names: Sequence[str], path: Path | None) -> None:
        self.names = list(names)
        self.index = {name: k for k, name in enumerate(self.names)}
        self.path = path
        self.rows: dict[tuple[str, str], dict[str, str]] = {}
        for row in (read_edges_csv(path) if path else []):
            if row.get("origin", "registered") != "given" and row.get("status") == "ok":
                self.rows[(row["source"], row["target"])] = row
        self.resumed = len(self.rows)
        self.ran = 0

    def __len__(self) -> int:
        return len(self.rows)

    def todo(self, pairs: Iterable[tuple[int, int]]) -> list[tuple[int, int]]:
        """The pairs (source, target) that have no row yet."""
        return [p for p in pairs if (self.names[p[0]], self.names[p[1]]) not in self.rows]

    def done_pairs(self) -> set[tuple[int, int]]:
        """(source, target) indices of every pair with a row."""
        return {(self.index[s], self.index[t]) for s, t in self.rows if s in self.index and t in self.index}

    def add(self, source: int, target: int, row: dict[str, str]) -> None:
        """Record a finished pair (and rewrite edges.csv)."""
        row.update(source=self.names[source], target=self.names[target])
        self.rows[(self.names[source], self.names[target])] = row
        self.ran += 1
        if self.path is not None:
            write_edges_csv(self.path, list(self.rows.values()))

    def edges(self) -> list[Edge]:
        """The rows as graph edges (an error row: an unused edge whose reason is the error)."""
        out = []
        for (s, t), row in self.rows.items():
            if s in self.index and t in self.index:
                out.append(_edge_from_row(row, self.index[s], self.index[t], f"{self.path}: {s} -> {t}"))
        return out


def _edge_from_row(row: dict, s: int, t: int, where: str) -> Edge:
    if row.get("status") != "ok":
        return Edge(s, t, np.full((4, 4), np.nan), 0.0, success=False, used=False,
                    reason=f"error: {row.get('error', '')}", origin=row.get("origin") or "registered")
    T = parse_transform_text(row.get("T_target_source", ""), where)
    alternative = parse_transform_text(row["T_alternative"], where) if row.get("T_alternative") else None
    return Edge(s, t, T, float(row.get("confidence") or 0.0), success=row.get("success") == "1",
                origin=row.get("origin") or "registered", reason=row.get("reason", ""), alternative=alternative)


def given_edges(extra: Iterable[Any], names: Sequence[str]) -> list[Edge]:
    """Caller's edges: ``Edge``s or (source, target, T_target_source, confidence), scans by index or name."""
    names = list(names)
    out = []
    for e in extra:
        if isinstance(e, Edge):
            out.append(Edge(e.source, e.target, np.asarray(e.T_target_source, float), e.confidence, origin="given"))
            continue
        s, t, T, c = e
        s = names.index(s) if isinstance(s, str) else int(s)
        t = names.index(t) if isinstance(t, str) else int(t)
        out.append(Edge(s, t, np.asarray(T, dtype=np.float64), float(c), origin="given"))
    return out


def final_rows(edges: Sequence[Edge], names: Sequence[str], rows: dict[tuple[str, str], dict]) -> list[dict[str, str]]:
    """edges.csv as the run leaves it: every judged edge, with its registration's status, inliers, time, error."""
    out = []
    for e in edges:
        key = (names[e.source], names[e.target])
        extra = {k: v for k, v in rows.get(key, {}).items() if k in ("status", "num_inliers", "seconds", "error",
                                                                       "T_alternative")}
        if e.origin == "given":
            extra["status"] = "ok"
        row = edge_row(e, names, extra)
        if not np.isfinite(np.asarray(e.T_target_source, dtype=float)).all():
            row["T_target_source"] = ""
        out.append(row)
    return out
