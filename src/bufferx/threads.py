"""How many threads a registration uses: fixed, or chosen by a short probe when shared cores make
more threads slower.

PyTorch and numba default to one thread per core. When another process keeps the cores busy,
threads that wait for each other at every parallel step stall: measured on this project's 2-core
CPU with a second CPU-heavy process running, Mini-SpinNet took 8x longer at 2 threads than at 1
(BENCHMARKS.md, "Threads"). ``ThreadPolicy`` times a tiny network call at 1 thread and at the
maximum, keeps the faster for a few seconds, and sets torch's and numba's thread counts only
for the duration of a registration (the caller's settings come back afterwards).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

RECHECK_SECONDS = 5.0  # machine load changes; the probe costs a few milliseconds


class ThreadPolicy:
    """``fixed`` threads, or (None) the faster of 1 and ``max_threads`` by timing ``probe``."""

    def __init__(self, fixed: int | None, probe: Callable[[], object] | None, max_threads: int | None = None):
        self.fixed = fixed
        self.probe = probe
        self.max_threads = max_threads or torch.get_num_threads()
        self._choice: int | None = None
        self._chosen_at = -float("inf")

    def choose(self) -> int:
        """Thread count for the next registration."""
        if self.fixed:
            return self.fixed
        if self.max_threads <= 1 or self.probe is None:
            return self.max_threads
        now = time.perf_counter()
        if self._choice is None or now - self._chosen_at > RECHECK_SECONDS:
            self._choice = min((1, self.max_threads), key=self._time_probe)
            self._chosen_at = time.perf_counter()
        return self._choice

    def _time_probe(self, threads: int) -> float:
        torch.set_num_threads(threads)
        self.probe()  # warm: first calls at a new thread count pay for thread start-up
        start = time.perf_counter()
        self.probe()
        return time.perf_counter() - start

    @contextmanager
    def applied(self) -> Iterator[int]:
        """Set torch's and numba's thread counts for the block; restore the caller's afterwards."""
        import numba

        previous_torch, previous_numba = torch.get_num_threads(), numba.get_num_threads()
        try:
            threads = self.choose()
            torch.set_num_threads(threads)
            numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
            yield threads
        finally:
            torch.set_num_threads(previous_torch)
            numba.set_num_threads(previous_numba)
