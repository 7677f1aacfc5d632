"""Many registrations with one loaded model: ``bufferx.register_many`` / ``bufferx register-many``.

Sits on top of the pipeline (the algorithm never imports it). Reads a CSV of pairs,
registers each with one ``BufferX`` object, and keeps a results CSV that is
rewritten atomically after every pair, so an interrupted run resumes where it
stopped: rows already in the results file are skipped. A pair that fails (a bad
file, a degenerate cloud, anything) becomes a row with its error; the run goes on.

Pairs CSV: a header with ``source`` and ``target`` columns (paths relative to the
CSV's folder, or absolute) and optionally ``case_id``, ``T_target_source`` (16
numbers, row-major: the ground truth, to report errors) and ``success_rte`` /
``success_rre_deg`` (thresholds; when empty, the protocol of the row's ``domain``) — the
shared ``pairs.csv`` format. A CSV without a header of exactly two columns is read as
source, target. Read by ``bufferx.datasets.read_pairs_csv``, the reader the benchmark uses too;
the results file by ``bufferx.datasets.ResultsCsv``.

Pairs that share a target run one after the other and the target file is read once (per worker).
``workers`` / ``ray`` run the pairs on the applications' one engine (``bufferx.tools.execution``):
worker processes or Ray actors, each loading the model once; every finished pair's row is written
as it arrives, so resuming works the same.
"""
from __future__ import annotations

import os
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..config import BufferXConfig, resolve_config
from ..datasets import PairRow, ResultsCsv, read_pairs_csv
from ..datasets.thresholds import is_success
from ..errors import BufferXError, ConfigError
from ..geometry import transform_errors
from ..io import read_points
from .execution import Worker, run_tasks, sum_per_process
from .progress import ProgressBar

__all__ = ["RESULT_COLUMNS", "BatchPair", "BatchSummary", "CloudCache", "read_pairs_csv", "read_results_csv",
           "register_many"]

RESULT_COLUMNS = (
    "case_id", "source", "target", "status", "success", "confidence", "num_inliers", "num_correspondences",
    "voxel_size", "mode", "seconds", "T_target_source", "rte", "rre_deg", "gt_success",
    "refine_fitness", "refine_inlier_rmse", "failure_reason", "error",
)


# One row of the pairs CSV: register ``source`` into ``target``'s frame (``bufferx.datasets.PairRow``:
# case_id, source, target, source_text, target_text, T_target_source_gt, thresholds, ...).
BatchPair = PairRow

RESULTS = ResultsCsv("register-many results file", RESULT_COLUMNS, key=("case_id",), required=("case_id", "status"))


@dataclass(frozen=True)
class BatchSummary:
    """What ``register_many`` did. ``rows``: every row of the results file, in the pairs CSV's order."""

    out: Path
    total: int
    ran: int
    skipped: int
    errors: int
    successes: int
    gt_successes: int | None
    cloud_reads: int
    feature_cache: dict[str, int]
    rows: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "total": self.total, "ran": self.ran, "skipped": self.skipped,
                "errors": self.errors, "successes": self.successes, "gt_successes": self.gt_successes,
                "cloud_reads": self.cloud_reads, "feature_cache": dict(self.feature_cache)}


# --------------------------------------------------------------------------- #
# the results
# --------------------------------------------------------------------------- #
def read_results_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    """Rows of an existing results file ([] when there is none); refuses a file that is not one."""
    return RESULTS.read(path)


# --------------------------------------------------------------------------- #
# clouds read once
# --------------------------------------------------------------------------- #
class CloudCache:
    """Least-recently-used cache of clouds read from files: (N, 3) float64, read-only.

    Keyed by the resolved path and the file's size and modification time, so an edited
    file is read again. A file that failed to read fails again without a second read.
    """

    def __init__(self, max_entries: int = 2, reader: Callable[[Path], np.ndarray] | None = None) -> None:
        self.max_entries = max(1, int(max_entries))
        self._read = reader or read_points
        self._entries: OrderedDict[tuple, np.ndarray | BaseException] = OrderedDict()
        self.reads = 0

    def load(self, path: Path) -> np.ndarray:
        key = self._key(path)
        if key not in self._entries:
            self.reads += 1
            try:
                points = np.array(self._read(path), dtype=np.float64)
                points.setflags(write=False)  # shared by several pairs: nobody may write into it
                value: np.ndarray | BaseException = points
            except BufferXError as exc:
                value = exc
            self._entries[key] = value
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)
        self._entries.move_to_end(key)
        value = self._entries[key]
        if isinstance(value, BaseException):
            raise value
        return value

    @staticmethod
    def _key(path: Path) -> tuple:
        resolved = Path(path).resolve()
        try:
            stat = resolved.stat()
            return (str(resolved), stat.st_size, stat.st_mtime_ns)
        except OSError:
            return (str(resolved), None, None)  # missing: the reader raises the error the user sees


