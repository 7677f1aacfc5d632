"""How a benchmark task executes: its body (``run_task``) and where it runs.

``run_task`` loads both clouds, then times only the method call with ``time.perf_counter``, and
scores the estimate against the ground truth; it never raises for a method's failure. Tasks run in
spawned worker processes (``run_local``: one single-process ``ProcessPoolExecutor`` per worker so
that a task past the timeout can be abandoned by killing its process), on a Ray cluster
(``run_ray``), or in this process (``run_inline``: no timeout, for debugging). Each hands every
``TaskResult`` to an ``on_result`` callback as it finishes; what is kept of it is ``runner.py``'s job.
"""
from __future__ import annotations

import contextlib
import importlib
import json
import os
import signal
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..datasets import Pair, load_cloud
from ..errors import BufferXError, ConfigError, require
from .methods import Method, get_method, resolve_peer_voxel

__all__ = [
    "Task",
    "TaskResult",
    "failed_result",
    "import_plugins",
    "run_inline",
    "run_local",
    "run_ray",
    "run_task",
    "scored_result",
]

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
# Meta fields of a pair copied into its details record (the RMSE recall needs scene, i, j).
DETAIL_META_KEYS = ("scene", "i", "j", "sequence", "source_frame", "target_frame", "gt_kind")
WORKER_STARTUP_TIMEOUT = 300.0
MAX_ERROR_CHARS = 500  # one CSV cell; Ray errors carry whole tracebacks


@dataclass(frozen=True)
class Task:
    """One method on one pair, with the run's seed and peer voxel override."""

    pair: Pair
    method: str
    seed: int
    peer_voxel: float | None = None
    plugins: tuple[str, ...] = ()


@dataclass(frozen=True)
class TaskResult:
    """A CSV row (strings, ``runner.CSV_COLUMNS``) and the task's details record."""

    row: dict[str, str]
    detail: dict[str, Any]


# --------------------------------------------------------------------------- #
# the task body (runs in a worker)
# --------------------------------------------------------------------------- #
_WORKER_METHODS: dict[str, Method] = {}


def import_plugins(plugins: Iterable[str]) -> None:
    """Modules that register extra datasets / methods (imported in every worker too)."""
    for module in plugins:
        importlib.import_module(module)


def _prepared_method(name: str) -> Method:
    if name not in _WORKER_METHODS:
        method = get_method(name)
        method.prepare()
        _WORKER_METHODS[name] = method
    return _WORKER_METHODS[name]


def _base_detail(task: Task) -> dict[str, Any]:
    pair = task.pair
    detail = {"case_id": pair.case_id, "domain": pair.domain, "method": task.method, "seed": task.seed,
              "thresholds": list(pair.thresholds), "has_gt": pair.T_target_source_gt is not None}
    detail.update({k: pair.meta[k] for k in DETAIL_META_KEYS if k in pair.meta})
    if pair.meta.get("info") is not None:
        detail["rmse_p"] = None  # a pair of the RMSE recall; stays None unless an estimate is scored
    return detail


def failed_result(task: Task, error: str) -> TaskResult:
    """The record of a task that crashed, timed out or lost its worker: a failure when GT exists."""
    pair = task.pair
    row = {"case_id": pair.case_id, "domain": pair.domain, "method": task.method,
           "success": "0" if pair.T_target_source_gt is not None else "", "rte": "", "rre": "",
           "seconds": "", "num_inliers": "", "error": " ".join(str(error).split())[:MAX_ERROR_CHARS]}
    return TaskResult(row, {**_base_detail(task), "error": row["error"]})


def _checked_transform(T: Any) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"the method returned no finite 4x4 transform (shape {T.shape})")
    return T


def scored_result(task: Task, output, seconds: float, voxel: float | None, voxel_from: str | None) -> TaskResult:
    """Score a method's output against the pair's ground truth -> CSV row + details."""
    from .metrics import is_success, registration_errors, rmse_error

    pair = task.pair
    T = _checked_transform(output.T_target_source)
    detail = {**_base_detail(task), "T_target_source": T.tolist(), "seconds": seconds,
              "voxel_size": voxel, "voxel_from": voxel_from, "extra": _jsonable(output.extra)}
    row = {"case_id": pair.case_id, "domain": pair.domain, "method": task.method, "success": "",
           "rte": "", "rre": "", "seconds": f"{seconds:.6f}",
           "num_inliers": "" if output.num_inliers is None else str(int(output.num_inliers)), "error": ""}
    if pair.T_target_source_gt is not None:
        rte, rre = registration_errors(T, pair.T_target_source_gt)
        row.update(success="1" if is_success(rte, rre, pair.thresholds) else "0", rte=f"{rte:.6g}", rre=f"{rre:.6g}")
        if pair.meta.get("info") is not None:
            detail["rmse_p"] = rmse_error(T, pair.T_target_source_gt, pair.meta["info"])
    return TaskResult(row, detail)


def run_task(task: Task) -> TaskResult:
    """Load the clouds, time the method call alone, score it. Never raises for a method's failure."""
    import_plugins(task.plugins)
    try:
        method = _prepared_method(task.method)
        source, target = load_cloud(task.pair.source), load_cloud(task.pair.target)
        voxel, voxel_from = (resolve_peer_voxel(task.pair.domain, target, task.peer_voxel)
                             if method.uses_voxel else (None, None))
        start = time.perf_counter()
        output = method.run(source, target, voxel_size=voxel, seed=task.seed)
        seconds = time.perf_counter() - start
        return scored_result(task, output, seconds, voxel, voxel_from)
    except (Exception, SystemExit) as exc:  # a crash is a result, never the end of the run
        return failed_result(task, f"{type(exc).__name__}: {exc}")


