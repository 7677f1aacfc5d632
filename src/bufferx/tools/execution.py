"""Where work runs: this process, spawned worker processes or a Ray cluster. The one engine of
``bufferx benchmark`` (``bench/execution.py``), ``bufferx align`` (``tools/align/registration.py``) and
``bufferx register-many`` (``tools/batch.py``).

A ``Worker`` says what every worker runs: its thread limits (``threads``: torch and the BLAS / OpenMP
pools, set before torch is imported), then ``setup(*args)`` once when it starts (a loaded model, say,
kept in the worker's module state), then ``body(task)`` for every task it is given; ``body`` and
``setup`` are module-level functions, so that they reach a spawned process or a Ray worker by name.

``run_tasks`` hands the tasks to ``workers`` spawned processes (each a single-process pool, so that a
task past ``timeout`` can be abandoned by killing its process; a new one starts when work is left),
to actors on a Ray cluster (``ray``: an address, "auto" for a running cluster, "local" for a fresh
local one that is stopped afterwards; at most ``workers`` actors, 0 = as many as the cluster's CPUs
hold at ``threads`` each; killed and replaced the same way), or, with ``workers=0`` and no ``ray``,
runs ``body`` in this process (no setup, no timeout). Each task's result goes to
``on_result(task, result)`` as it finishes; a task whose worker died or that ran past ``timeout``
goes to ``on_failure(task, message)``: the run goes on.
"""
from __future__ import annotations

import contextlib
import os
import signal
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from ..errors import BufferXError, ConfigError, require

__all__ = ["THREAD_ENV_VARS", "Worker", "run_tasks", "sum_per_process"]

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
WORKER_STARTUP_TIMEOUT = 300.0

OnResult = Callable[[Any, Any], None]
OnFailure = Callable[[Any, str], None]


@dataclass(frozen=True)
class Worker:
    """What a worker runs: ``setup(*args)`` once after its thread limits, then ``body(task)`` per task."""

    body: Callable[[Any], Any]
    setup: Callable[..., Any] | None = None
    args: tuple = ()
    threads: int = 1