# --------------------------------------------------------------------------- #
# the loop
# --------------------------------------------------------------------------- #
def register_many(
    pairs_csv: str | os.PathLike,
    out_csv: str | os.PathLike,
    *,
    preset: str = "default",
    config: BufferXConfig | None = None,
    seed: int = 0,
    weights: str | None = None,
    device: str = "auto",
    refine: str | None = None,
    pipeline: Any = None,
    retry_errors: bool = False,
    workers: int = 0,
    ray: str | None = None,
    progress: bool = False,
    console: Any = None,
) -> BatchSummary:
    """Register every pair of ``pairs_csv`` with one loaded model; write/resume ``out_csv``.

    Results columns: ``RESULT_COLUMNS`` (``T_target_source`` as 16 numbers row-major, mapping
    source into target; ``rte`` / ``rre_deg`` / ``gt_success`` when the CSV has ground truth).
    Rows already in ``out_csv`` are skipped (``retry_errors`` redoes the error rows). The file is
    rewritten atomically after every pair. ``pipeline``: a ready ``BufferX`` (or anything with
    ``register(source, target, seed=)``) instead of one built from preset/config/weights/device/refine.
    ``workers``: that many worker processes, each with one loaded model (0: this process); ``ray``: on a
    Ray cluster instead (an address, "auto", or "local" for a fresh local one; ``workers`` caps its actors).
    ``progress``: a rich progress bar on ``console`` (default: stderr).
    """
    pairs_csv, out_csv = Path(pairs_csv), Path(out_csv)
    if workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {workers}")
    if pipeline is not None and (workers > 0 or ray):
        raise ConfigError("register-many: a given pipeline runs in this process only; leave workers / ray unset")
    pairs = read_pairs_csv(pairs_csv)
    _refuse_overwriting_inputs(out_csv, pairs_csv, pairs)
    previous = {row["case_id"]: row for row in read_results_csv(out_csv)}
    done = {case: row for case, row in previous.items() if not (retry_errors and row.get("status") == "error")}
    todo = [pair for pair in pairs if pair.case_id not in done]
    # pairs sharing a target run back to back, so its file is read once (stable: CSV order within a target)
    todo.sort(key=lambda pair: str(pair.target.resolve()))

    order = {pair.case_id: k for k, pair in enumerate(pairs)}
    results = dict(done)

    def rows_in_order() -> list[dict[str, str]]:
        known = sorted((case for case in results if case in order), key=order.__getitem__)
        others = [case for case in results if case not in order]  # rows of pairs no longer in the CSV: kept
        return [results[case] for case in known + others]

    cfg = resolve_config(preset, config, weights=weights, device=device, refine=refine) if pipeline is None else None
    counters: dict[int, dict] = {}  # {pid: cloud reads and feature-cache counters}; pid 0 = this process
    with ProgressBar("register-many", progress and bool(todo), total=len(todo), console=console) as bar:

        def record(pair: BatchPair, row: dict[str, str]) -> None:
            results[pair.case_id] = row
            RESULTS.write(out_csv, rows_in_order())
            bar.advance(pair.case_id)

        if todo and (workers > 0 or ray):
            threads = max(1, (os.cpu_count() or 1) // max(1, workers))

            def on_result(pair: BatchPair, result: tuple[int, dict[str, str], dict]) -> None:
                pid, row, counters[pid] = result
                record(pair, row)

            run_tasks(todo, Worker(_worker_pair, _init_worker, (cfg.to_dict(), seed), threads), workers=workers,
                      ray=ray, on_result=on_result,
                      on_failure=lambda pair, error: record(pair, _error_row(pair, " ".join(error.split()))))
        elif todo:
            if pipeline is None:
                pipeline = _build_pipeline(cfg)
            clouds = CloudCache(max_entries=2)
            for pair in todo:
                record(pair, _run_one(pipeline, pair, clouds, seed))
            counters[0] = _counters(pipeline, clouds)

    rows = rows_in_order()
    current = [results[pair.case_id] for pair in pairs]
    gt_rows = [row for row in current if row.get("gt_success") in ("0", "1")]
    total = sum_per_process(counters)
    cloud_reads = total.pop("cloud_reads", 0)
    if 0 in counters:
        total.pop("processes")  # this process: its feature-cache counters as they are
    return BatchSummary(
        out=out_csv,
        total=len(pairs),
        ran=len(todo),
        skipped=len(pairs) - len(todo),
        errors=sum(row.get("status") == "error" for row in current),
        successes=sum(row.get("success") == "1" for row in current),
        gt_successes=sum(row["gt_success"] == "1" for row in gt_rows) if gt_rows else None,
        cloud_reads=cloud_reads,
        feature_cache=total,
        rows=rows,
    )


def _build_pipeline(cfg: BufferXConfig):
    """One ``BufferX`` with its networks loaded now: a weights problem stops the run before the first pair."""
    from ..feature_cache import FeatureCache
    from ..pipeline import BufferX

    return BufferX(cfg, feature_cache=FeatureCache()).load()


def _counters(pipeline: Any, clouds: CloudCache) -> dict[str, int]:
    cache = getattr(pipeline, "feature_cache", None)
    return {"cloud_reads": clouds.reads, **(cache.stats() if cache is not None else {})}


# one worker of the engine (a spawned process or a Ray actor): one model, one cloud cache
_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict, seed: int) -> None:
    _WORKER.update(pipeline=_build_pipeline(BufferXConfig.from_dict(cfg_dict)), clouds=CloudCache(max_entries=2),
                   seed=seed)


