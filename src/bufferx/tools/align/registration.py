"""Step 3 of ``bufferx align``: registering the candidate pairs with one loaded model per process.

``run_pairs`` registers (source, target) pairs with ``BufferX(config, feature_cache=FeatureCache())``
in this process (``workers=0``), or on the applications' one engine (``bufferx.tools.execution``): in
``workers`` spawned processes or on Ray actors (``ray``: an address, "auto" for a running cluster, "local"
for a fresh local one), each loading the model once. Every finished pair goes to a callback as an
edges.csv row. Features are per process: with W workers a scan's features are computed once in every
worker that gets one of its pairs (at most W times); pairs go to workers in contiguous chunks of the
scan order to keep that near once. A pair that raises, or whose worker died, becomes a row with
``status=error``, never the end of the run.
"""
from __future__ import annotations

import math
import os
import time
from typing import Any, Callable

import numpy as np

from ...config import BufferXConfig
from ...errors import BufferXError
from .scans import ScanRef, ScanStore

__all__ = ["OnRow", "load_pipeline", "register_pair", "run_pairs"]

OnRow = Callable[[int, int, dict], None]


def load_pipeline(cfg: BufferXConfig, cache_entries: int):
    """A loaded ``BufferX`` with a feature cache of ``cache_entries`` (scan, scale) entries."""
    from ...errors import ConfigError
    from ...feature_cache import FeatureCache
    from ...pipeline import BufferX

    if cfg.scale != "fixed":  # the pose graph composes rigid poses of scans at one scale
        raise ConfigError(f"align needs config.scale = 'fixed', got {cfg.scale!r}; register a pair of unknown scale "
                          "with bufferx register --scale estimate")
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
        return _error_row(message, f"{time.perf_counter() - start:.3f}")
    alternatives = getattr(result, "alternatives", ())  # poses that fit alike (a symmetric scene)
    return {"status": "ok", "T_target_source": format_matrix(result.T_target_source),
            "confidence": f"{result.confidence:.6f}", "success": "1" if result.success else "0",
            "num_inliers": str(int(result.num_inliers)), "seconds": f"{time.perf_counter() - start:.3f}",
            "origin": "registered", "reason": result.failure_reason or "",
            "T_alternative": format_matrix(alternatives[0].T_target_source) if alternatives else ""}


def _error_row(message: str, seconds: str = "") -> dict[str, str]:
    return {"status": "error", "seconds": seconds, "confidence": "0", "success": "0",
            "error": " ".join(message.split())}


# --------------------------------------------------------------------------- #
# one worker (a spawned process or a Ray actor of the engine)
# --------------------------------------------------------------------------- #
_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict, refs: list[ScanRef], seed: int, cache_entries: int, max_loaded: int) -> None:
    cfg = BufferXConfig.from_dict(cfg_dict)
    _WORKER.update(pipeline=load_pipeline(cfg, cache_entries), store=ScanStore(refs, max_loaded), seed=seed)


def _run_chunk(pairs: list[tuple[int, int]]) -> tuple[int, list[tuple[int, int, dict]], dict]:
    pipeline, store = _WORKER["pipeline"], _WORKER["store"]
    rows = [(s, t, register_pair(pipeline, store, s, t, _WORKER["seed"])) for s, t in pairs]
    return os.getpid(), rows, pipeline.feature_cache.stats()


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
# in this process, or on the engine
# --------------------------------------------------------------------------- #
def run_pairs(pairs: list[tuple[int, int]], *, cfg: BufferXConfig, store: ScanStore, seed: int, workers: int,
              ray: str | None, cache_entries: int, on_row: OnRow, pipeline_holder: dict) -> dict[int, dict]:
    """Register ``pairs`` (source, target) and hand every row to ``on_row`` as it (or its chunk) finishes.

    ``pipeline_holder`` keeps this process's pipeline between calls ("pipeline"; a given one is used).
    Returns the feature-cache stats per process ({pid: stats}; pid 0 = this process).
    """
    from ..execution import Worker, run_tasks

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

    def on_result(chunk: list[tuple[int, int]], result: tuple[int, list, dict]) -> None:
        pid, rows, cache = result
        stats[pid] = cache
        for s, t, row in rows:
            on_row(s, t, row)

    def on_failure(chunk: list[tuple[int, int]], error: str) -> None:
        for s, t in chunk:
            on_row(s, t, _error_row(error))

    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    args = (cfg.to_dict(), [_portable(r) for r in store.refs], seed, cache_entries, store.max_loaded)
    run_tasks(_chunks(pairs, workers), Worker(_run_chunk, _init_worker, args, threads), workers=workers, ray=ray,
              on_result=on_result, on_failure=on_failure)
    return stats