def run_tasks(tasks: Iterable[Any], worker: Worker, *, workers: int, on_result: OnResult, on_failure: OnFailure,
              ray: str | None = None, timeout: float | None = None) -> None:
    """Run ``worker.body`` on every task (see the module docstring for where and how)."""
    tasks = list(tasks)
    if not tasks:
        return
    if ray:
        with _ray_session(ray) as ray_module:
            capacity = max(1, int(ray_module.cluster_resources().get("CPU", 1) // worker.threads))
            count = min(workers, capacity) if workers > 0 else capacity
            actor = ray_module.remote(num_cpus=worker.threads)(_Actor)
            _schedule(tasks, lambda n: _start(_RaySlot, n, ray_module, actor, worker),
                      lambda busy, tick: _RaySlot.wait(ray_module, busy, tick), count, timeout, on_result, on_failure)
    elif workers <= 0:
        for task in tasks:
            on_result(task, worker.body(task))
    else:
        with _thread_env(worker.threads):
            _schedule(tasks, lambda n: _start(_ProcessSlot, n, worker), _ProcessSlot.wait, workers, timeout,
                      on_result, on_failure)


def sum_per_process(stats: dict[int, dict]) -> dict[str, int]:
    """Counters kept per worker process ({pid: {name: count}}) summed over processes, plus ``processes``."""
    total: dict[str, int] = {}
    for counters in stats.values():
        for k, v in counters.items():
            total[k] = total.get(k, 0) + int(v)
    if stats:
        total["processes"] = len(stats)
    return total


# --------------------------------------------------------------------------- #
# the one scheduling loop
# --------------------------------------------------------------------------- #
def _schedule(tasks: list, start: Callable[[int], list], wait: Callable[[list, float | None], None], count: int,
              timeout: float | None, on_result: OnResult, on_failure: OnFailure) -> None:
    """Keep ``count`` slots busy; a slot whose worker died or timed out is closed and, while work is left, replaced."""
    pending = deque(tasks)
    slots: list[Any] = list(start(min(count, len(pending))))  # None: a closed slot
    try:
        while pending or any(s is not None and s.task is not None for s in slots):
            for k, slot in enumerate(slots):
                if pending and slot is None:
                    slot = slots[k] = start(1)[0]
                if slot is not None and slot.task is None and pending:
                    slot.submit(pending.popleft())
            busy = [s for s in slots if s is not None and s.task is not None]
            tick = None if timeout is None else min(max(min(s.started + timeout for s in busy) - time.monotonic(),
                                                        0.0), 1.0)
            wait(busy, tick)
            for k, slot in enumerate(slots):
                if slot is None or slot.task is None:
                    continue
                task = slot.task
                if slot.done():
                    try:
                        result = slot.result()
                    except Exception as exc:  # the worker died (segfault, out of memory, killed)
                        slot.close(kill=True)
                        slots[k] = None
                        on_failure(task, f"{slot.died}: {type(exc).__name__}: {exc}")
                    else:
                        on_result(task, result)
                elif timeout is not None and time.monotonic() - slot.started > timeout:
                    slot.close(kill=True)
                    slots[k] = None
                    on_failure(task, f"timeout: no result after {timeout:g} s")
    finally:
        for slot in slots:
            if slot is not None:
                slot.close(kill=slot.task is not None)


def _start(kind, count: int, *args) -> list:
    slots = [kind(*args) for _ in range(count)]  # all start in parallel
    for k, slot in enumerate(slots):
        try:
            slot.wait_ready()
        except BaseException:
            for other in slots[k:]:
                other.close(kill=True)
            raise
    return slots


def _start_worker(worker: Worker) -> None:
    """In a new worker: thread limits before torch is imported, then the setup."""
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(worker.threads)
    import torch

    torch.set_num_threads(worker.threads)
    if worker.setup is not None:
        worker.setup(*worker.args)


def _worker_ready() -> int:
    return os.getpid()


@contextlib.contextmanager
def _thread_env(threads: int):
    """Spawned children copy the parent's environment: set the thread limits while they start."""
    saved = {var: os.environ.get(var) for var in THREAD_ENV_VARS}
    os.environ.update({var: str(threads) for var in THREAD_ENV_VARS})
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


# --------------------------------------------------------------------------- #
# a slot: one worker process, or one Ray actor
# --------------------------------------------------------------------------- #
class _ProcessSlot:
    """One spawned process (a single-process pool), so that a stuck task can be abandoned by killing it."""

    died = "worker process died"

    def __init__(self, worker: Worker) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.body = worker.body
        self.pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_start_worker, initargs=(worker,))
        self.ready = self.pool.submit(_worker_ready)
        self.pid: int | None = None
        self.future = None
        self.task: Any = None
        self.started = 0.0

    def wait_ready(self) -> None:
        try:
            self.pid = self.ready.result(timeout=WORKER_STARTUP_TIMEOUT)
        except Exception as exc:
            self.close(kill=True)
            raise BufferXError(f"a worker process failed to start: {type(exc).__name__}: {exc}") from None

    def submit(self, task: Any) -> None:
        self.task, self.started = task, time.monotonic()
        self.future = self.pool.submit(self.body, task)

    def done(self) -> bool:
        return self.future.done()

    def result(self) -> Any:
        result = self.future.result()
        self.task = self.future = None
        return result

    def close(self, kill: bool = False) -> None:
        if kill and self.pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(self.pid, getattr(signal, "SIGKILL", signal.SIGTERM))
        self.pool.shutdown(wait=not kill, cancel_futures=True)

    @staticmethod
    def wait(busy: list["_ProcessSlot"], tick: float | None) -> None:
        from concurrent.futures import FIRST_COMPLETED, wait

        wait([s.future for s in busy], timeout=tick, return_when=FIRST_COMPLETED)


class _Actor:
    """The Ray actor of a slot: the worker's thread limits and setup once, then its body per task."""

    def __init__(self, worker: Worker) -> None:
        _start_worker(worker)
        self.body = worker.body

    def ready(self) -> int:
        return os.getpid()

    def run(self, task: Any) -> Any:
        return self.body(task)


class _RaySlot:
    """One Ray actor; killed (and replaced while work is left) when its task runs past the timeout."""

    died = "ray task failed"

    def __init__(self, ray: Any, actor: Any, worker: Worker) -> None:
        self.ray = ray
        self.actor = actor.remote(worker)
        self.ready = self.actor.ready.remote()
        self.ref = None
        self.finished = False
        self.task: Any = None
        self.started = 0.0

    def wait_ready(self) -> None:
        try:
            self.ray.get(self.ready, timeout=WORKER_STARTUP_TIMEOUT)
        except Exception as exc:
            self.close(kill=True)
            raise BufferXError(f"a Ray worker failed to start: {type(exc).__name__}: {exc}") from None

    def submit(self, task: Any) -> None:
        self.task, self.started, self.finished = task, time.monotonic(), False
        self.ref = self.actor.run.remote(task)

    def done(self) -> bool:
        return self.finished

    def result(self) -> Any:
        result = self.ray.get(self.ref)
        self.task = self.ref = None
        return result

    def close(self, kill: bool = False) -> None:
        with contextlib.suppress(Exception):  # an actor that died already
            self.ray.kill(self.actor, no_restart=True)

    @staticmethod
    def wait(ray: Any, busy: list["_RaySlot"], tick: float | None) -> None:
        refs = {s.ref: s for s in busy}
        ray.wait(list(refs), num_returns=1, timeout=tick)
        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0)
        for ref in ready:
            refs[ref].finished = True


@contextlib.contextmanager
def _ray_session(address: str):
    """The Ray module, connected to ``address``; a cluster started here is shut down afterwards."""
    ray = require("ray", "ray", f"--ray {address}")
    started_here = not ray.is_initialized()
    if started_here:
        try:
            # a local cluster's workers at the caller's priority: Ray's default niceness 15 lets every other process
            # on a shared machine starve them (measured: an align worker got under 10 % of a core at load 10)
            local = {"_system_config": {"worker_niceness": 0}} if address == "local" else {}
            ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False,
                     **local)
        except Exception as exc:  # noqa: BLE001 - ConnectionError, RuntimeError, ValueError, ...
            raise ConfigError(f"--ray {address}: cannot start or reach a Ray cluster: {exc}") from None
    try:
        yield ray
    finally:
        if started_here:
            ray.shutdown()
