"""The benchmark loop and its results folder: every (pair, method) task runs through
``execution.run_task`` with one timer (in worker processes, on Ray or inline: ``execution.py``);
this module plans the tasks, resumes and journals their results.

The results folder holds ``config.json`` (the resolved run configuration),
``results.csv`` (one row per task, appended and flushed as tasks finish, rewritten
atomically at the end), ``details.jsonl`` (per task: the estimate, voxel size,
RMSE-recall error, the method's extras), ``summary.json``, ``summary.md`` and
PNG plots. A rerun with the same folder skips the (case_id, method) rows already
in the CSV.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..datasets import ResultsCsv
from ..errors import ConfigError
from ..io import atomic_write
from .execution import Task, TaskResult, import_plugins, run_tasks
from .methods import PEER_VOXEL_BY_DOMAIN, get_method, method_names

__all__ = [
    "CSV_COLUMNS",
    "BenchmarkOutcome",
    "read_results_csv",
    "run_benchmark",
]

# success_sym: right up to symmetry (metrics.fits_alike), beside the strict success; a folder written before
# it had this column resumes with the cell empty for its rows
CSV_COLUMNS = ("case_id", "domain", "method", "success", "success_sym", "rte", "rre", "seconds", "num_inliers",
               "error")
RESULTS = ResultsCsv("results CSV of this harness", CSV_COLUMNS, key=("case_id", "method"),
                     required=tuple(c for c in CSV_COLUMNS if c != "success_sym"), refusal=ConfigError)
# Settings that make two runs' rows incomparable: a resumed run must match them.
RESUME_KEYS = ("dataset", "seed", "peer_voxel")


@dataclass
class BenchmarkOutcome:
    out_dir: Path
    rows: list[dict[str, str]]
    summary: dict[str, Any]
    skipped: dict[str, str]
    ran: int
    files: dict[str, Path] = field(default_factory=dict)


# --------------------------------------------------------------------------- #
# results folder
# --------------------------------------------------------------------------- #
def read_results_csv(path: Path) -> list[dict[str, str]]:
    """Complete rows of a results CSV (a line cut by an interrupted run is dropped)."""
    return RESULTS.read(path)


def _read_details(path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    details: dict[tuple[str, str], dict[str, Any]] = {}
    if not path.is_file():
        return details
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
            details[(rec["case_id"], rec["method"])] = rec
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by an interrupted run
    return details


def _check_resumable(config_path: Path, config: dict[str, Any]) -> None:
    if not config_path.is_file():
        return
    try:
        previous = json.loads(config_path.read_text())
    except ValueError:
        return
    differing = [k for k in RESUME_KEYS if k in previous and previous[k] != config[k]]
    if differing:
        raise ConfigError(f"{config_path.parent}: holds results of a run with other {', '.join(differing)} "
                          f"({', '.join(f'{k}={previous[k]!r}' for k in differing)}); choose another --out")


def _versions() -> dict[str, str | None]:
    from importlib import metadata

    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for package in ("bufferx", "numpy", "torch", "open3d", "kiss-matcher", "ray"):
        try:
            out[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            out[package] = None
    return out


def _dataset_description(dataset: Any) -> dict[str, Any]:
    describe = getattr(dataset, "describe", None)
    return describe() if callable(describe) else {"name": type(dataset).__name__, "pairs": len(dataset)}


# --------------------------------------------------------------------------- #
# the entry point
# --------------------------------------------------------------------------- #
def run_benchmark(
    dataset: Any,
    methods: Sequence[str],
    out_dir: str | os.PathLike,
    *,
    workers: int = 1,
    ray: str | None = None,
    timeout: float = 600.0,
    limit: int | None = None,
    peer_voxel: float | None = None,
    seed: int = 0,
    threads_per_worker: int | None = None,
    plugins: Sequence[str] = (),
    console: Any = None,
) -> BenchmarkOutcome:
    """Run ``methods`` on the first ``limit`` pairs of ``dataset`` and write the results folder.

    workers: local worker processes (0 = in this process, no timeout); ray: a Ray
    address ("auto", "ray://host:port", or "local" for a fresh local cluster) to
    run the tasks there instead; timeout: seconds a task may take (loading its
    clouds included) before it is recorded as a timeout; peer_voxel: voxel size for
    every peer instead of the per-domain table; plugins: modules to import (in the
    workers too) that register extra datasets or methods.
    """
    from . import report

    import_plugins(plugins)
    plugins = tuple(plugins)
    methods = list(dict.fromkeys(m.strip() for m in methods if m.strip()))
    if not methods:
        raise ConfigError("no method given; choose from " + ", ".join(method_names()))
    if workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {workers}")
    if not timeout > 0:
        raise ConfigError(f"--timeout must be positive, got {timeout}")
    if limit is not None and limit < 0:
        raise ConfigError(f"--limit must be >= 0, got {limit}")
    skipped = {}
    for name in methods:
        reason = get_method(name).unavailable_reason()  # unknown names raise ConfigError here
        if reason:
            skipped[name] = reason
    runnable = [m for m in methods if m not in skipped]
    threads = threads_per_worker or (1 if ray else max(1, (os.cpu_count() or 1) // max(workers, 1)))

    count = len(dataset) if limit is None else min(limit, len(dataset))
    pairs = [dataset[k] for k in range(count)]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"config": out / "config.json", "csv": out / "results.csv", "details": out / "details.jsonl",
             "summary_json": out / "summary.json", "summary_md": out / "summary.md",
             "plot_success": out / "success_by_domain.png", "plot_time": out / "time_vs_success.png"}

    config = {
        "dataset": _dataset_description(dataset),
        "methods": methods,
        "skipped_methods": skipped,
        "method_settings": {name: get_method(name).describe() for name in runnable},
        "limit": limit,
        "pairs": count,
        "seed": seed,
        "peer_voxel": peer_voxel,
        "peer_voxel_by_domain": PEER_VOXEL_BY_DOMAIN,
        "workers": workers,
        "threads_per_worker": threads,
        "ray": ray,
        "timeout_s": timeout,
        "timeout_enforced": bool(ray) or workers > 0,
        "timer": "time.perf_counter around the method call only; clouds loaded before",
        "plugins": list(plugins),
        "versions": _versions(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    config["dataset"].pop("pairs", None)  # the count depends on limit; kept in "pairs"
    _check_resumable(paths["config"], config)
    atomic_write(paths["config"], json.dumps(config, indent=2, default=str) + "\n")

    # resume: keep complete rows, clean any cut line, skip what is done
    previous_rows = read_results_csv(paths["csv"])
    details = _read_details(paths["details"])
    RESULTS.write(paths["csv"], previous_rows)
    atomic_write(paths["details"], "".join(json.dumps(d) + "\n" for d in details.values()))
    done = {(r["case_id"], r["method"]) for r in previous_rows}
    tasks = [Task(pair=p, method=m, seed=seed, peer_voxel=peer_voxel, plugins=plugins)
             for p in pairs for m in runnable if (p.case_id, m) not in done]

    rows = {(r["case_id"], r["method"]): r for r in previous_rows}
    progress = report.Progress(len(tasks), console)
    # journals: details line first, CSV row last (the row marks the task done); rewritten below
    writer = RESULTS.journal(paths["csv"], paths["details"])

    def on_result(result: TaskResult) -> None:
        writer.append(result.row, json.dumps(result.detail) + "\n")
        key = (result.row["case_id"], result.row["method"])
        rows[key], details[key] = result.row, result.detail
        progress.update(result.row)

    try:
        run_tasks(tasks, workers=workers, ray=ray, threads=threads, timeout=timeout, plugins=plugins,
                  on_result=on_result)
    finally:
        writer.close()

    order = {p.case_id: k for k, p in enumerate(pairs)}
    final_rows = sorted(rows.values(), key=lambda r: (order.get(r["case_id"], math.inf), r["case_id"],
                                                       methods.index(r["method"]) if r["method"] in methods else math.inf,
                                                       r["method"]))
    RESULTS.write(paths["csv"], final_rows)
    final_details = [details[(r["case_id"], r["method"])] for r in final_rows if (r["case_id"], r["method"]) in details]
    atomic_write(paths["details"], "".join(json.dumps(d) + "\n" for d in final_details))

    summary = report.summarize(final_rows, final_details, skipped=skipped, peer_voxel=peer_voxel)
    report.write_outputs(summary, paths)
    return BenchmarkOutcome(out_dir=out, rows=final_rows, summary=summary, skipped=skipped,
                            ran=len(tasks), files=paths)
