"""Step 3 of ``bufferx align``: registering the candidate pairs with one loaded model per process.

``run_pairs`` registers (source, target) pairs with ``BufferX(config, feature_cache=FeatureCache())``
in this process (``workers=0``), in ``workers`` spawned processes, or on Ray actors (``ray``: an address,
"auto" for a running cluster, "local" for a fresh local one), and hands every finished pair to a callback
as an edges.csv row. Features are per process: with W workers a scan's features are computed once in
every worker that gets one of its pairs (at most W times); pairs go to workers in contiguous chunks of
the scan order to keep that near once. A pair that raises becomes a row with ``status=error``, never
the end of the run.
"""
from __future__ import annotations

import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable

import numpy as np

from ...config import BufferXConfig
from ...errors import BufferXError, ConfigError
from .scans import ScanRef, ScanStore

__all__ = ["OnRow", "load_pipeline", "register_pair", "run_pairs", "sum_cache_stats"]

OnRow = Callable[[int, int, dict], None]


def load_pipeline(cfg: BufferXConfig, cache_entries: int):
    """A loaded ``BufferX`` with a feature cache of ``cache_entries`` (scan, scale) entries."""
    from ...feature_cache import FeatureCache
    from ...pipeline import BufferX

    return BufferX(cfg, feature_cache=FeatureCache(max_entries=max(1, cache_entries))).load()


def register_pair(pipeline: Any, store: ScanStore, source: int, target: int, seed: int) -> dict[str, str]:
    """One registration -> an edges.csv row without the names (any exception becomes the row's error)."""
    from .outputs import format_matrix

    start = time.perf_counter()
    try:
        result = pipeline.register(store.load(source), store.load(target), seed=seed)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - a failed pair is a row, never the end of the run
        message = str(exc) if isinstance(exc, BufferXError) else f"{type(exc).__name__}: {exc}"
        return {"status": "error", "seconds": f"{time.perf_counter() - start:.3f}", "confidence": "0",
                "success": "0", "error": " ".join(message.split())}
    return {"status": "ok", "T_target_source": format_matrix(result.T_target_source),
            "confidence": f"{result.confidence:.6f}", "success": "1" if result.success else "0",
            "num_inliers": str(int(result.num_inliers)), "seconds": f"{time.perf_counter() - start:.3f}",
            "origin": "registered", "reason": result.failure_reason or ""}


# --------------------------------------------------------------------------- #
# one worker (a spawned process or a Ray actor)
# --------------------------------------------------------------------------- #
_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict, refs: list[ScanRef], seed: int, cache_entries: int, max_loaded: int,
                 threads: int) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    cfg = BufferXConfig.from_dict(cfg_dict)
    _WORKER.update(pipeline=load_pipeline(cfg, cache_entries), store=ScanStore(refs, max_loaded), seed=seed)


def _run_chunk(pairs: list[tuple[int, int]]) -> tuple[int, list[tuple[int, int, dict]], dict]:
    pipeline, store = _WORKER["pipeline"], _WORKER["store"]
    rows = [(s, t, register_pair(pipeline, store, s, t, _WORKER["seed"])) for s, t in pairs]
    return os.getpid(), rows, pipeline.feature_cache.stats()


class _RayWorker:  # a Ray actor: one pipeline and one feature cache per actor
    def __init__(self, *args) -> None:
        _init_worker(*args)

    def run(self, pairs):
        return _run_chunk(pairs)


def _chunks(pairs: list[tuple[int, int]], workers: int) -> list[list[tuple[int, int]]]:
    size = max(1, math.ceil(len(pairs) / (3 * max(1, workers))))
    return [pairs[k:k + size] for k in range(0, len(pairs), size)]


def _portable(ref: ScanRef) -> ScanRef:
    """In-memory scans travel validated (an open3d cloud does not pickle)."""
    if ref.array is None or isinstance(ref.array, np.ndarray):
        return ref
    from .scans import _validated

    return ScanRef(ref.name, array=np.array(_validated(ref.array, ref.name)), stamp=ref.stamp)


# --------------------------------------------------------------------------- #
# the three ways to run them
# --------------------------------------------------------------------------- #
def run_pairs(pairs: list[tuple[int, int]], *, cfg: BufferXConfig, store: ScanStore, seed: int, workers: int,
              ray: str | None, cache_entries: int, on_row: OnRow, pipeline_holder: dict) -> dict[int, dict]:
    """Register ``pairs`` (source, target) and hand every row to ``on_row`` as it (or its chunk) finishes.

    ``pipeline_holder`` keeps this process's pipeline between calls ("pipeline"; a given one is used).
    Returns the feature-cache stats per process ({pid: stats}; pid 0 = this process).
    """
    stats: dict[int, dict] = {}
    if not pairs:
        return stats
    if workers <= 0 and not ray:
        if "pipeline" not in pipeline_holder:
            pipeline_holder["pipeline"] = load_pipeline(cfg, cache_entries)
        pipeline = pipeline_holder["pipeline"]
        for s, t in pairs:
            on_row(s, t, register_pair(pipeline, store, s, t, seed))
        cache = getattr(pipeline, "feature_cache", None)
        stats[0] = cache.stats() if cache is not None else {}
        return stats
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    args = (cfg.to_dict(), [_portable(r) for r in store.refs], seed, cache_entries, store.max_loaded, threads)
    chunks = _chunks(pairs, workers)
    if ray:
        return _run_ray(ray, chunks, args, workers, threads, on_row)
    return _run_processes(chunks, args, workers, on_row)


def _run_processes(chunks, args, workers: int, on_row: OnRow) -> dict[int, dict]:
    import multiprocessing

    stats: dict[int, dict] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=args) as pool:
        pending = {pool.submit(_run_chunk, chunk) for chunk in chunks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                pid, rows, cache = future.result()
                stats[pid] = cache
                for s, t, row in rows:
                    on_row(s, t, row)
    return stats


def _run_ray(address: str, chunks, args, workers: int, threads: int, on_row: OnRow) -> dict[int, dict]:
    """Chunks on Ray actors (one pipeline each); "local" starts a local cluster and stops it afterwards."""
    from ...errors import require

    ray = require("ray", "ray", "align --ray")
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False)
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(f"--ray {address}: cannot start or reach a Ray cluster: {exc}") from None
    stats: dict[int, dict] = {}
    try:
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        actor = ray.remote(num_cpus=threads)(_RayWorker)
        actors = [actor.remote(*args) for _ in range(max(1, min(count, len(chunks))))]
        queue = list(chunks)
        running = {}
        for a in actors:
            if queue:
                running[a.run.remote(queue.pop(0))] = a
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                a = running.pop(ref)
                pid, rows, cache = ray.get(ref)
                stats[pid] = cache
                for s, t, row in rows:
                    on_row(s, t, row)
                if queue:
                    running[a.run.remote(queue.pop(0))] = a
        for a in actors:
            ray.kill(a)
    finally:
        if started_here:
            ray.shutdown()
    return stats


def sum_cache_stats(stats: dict[int, dict]) -> dict[str, int]:
    """Feature-cache counters summed over processes, plus ``processes``."""
    total: dict[str, int] = {}
    for s in stats.values():
        for k, v in s.items():
            total[k] = total.get(k, 0) + int(v)
    if stats:
        total["processes"] = len(stats)
    return total
