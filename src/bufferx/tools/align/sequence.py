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
   judged too. An edge of at most ``neighbours`` steps must also be within ``sequence_shift_voxels`` (5) voxels
   times sqrt(steps) of the chain's translation: over a few steps the chain of consecutive edges is the more
   accurate (on a simulated street, consecutive edges were off by millimetres, some two-step edges by 0.4-1.7 m
   in height, which the set-wide tolerance, 3 % of a 120 m scan's diagonal, lets through). An edge between
   two adjacent segments is judged by the step it implies across the gap (so a scan whose every edge is
   half-turned, with no alternative, is left unaligned, not placed turned round).

Edges across more than one gap, and the translation of longer edges, are left to the graph's checks. Each decision is the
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
    consecutive: tuple[int, ...] = ()  # indices of the kept consecutive edges

    def to_dict(self) -> dict[str, int]:
        return {"alternatives_picked": self.alternatives_picked, "rejected": self.rejected,
                "judged_by_chain": self.judged_by_chain}


def _usable(e: Edge, min_confidence: float) -> bool:
    """An edge the graph would use (``graph.select_edges``: a pose, confidence at least ``min_confidence``)."""
    T = np.asarray(e.T_target_source, dtype=np.float64)
    return e.confidence >= min_confidence and T.shape == (4, 4) and bool(np.isfinite(T).all())


def _pick(e: Edge, misfit: Callable[[np.ndarray], tuple[float, str]], what: str) -> tuple[Edge, str]:
    """Of the edge's poses, the first that fits: ``misfit(T_target_source)`` -> (share of the bound, at most 1 when
    it fits; "how far" in words); its own pose first -> (edge, "kept" | "alternative" | "rejected")."""
    own, own_text = misfit(e.T_target_source)
    if own <= 1.0:
        return e, "kept"
    if e.alternative is not None:
        alt, alt_text = misfit(e.alternative)
        if alt <= 1.0:
            why = f"sequence: the registration's alternative pose ({alt_text} {what}; its first pose {own_text})"
            return replace(e, T_target_source=e.alternative, alternative=e.T_target_source, reason=why), "alternative"
    return replace(e, used=False, reason=f"sequence: {own_text} {what}"), "rejected"


def _turn_misfit(turn: float, turn_deg: float) -> tuple[float, str]:
    return turn / turn_deg, f"{turn:.0f} deg" + (f" (> {turn_deg:g})" if turn > turn_deg else "")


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

    def chain_difference(self, e: Edge, T_target_source: np.ndarray) -> tuple[float, float]:
        """(degrees, shift) between the edge's pose and the chain's between its scans (one segment)."""
        D = invert_transform(invert_transform(self.pose[e.target]) @ self.pose[e.source]) @ T_target_source
        return _rotation_deg(D[:3, :3]), float(np.linalg.norm(D[:3, 3]))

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


def sequence_edges(n: int, edges: Sequence[Edge], turn_deg: float, min_confidence: float,
                   shift_per_step: float | None = None, short_span: int = 2) -> tuple[list[Edge], SequenceCounts]:
    """Edges judged by the trajectory (module docstring) -> (edges, counts). Only registered edges are touched.

    shift_per_step: an edge at most ``short_span`` steps long may also be at most ``shift_per_step * sqrt(steps)``
    from the chain's translation (None: no translation bound)."""
    edges = list(edges)
    verdicts: list[str] = []
    consecutive: dict[int, int] = {}  # i -> index of the kept edge between scans i + 1 and i
    for k, e in enumerate(edges):
        if e.origin != "registered" or abs(e.source - e.target) != 1 or not _usable(e, min_confidence):
            continue
        edges[k], verdict = _pick(e, lambda T: _turn_misfit(_rotation_deg(T[:3, :3]), turn_deg),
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
            steps = abs(e.source - e.target)
            shift_tol = shift_per_step * np.sqrt(steps) if shift_per_step and steps <= short_span else None
            edges[k], verdict = _pick(e, lambda T, e=e, tol=shift_tol: _chain_misfit(chain.chain_difference(e, T),
                                                                                      turn_deg, tol),
                                      f"from the chain of consecutive edges ({steps} steps)")
        elif sb == sa + 1:
            edges[k], verdict = _pick(e, lambda T, e=e: _turn_misfit(chain.step_turn(e, T), turn_deg),
                                      "of turn it implies across a gap of the chain")
        else:
            continue
        judged += 1
        verdicts.append(verdict)
    return edges, SequenceCounts(verdicts.count("alternative"), verdicts.count("rejected"), judged,
                                 tuple(sorted(consecutive.values())))


def _chain_misfit(difference: tuple[float, float], turn_deg: float, shift_tol: float | None) -> tuple[float, str]:
    turn, shift = difference
    ratio, text = _turn_misfit(turn, turn_deg)
    if shift_tol is None:
        return ratio, text
    over = f" (> {shift_tol:.3g})" if shift > shift_tol else ""
    return max(ratio, shift / shift_tol), f"{text} / {shift:.3g}{over}"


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


def solve_sequence(n: int, edges: Sequence[Edge], reference: int, settings: GraphSettings, tie_breaker=None, *,
                   shift_per_step: float | None = None, short_span: int = 2) -> tuple[GraphSolution, SequenceCounts]:
    """``graph.solve_graph`` on the edges the sequence keeps; the ones it drops come back unused, with their reason,
    and a kept alternative pose says so in its edge's reason."""
    judged, counts = sequence_edges(n, edges, settings.sequence_turn_deg, settings.min_confidence,
                                    shift_per_step, short_span)
    swapped = {e.key: e.reason for e in judged if e.used and e.reason.startswith("sequence:")}
    judged = [replace(e, weight=settings.sequence_weight) if k in counts.consecutive else e for k, e in enumerate(judged)]
    solution = solve_graph(n, [e for e in judged if e.used], reference, settings, tie_breaker)
    solution.edges = [replace(e, reason=f"{e.reason} ({swapped[e.key]})") if e.used and e.key in swapped else e
                      for e in solution.edges] + [e for e in judged if not e.used]
    return solution, counts
