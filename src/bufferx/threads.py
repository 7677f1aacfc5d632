"""How many threads a registration uses: fixed, or chosen by a short probe when shared cores make
more threads slower.

PyTorch and numba default to one thread per core. When another process keeps the cores busy,
threads that wait for each other at every parallel step stall: measured on this project's 2-core
CPU with a second CPU-heavy process running, Mini-SpinNet took 8x longer at 2 threads than at 1
(BENCHMARKS.md, "Threads and memory"). ``ThreadPolicy`` times a tiny network call at 1 thread and at the
maximum, keeps the faster for a few seconds, and sets numba's thread count, and torch's when torch
is loaded, only for the duration of a registration (the caller's settings come back afterwards).
Torch-free: torch is touched only when something else imported it (the torch encoders); the ONNX
Runtime path never loads it.
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

RECHECK_SECONDS = 5.0  # machine load changes; the probe costs a few milliseconds


class ThreadPolicy:
    """``fixed`` threads, or (None) the faster of 1 and ``max_threads`` by timing ``probe``.

    ``max_threads`` defaults to torch's thread count when torch is loaded, else numba's
    ``NUMBA_NUM_THREADS``. ``probe`` sets up its own runtime; the policy sets torch's thread count
    around it only when torch is loaded.
    """

    def __init__(self, fixed: int | None, probe: Callable[[], object] | None, max_threads: int | None = None):
        self.fixed = fixed
        self.probe = probe
        self.max_threads = max_threads or _default_max_threads()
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
        torch = _loaded_torch()
        if torch is not None:
            torch.set_num_threads(threads)
        self.probe()  # warm: first calls at a new thread count pay for thread start-up
        start = time.perf_counter()
        self.probe()
        return time.perf_counter() - start

    @contextmanager
    def applied(self) -> Iterator[int]:
        """Set numba's thread count (and torch's, when torch is loaded) for the block; restore the
        caller's afterwards."""
        import numba

        torch = _loaded_torch()
        previous_torch = torch.get_num_threads() if torch is not None else None
        previous_numba = numba.get_num_threads()
        try:
            threads = self.choose()
            if torch is None and (torch := _loaded_torch()) is not None:  # the probe loaded it
                previous_torch = torch.get_num_threads()
            if torch is not None:
                torch.set_num_threads(threads)
            numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
            yield threads
        finally:
            if torch is not None:
                torch.set_num_threads(previous_torch)
            numba.set_num_threads(previous_numba)


def _loaded_torch():
    """The torch module if something has imported it already, else None (never imports it)."""
    return sys.modules.get("torch")


def _default_max_threads() -> int:
    torch = _loaded_torch()
    if torch is not None:
        return torch.get_num_threads()
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)


def worker_count() -> int:
    """Threads a stage outside the kernels may use now: numba's current count when numba is loaded (inside a
    registration ``ThreadPolicy.applied`` has set it), else the cores this process may run on."""
    numba = sys.modules.get("numba")
    if numba is not None:
        return int(numba.get_num_threads())
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def side_by_side(work: Callable[[Any], Any], items: Sequence[Any], workers: int | None = None) -> list[Any]:
    """``[work(item) for item in items]``, the items side by side on up to ``workers`` threads (None:
    ``worker_count()``); the first item's exception is the one raised. For work that releases the GIL: SciPy's
    KD-tree builds and queries, NumPy's large reductions (the input stage's checks of the two clouds take
    0.65-0.8x the time on two cores) and ONNX Runtime's single-threaded runs of an encoder's batches
    (``nn.onnx_runtime.OnnxEncoder``); the bootstrap's NumPy steps and the verification of a pose and its rival
    (many small KD-tree queries) gained nothing so, and numba's parallel kernels are not made for concurrent
    launches."""
    workers = min(len(items), worker_count() if workers is None else max(1, int(workers)))
    if workers <= 1:
        return [work(item) for item in items]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(work, item) for item in items]
    return [future.result() for future in futures]
