"""How a benchmark task executes: its body (``run_task``) and where it runs (``run_tasks``).

``run_task`` loads both clouds, then times only the method call with ``time.perf_counter``, and
scores the estimate against the ground truth; it never raises for a method's failure. ``run_tasks``
runs the tasks on the one engine of the applications (``bufferx.tools.execution``): in spawned worker
processes (one per worker, killed when a task runs past the timeout), on a Ray cluster, or in this
process (``workers=0``: no timeout, for debugging). Every ``TaskResult`` goes to an ``on_result``
callback as it finishes; what is kept of it is ``runner.py``'s job.
"""
from __future__ import annotations

import importlib
import json
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..datasets import Pair, load_cloud
from .methods import Method, get_method, resolve_peer_voxel

__all__ = [
    "Task",
    "TaskResult",
    "failed_result",
    "import_plugins",
    "run_task",
    "run_tasks",
    "scored_result",
]

# Meta fields of a pair copied into its details record (the RMSE recall needs scene, i, j).
DETAIL_META_KEYS = ("scene", "i", "j", "sequence", "source_frame", "target_frame", "gt_kind")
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
           "success_sym": "0" if pair.T_target_source_gt is not None else "",
           "seconds": "", "num_inliers": "", "error": " ".join(str(error).split())[:MAX_ERROR_CHARS]}
    return TaskResult(row, {**_base_detail(task), "error": row["error"]})


def _checked_transform(T: Any) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"the method returned no finite 4x4 transform (shape {T.shape})")
    return T


def scored_result(task: Task, output, seconds: float, voxel: float | None, voxel_from: str | None,
                  clouds: tuple[np.ndarray, np.ndarray] | None = None) -> TaskResult:
    """Score a method's output against the pair's ground truth -> CSV row + details. clouds: the (source, target)
    points, for the score up to symmetry (``metrics.fits_alike``; its cell stays empty without them)."""
    from .metrics import fits_alike, is_success, registration_errors, rmse_error

    pair = task.pair
    T = _checked_transform(output.T_target_source)
    detail = {**_base_detail(task), "T_target_source": T.tolist(), "seconds": seconds,
              "voxel_size": voxel, "voxel_from": voxel_from, "extra": _jsonable(output.extra)}
    row = {"case_id": pair.case_id, "domain": pair.domain, "method": task.method, "success": "",
           "success_sym": "", "rte": "", "rre": "", "seconds": f"{seconds:.6f}",
           "num_inliers": "" if output.num_inliers is None else str(int(output.num_inliers)), "error": ""}
    if pair.T_target_source_gt is not None:
        rte, rre = registration_errors(T, pair.T_target_source_gt)
        row.update(success="1" if is_success(rte, rre, pair.thresholds) else "0", rte=f"{rte:.6g}", rre=f"{rre:.6g}")
        fit = None if clouds is None else fits_alike(*clouds, T, pair.T_target_source_gt)
        if fit is not None:  # right up to symmetry: strictly right, or fits the target as closely as the truth
            row["success_sym"] = "1" if row["success"] == "1" or fit.alike else "0"
            detail["fit"] = {"estimate_distance": fit.estimate_distance, "truth_distance": fit.truth_distance,
                             "spacing": fit.spacing, "truth_overlap": fit.truth_overlap, "quantile": fit.quantile}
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
        return scored_result(task, output, seconds, voxel, voxel_from, (source, target))
    except (Exception, SystemExit) as exc:  # a crash is a result, never the end of the run
        return failed_result(task, f"{type(exc).__name__}: {exc}")


def _jsonable(value: Any) -> Any:
    """Extras of a method as plain JSON values (numpy scalars/arrays become numbers/lists)."""
    try:
        return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    except (TypeError, ValueError):
        return str(value)


# --------------------------------------------------------------------------- #
# where the tasks run: the one engine (tools/execution.py)
# --------------------------------------------------------------------------- #
def run_tasks(tasks: Sequence[Task], *, workers: int, ray: str | None, threads: int, timeout: float,
              plugins: tuple[str, ...], on_result: Callable[[TaskResult], None]) -> None:
    """``run_task`` on every task: on a Ray cluster (``ray``; as many workers as its CPUs hold), in ``workers``
    processes, or in this process (``workers=0``: no timeout); a lost worker or a timeout is a failed result."""
    from ..tools.execution import Worker, run_tasks as run_on_engine

    run_on_engine(tasks, Worker(run_task, import_plugins, (plugins,), threads), workers=0 if ray else workers,
                  ray=ray, timeout=timeout,
                  on_result=lambda task, result: on_result(result),
                  on_failure=lambda task, error: on_result(failed_result(task, error)))