def _worker_pair(pair: BatchPair) -> tuple[int, dict[str, str], dict[str, int]]:
    row = _run_one(_WORKER["pipeline"], pair, _WORKER["clouds"], _WORKER["seed"])
    return os.getpid(), row, _counters(_WORKER["pipeline"], _WORKER["clouds"])


def _error_row(pair: BatchPair, message: str, seconds: str = "") -> dict[str, str]:
    return {"case_id": pair.case_id, "source": pair.source_text, "target": pair.target_text, "status": "error",
            "seconds": seconds, "error": message}


def _run_one(pipeline: Any, pair: BatchPair, clouds: CloudCache, seed: int) -> dict[str, str]:
    """Register one pair -> its results row; any exception becomes the row's error."""
    row = {"case_id": pair.case_id, "source": pair.source_text, "target": pair.target_text}
    start = time.perf_counter()
    try:
        source = clouds.load(pair.source)
        target = clouds.load(pair.target)
        result = pipeline.register(source, target, seed=seed)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - a failed pair is a row, never the end of the run
        message = str(exc) if isinstance(exc, BufferXError) else f"{type(exc).__name__}: {exc}"
        return _error_row(pair, " ".join(message.split()), f"{time.perf_counter() - start:.3f}")
    T = np.asarray(result.T_target_source, dtype=np.float64)
    row.update(
        status="ok",
        success="1" if result.success else "0",
        confidence=f"{result.confidence:.4f}",
        num_inliers=str(int(result.num_inliers)),
        num_correspondences=str(int(result.num_correspondences)),
        voxel_size=f"{result.voxel_size:.6g}",
        mode=result.mode,
        seconds=f"{time.perf_counter() - start:.3f}",
        T_target_source=" ".join(f"{v:.9g}" for v in T.ravel()),
        failure_reason=result.failure_reason or "",
    )
    refinement = getattr(result, "refinement", None)
    if refinement is not None:
        row.update(refine_fitness=f"{refinement.fitness:.4f}", refine_inlier_rmse=f"{refinement.inlier_rmse:.6g}")
    if pair.T_target_source_gt is not None:
        rte, rre = transform_errors(T, pair.T_target_source_gt)
        row.update(rte=f"{rte:.6g}", rre_deg=f"{rre:.4f}")
        if pair.thresholds is not None:
            row["gt_success"] = "1" if is_success(rte, rre, pair.thresholds) else "0"
    return row


def _refuse_overwriting_inputs(out_csv: Path, pairs_csv: Path, pairs: list[BatchPair]) -> None:
    inputs = {pairs_csv.resolve()} | {p.source.resolve() for p in pairs} | {p.target.resolve() for p in pairs}
    if out_csv.resolve() in inputs:
        raise ConfigError(f"--out {out_csv}: refusing to overwrite an input (the pairs CSV or a cloud)")