def _jsonable(value: Any) -> Any:
    """Extras of a method as plain JSON values (numpy scalars/arrays become numbers/lists)."""
    try:
        return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    except (TypeError, ValueError):
        return str(value)


# --------------------------------------------------------------------------- #
# worker processes
# --------------------------------------------------------------------------- #
def _init_worker(threads: int, plugins: tuple[str, ...]) -> None:
    """Worker initializer: thread limits before torch is imported, then the plug-ins."""
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)
    import_plugins(plugins)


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


class _Slot:
    """One worker: a single-process pool, so that a stuck task can be abandoned by killing that process."""

    def __init__(self, threads: int, plugins: tuple[str, ...]) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_init_worker, initargs=(threads, plugins))
        self.ready = self.pool.submit(_worker_ready)
        self.pid: int | None = None
        self.future = None
        self.task: Task | None = None
        self.started = 0.0

    def wait_ready(self) -> None:
        try:
            self.pid = self.ready.result(timeout=WORKER_STARTUP_TIMEOUT)
        except Exception as exc:
            self.close(kill=True)
            raise BufferXError(f"a benchmark worker process failed to start: {type(exc).__name__}: {exc}") from None

    def submit(self, task: Task) -> None:
        self.task, self.started = task, time.monotonic()
        self.future = self.pool.submit(run_task, task)

    def close(self, kill: bool = False) -> None:
        if kill and self.pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(self.pid, getattr(signal, "SIGKILL", signal.SIGTERM))
        self.pool.shutdown(wait=not kill, cancel_futures=True)


def _start_slots(count: int, threads: int, plugins: tuple[str, ...]) -> list[_Slot]:
    slots = [_Slot(threads, plugins) for _ in range(count)]  # all start in parallel
    for slot in slots:
        slot.wait_ready()
    return slots


def run_local(tasks: Sequence[Task], workers: int, threads: int, timeout: float,
               plugins: tuple[str, ...], on_result: Callable[[TaskResult], None]) -> None:
    from concurrent.futures import FIRST_COMPLETED, wait

    pending = deque(tasks)
    with _thread_env(threads):
        # None marks a worker killed after a timeout or a crash; it is restarted when work is left
        slots: list[_Slot | None] = list(_start_slots(min(workers, len(pending)), threads, plugins))
        try:
            while pending or any(s is not None and s.future is not None for s in slots):
                for k, slot in enumerate(slots):
                    if pending and slot is None:
                        slot = slots[k] = _start_slots(1, threads, plugins)[0]
                    if slot is not None and slot.future is None and pending:
                        slot.submit(pending.popleft())
                busy = [s for s in slots if s is not None and s.future is not None]
                next_deadline = min(s.started + timeout for s in busy) - time.monotonic()
                wait([s.future for s in busy], timeout=min(max(next_deadline, 0.0), 1.0),
                     return_when=FIRST_COMPLETED)
                for k, slot in enumerate(slots):
                    if slot is None or slot.future is None:
                        continue
                    if slot.future.done():
                        try:
                            result = slot.future.result()
                            slot.future = None
                        except Exception as exc:  # the worker process died (segfault, out of memory)
                            result = failed_result(slot.task, f"worker process died: {type(exc).__name__}: {exc}")
                            slot.close(kill=True)
                            slots[k] = None
                        on_result(result)
                    elif time.monotonic() - slot.started > timeout:
                        slot.close(kill=True)
                        slots[k] = None
                        on_result(failed_result(slot.task, f"timeout: no result after {timeout:g} s"))
        finally:
            for slot in slots:
                if slot is not None:
                    slot.close(kill=slot.future is not None)


def _ray_task(task: Task, threads: int) -> TaskResult:
    """Body of the Ray remote function: limit threads once per Ray worker, then the common task."""
    if not os.environ.get("BUFFERX_BENCH_WORKER"):
        _init_worker(threads, task.plugins)
        os.environ["BUFFERX_BENCH_WORKER"] = "1"
    return run_task(task)


def run_ray(tasks: Sequence[Task], address: str, threads: int, timeout: float,
             on_result: Callable[[TaskResult], None]) -> None:
    ray = require("ray", "ray", "running the benchmark with --ray")
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=None if address == "local" else address)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ConfigError(f"--ray {address}: cannot start or reach a Ray cluster: {exc}") from None
    try:
        remote = ray.remote(num_cpus=threads, max_retries=0)(_ray_task)
        capacity = max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        pending = deque(tasks)
        running: dict[Any, tuple[Task, float]] = {}
        while pending or running:
            while pending and len(running) < capacity:
                task = pending.popleft()
                running[remote.remote(task, threads)] = (task, time.monotonic())
            next_deadline = min(start + timeout for _, start in running.values()) - time.monotonic()
            ready, _ = ray.wait(list(running), num_returns=1, timeout=min(max(next_deadline, 0.0), 1.0))
            for ref in ready:
                task, _ = running.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # worker died or the task was cancelled
                    result = failed_result(task, f"ray task failed: {type(exc).__name__}: {exc}")
                on_result(result)
            for ref, (task, start) in list(running.items()):
                if time.monotonic() - start > timeout:
                    ray.cancel(ref, force=True)
                    running.pop(ref)
                    on_result(failed_result(task, f"timeout: no result after {timeout:g} s"))
    finally:
        if started_here:
            ray.shutdown()


def run_inline(tasks: Sequence[Task], on_result: Callable[[TaskResult], None]) -> None:
    for task in tasks:
        on_result(run_task(task))
