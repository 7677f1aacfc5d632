"""Which pairs of scans to register.

Rule (N scans, in the order given):

* N <= ``all_pairs_max`` (12): every pair, N (N - 1) / 2 registrations (66 at N = 12).
* Longer sequences, first pass: each scan against its next ``neighbours`` (k = 2) scans in order,
  (N - 1) + (N - 2) registrations for k = 2, i.e. at most k N.
* Then loop candidates: the first-pass graph gives every scan a position (the centre of its points
  in the world); each scan is paired with the scans more than k apart in order whose centre lies
  within ``loop_radius`` (default: half the scans' median bounding-box diagonal), nearest first, at
  most ``max_loops_per_scan`` (2) per scan, those registered before (a resumed run) included — at most N
  more registrations, and none that ever ran.
  Scans the first pass left unaligned get a ``loop_stride`` fallback: paired with every
  ``loop_stride``-th aligned scan (at most N / stride each).

So a long sequence costs at most (k + 1) N registrations, O(N), not O(N^2). Each registration is
timed as one pair; features are reused per scan (tools/align/run.py).
"""
from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np

__all__ = ["ALL_PAIRS_MAX", "first_pass_pairs", "loop_pairs", "scan_centres"]

ALL_PAIRS_MAX = 12


def first_pass_pairs(n: int, *, all_pairs_max: int = ALL_PAIRS_MAX, neighbours: int = 2) -> list[tuple[int, int]]:
    """(source, target) pairs of the first pass, target earlier in order; scan-local order (i, i+1), (i, i+2), ..."""
    if n <= all_pairs_max:
        return [(j, i) for i, j in itertools.combinations(range(n), 2)]
    return [(i + d, i) for i in range(n) for d in range(1, neighbours + 1) if i + d < n]


def loop_pairs(
    n: int,
    centres: dict[int, np.ndarray],
    done: set[tuple[int, int]],
    *,
    neighbours: int = 2,
    loop_radius: float,
    max_loops_per_scan: int = 2,
    loop_stride: int = 10,
) -> list[tuple[int, int]]:
    """Loop-closure candidates (module docstring) from first-pass world centres {scan: (3,)}."""
    seen = {tuple(sorted(p)) for p in done}
    count = {i: 0 for i in range(n)}
    for i, j in seen:  # loop pairs of an earlier run count toward the limit: a resumed run adds none
        if j - i > neighbours:
            count[i] += 1
            count[j] += 1
    out: list[tuple[int, int]] = []
    aligned = sorted(centres)
    if len(aligned) >= 2:
        ids = np.array(aligned)
        xyz = np.stack([centres[i] for i in aligned])
        candidates = []
        for a in range(len(ids)):
            d = np.linalg.norm(xyz - xyz[a], axis=1)
            for b in np.argsort(d):
                i, j = int(ids[a]), int(ids[b])
                if j - i > neighbours and d[b] <= loop_radius:
                    candidates.append((float(d[b]), j, i))
        for _, j, i in sorted(candidates):
            key = (i, j)
            if key in seen or count[i] >= max_loops_per_scan or count[j] >= max_loops_per_scan:
                continue
            seen.add(key)
            count[i] += 1
            count[j] += 1
            out.append((j, i))
    stranded = [i for i in range(n) if i not in centres]
    for i in stranded:
        for j in aligned[:: max(1, loop_stride)]:
            key = tuple(sorted((i, j)))
            if key not in seen:
                seen.add(key)
                out.append((max(i, j), min(i, j)))
    return out


def scan_centres(poses: dict[int, np.ndarray], local_centres: Sequence[np.ndarray]) -> dict[int, np.ndarray]:
    """World centre of every posed scan: T_world_scan applied to the scan's own centre."""
    return {i: T[:3, :3] @ local_centres[i] + T[:3, 3] for i, T in poses.items()}
