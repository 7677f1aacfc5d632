"""``bufferx align --sequence``: the scans are a trajectory in order, so neighbours in time judge the other edges.

A scene that looks alike under a half turn (a straight street, a corridor) lets a registration return the
half-turned pose with high confidence; several such edges can agree with one another, so the cycle check
alone may keep them (docs/ALGORITHM.md section 12.1: poses that fit alike). A trajectory says more: a scan
turned little from the one before it. Before the pose graph (``graph.solve_graph``), with
``turn_deg`` (``GraphSettings.sequence_turn_deg``, 90 deg: halfway to a half turn):

1. Consecutive edges (scan i + 1 -> i): the pose turning at most ``turn_deg`` is kept, the registration's own
   first, else its alternative (``Edge.alternative``: a distinct pose that fit alike); when neither does, the
   edge is not used.
2. The kept consecutive edges chain into segments of the trajectory. Where a consecutive edge is missing,
   the most confident other edge between the two segments either side whose pose makes the step across the
   gap turn at most ``turn_deg`` joins them.
3. Every other edge whose two scans lie in one segment is compared with the chain between them: of its poses
   the one within ``turn_deg`` of the chain's rotation is kept (its own first), else the edge is not used.
   Drift along a chain is degrees, a wrong half turn about 180, so loop closures far along the sequence are
   judged too. An edge between two adjacent segments is judged by the step it implies across the gap (so a
   scan whose every edge is half-turned, with no alternative, is left unaligned, not placed turned round).

Edges across more than one gap, and every translation, are left to the graph's checks. Each decision is the
edge's ``reason``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from ...geometry import invert_transform
from .graph import Edge, GraphSettings, GraphSolution, _rotation_deg, solve_graph

__all__ = ["SequenceCounts", "sequence_edges", "solve_sequence"]


@dataclass(frozen=True)
class SequenceCounts:
    """What ``sequence_edges`` did: alternatives picked, edges dropped, edges judged against the chain."""

    alternatives_picked: int = 0
    rejected: int = 0
    judged_by_chain: int = 0

    def to_dict(self) -> dict[str, int]:
        return {"alternatives_picked": self.alternatives_picked, "rejected": self.rejected,
                "judged_by_chain": self.judged_by_chain}


def _usable(e: Edge, min_confidence: float) -> bool:
    T = np.asarray(e.T_target_source, dtype=np.float64)
    return e.success and e.confidence >= min_confidence and T.shape == (4, 4) and bool(np.isfinite(T).all())


def _pick(e: Edge, turn_of: Callable[[np.ndarray], float], turn_deg: float, what: str) -> tuple[Edge, str]:
    """Of the edge's poses, the one whose turn ``turn_of(T_target_source)`` (degrees) is at most ``turn_deg``, its
    own first -> (edge, "kept" | "alternative" | "rejected")."""
    own = turn_of(e.T_target_source)
    if own <= turn_deg:
        return e, "kept"
    if e.alternative is not None:
        alt = turn_of(e.alternative)
        if alt <= turn_deg:
            why = f"sequence: the registration's alternative pose ({alt:.0f} deg {what}; its first pose {own:.0f} deg)"
            return replace(e, T_target_source=e.alternative, alternative=e.T_target_source, reason=why), "alternative"
    return replace(e, used=False, reason=f"sequence: {own:.0f} deg {what} (> {turn_deg:g} deg)"), "rejected"


class _Chain:
    """The trajectory as the consecutive edges give it: runs of scans (segments, in order) joined by kept
    consecutive edges, each scan's pose T_segment_scan (4, 4) in its segment's frame (its first scan's)."""

    def __init__(self, n: int, edges: list[Edge], consecutive: dict[int, int]) -> None:
        self.pose = [np.eye(4) for _ in range(n)]
        self.segment = [0] * n
        self.first = [0]  # first scan of every segment
        for i in range(1, n):
            k = consecutive.get(i - 1)
            if k is None:
                self.segment[i] = self.segment[i - 1] + 1
                self.first.append(i)
                continue
            self.segment[i] = self.segment[i - 1]
            self.pose[i] = self.pose[i - 1] @ _toward(edges[k], i - 1)

    def step_turn(self, e: Edge, T_target_source: np.ndarray) -> float:
        """The turn (deg) of the step across the gap between two adjacent segments that the edge, with this pose,
        implies: the gap's last scan before it to its first scan after it."""
        a_scan, b_scan = sorted((e.source, e.target))  # a in the earlier segment
        b_first = self.first[self.segment[b_scan]]
        a_last = b_first - 1
        T_a_b = T_target_source if e.target == a_scan else invert_transform(T_target_source)  # maps b into a
        T_A_B = self.pose[a_scan] @ T_a_b @ invert_transform(self.pose[b_scan])  # segment B into segment A
        step = invert_transform(self.pose[a_last]) @ T_A_B @ self.pose[b_first]
        return _rotation_deg(step[:3, :3])

    def chain_turn(self, e: Edge, T_target_source: np.ndarray) -> float:
        """Degrees between the edge's rotation and the chain's between its scans (one segment)."""
        expected = invert_transform(self.pose[e.target]) @ self.pose[e.source]
        return _rotation_deg(expected[:3, :3].T @ T_target_source[:3, :3])

    def merge(self, later: int, T_A_B: np.ndarray) -> None:
        """Join segment ``later`` to the one before it; T_A_B (4, 4) maps it into the earlier one's frame."""
        for i, seg in enumerate(self.segment):
            if seg == later:
                self.pose[i] = T_A_B @ self.pose[i]
            if seg >= later:
                self.segment[i] = seg - 1
        del self.first[later]


def _toward(e: Edge, scan: int) -> np.ndarray:
    """The edge as T_scan_other (4, 4): maps the other scan's points into ``scan``'s frame."""
    return e.T_target_source if e.target == scan else invert_transform(e.T_target_source)


def sequence_edges(n: int, edges: Sequence[Edge], turn_deg: float, min_confidence: float
                   ) -> tuple[list[Edge], SequenceCounts]:
    """Edges judged by the trajectory (module docstring) -> (edges, counts). Only registered edges are touched."""
    edges = list(edges)
    verdicts: list[str] = []
    no_turn = np.eye(4)
    consecutive: dict[int, int] = {}  # i -> index of the kept edge between scans i + 1 and i
    for k, e in enumerate(edges):
        if e.origin != "registered" or abs(e.source - e.target) != 1 or not _usable(e, min_confidence):
            continue
        edges[k], verdict = _pick(e, lambda T: _rotation_deg(no_turn[:3, :3].T @ T[:3, :3]), turn_deg,
                                  "of turn between scans next in the sequence")
        verdicts.append(verdict)
        low = min(e.source, e.target)
        if verdict != "rejected" and (low not in consecutive or edges[k].confidence > edges[consecutive[low]].confidence):
            consecutive[low] = k
    chain = _Chain(n, edges, consecutive)
    others = [k for k, e in enumerate(edges)
              if e.origin == "registered" and abs(e.source - e.target) != 1 and _usable(e, min_confidence)]
    _bridge(chain, edges, others, turn_deg)
    judged = 0
    for k in others:
        e = edges[k]
        sa, sb = sorted((chain.segment[e.source], chain.segment[e.target]))
        if sa == sb:
            edges[k], verdict = _pick(e, lambda T, e=e: chain.chain_turn(e, T), turn_deg,
                                      f"from the chain of consecutive edges ({abs(e.source - e.target)} steps)")
        elif sb == sa + 1:
            edges[k], verdict = _pick(e, lambda T, e=e: chain.step_turn(e, T), turn_deg,
                                      "of turn it implies across a gap of the chain")
        else:
            continue
        judged += 1
        verdicts.append(verdict)
    return edges, SequenceCounts(verdicts.count("alternative"), verdicts.count("rejected"), judged)


def _bridge(chain: _Chain, edges: list[Edge], candidates: list[int], turn_deg: float) -> None:
    """Join adjacent segments across a missing consecutive edge by the most confident other edge between them
    whose pose (its own or its alternative) makes the step across the gap turn at most ``turn_deg``."""
    later = 1
    while later < len(chain.first):
        best = None
        for k in candidates:
            e = edges[k]
            if sorted((chain.segment[e.source], chain.segment[e.target])) != [later - 1, later]:
                continue
            for T in (e.T_target_source, e.alternative):
                if T is not None and chain.step_turn(e, T) <= turn_deg:
                    if best is None or e.confidence > best[0].confidence:
                        best = (e, T)
                    break
        if best is None:
            later += 1
            continue
        e, T = best
        a_scan, b_scan = sorted((e.source, e.target))
        T_a_b = T if e.target == a_scan else invert_transform(T)
        chain.merge(later, chain.pose[a_scan] @ T_a_b @ invert_transform(chain.pose[b_scan]))


def solve_sequence(n: int, edges: Sequence[Edge], reference: int, settings: GraphSettings, tie_breaker=None
                   ) -> tuple[GraphSolution, SequenceCounts]:
    """``graph.solve_graph`` on the edges the sequence keeps; the ones it drops come back unused, with their reason,
    and a kept alternative pose says so in its edge's reason."""
    judged, counts = sequence_edges(n, edges, settings.sequence_turn_deg, settings.min_confidence)
    swapped = {e.key: e.reason for e in judged if e.used and e.reason.startswith("sequence:")}
    solution = solve_graph(n, [e for e in judged if e.used], reference, settings, tie_breaker)
    solution.edges = [replace(e, reason=f"{e.reason} ({swapped[e.key]})") if e.used and e.key in swapped else e
                      for e in solution.edges] + [e for e in judged if not e.used]
    return solution, counts
