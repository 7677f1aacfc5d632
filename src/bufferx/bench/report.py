"""Summaries of a results folder: per (domain, method) success rate, the rate right up to symmetry beside it
(``metrics.fits_alike``), mean RTE / RRE over successes, median seconds; console table (rich), Markdown, JSON and
PNG plots (matplotlib, Agg)."""
from __future__ import annotations

import json
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Sequence

from .metrics import rmse_recall

__all__ = ["Progress", "print_summary", "summarize", "summary_markdown", "write_outputs"]

_VOXEL_NOTE = ("peers use per-domain 'oracle' voxel sizes from the literature (3DMatch 0.05 m, KITTI 0.3 m; "
               "table and sources in bufferx/bench/methods.py PEER_VOXEL_BY_DOMAIN)")


def _float(text: str) -> float | None:
    return float(text) if text not in ("", None) else None


def _group_stats(rows: Sequence[dict[str, str]]) -> dict[str, Any]:
    with_gt = [r for r in rows if r["success"] != ""]
    successes = [r for r in with_gt if r["success"] == "1"]
    # right up to symmetry: only rows that carry the score (a folder written before it resumes without it)
    scored_sym = [r for r in with_gt if r.get("success_sym", "") != ""]
    successes_sym = sum(1 for r in scored_sym if r["success_sym"] == "1")
    seconds = [float(r["seconds"]) for r in rows if r["seconds"] != "" and not r["error"]]

    def mean(key: str) -> float | None:
        values = [float(r[key]) for r in successes if r[key] != ""]
        return statistics.fmean(values) if values else None

    return {
        "pairs": len(rows),
        "with_gt": len(with_gt),
        "successes": len(successes),
        "success_rate": len(successes) / len(with_gt) if with_gt else None,
        "scored_sym": len(scored_sym),
        "successes_sym": successes_sym,
        "success_sym_rate": successes_sym / len(scored_sym) if scored_sym else None,
        "mean_rte": mean("rte"),
        "mean_rre": mean("rre"),
        "median_seconds": statistics.median(seconds) if seconds else None,
        "errors": sum(1 for r in rows if r["error"]),
    }


def summarize(rows: Iterable[dict[str, str]], details: Iterable[dict[str, Any]] = (), *,
              skipped: dict[str, str] | None = None, peer_voxel: float | None = None) -> dict[str, Any]:
    """Rows of results.csv (+ details records) -> the summary dict written to summary.json.

    Success rate over pairs with ground truth (crashes and timeouts count as
    failures); mean RTE / RRE over successes; median seconds over completed calls.
    """
    rows = list(rows)
    details = list(details)
    groups: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    by_method: dict[str, list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        groups[(r["domain"], r["method"])].append(r)
        by_method[r["method"]].append(r)
    recall_records: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    voxels: dict[str, set[float]] = defaultdict(set)
    for d in details:
        if "rmse_p" in d:
            recall_records[(d["domain"], d["method"])].append(d)
        if d.get("voxel_size") is not None:
            voxels[d["domain"]].add(float(d["voxel_size"]))

    group_list = []
    for (domain, method), members in groups.items():
        entry = {"domain": domain, "method": method, **_group_stats(members)}
        recall = rmse_recall(recall_records.get((domain, method), []))
        if recall is not None:
            entry["rmse_recall"] = recall["recall"]
            entry["rmse_recall_per_scene"] = recall["per_scene"]
        group_list.append(entry)
    return {
        "groups": group_list,
        "methods": [{"method": m, **_group_stats(members)} for m, members in by_method.items()],
        "skipped_methods": dict(skipped or {}),
        "peer_voxel": {"override": peer_voxel,
                       "used_by_domain": {k: sorted(v) for k, v in sorted(voxels.items())},
                       "note": "--peer-voxel override for every peer" if peer_voxel is not None else _VOXEL_NOTE},
    }


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


_HEADER = ("domain", "method", "pairs", "success %", "up to symmetry %", "mean RTE", "mean RRE (deg)", "median s",
           "errors", "RMSE recall %")


def _table_rows(summary: dict[str, Any]) -> list[tuple[str, ...]]:
    return [(g["domain"], g["method"], str(g["pairs"]), _pct(g["success_rate"]), _pct(g.get("success_sym_rate")),
             _num(g["mean_rte"]), _num(g["mean_rre"]), _num(g["median_seconds"]), str(g["errors"]),
             _pct(g.get("rmse_recall"))) for g in summary["groups"]]


def summary_markdown(summary: dict[str, Any]) -> str:
    """The Markdown report: per-domain table, per-method totals, notes."""
    lines = ["# Benchmark summary", "",
             "Success: RTE < tau_t and RRE < tau_r with the loader's thresholds; crashes and timeouts count as "
             "failures. Up to symmetry: strictly right, or the estimate puts the source on the target at least as "
             "closely as the ground truth does (docs/ALGORITHM.md section 10.1), a separate count never merged into "
             "the strict one. Mean RTE / RRE over successes; median seconds of the timed method call.", "",
             "| " + " | ".join(_HEADER) + " |", "|" + "---|" * len(_HEADER)]
    lines += ["| " + " | ".join(row) + " |" for row in _table_rows(summary)]
    lines += ["", "## All domains", "",
              "| method | pairs | success % | up to symmetry % | mean RTE | mean RRE (deg) | median s | errors |",
              "|---|---|---|---|---|---|---|---|"]
    for m in summary["methods"]:
        lines.append(f"| {m['method']} | {m['pairs']} | {_pct(m['success_rate'])} | {_pct(m.get('success_sym_rate'))} | "
                     f"{_num(m['mean_rte'])} | "
                     f"{_num(m['mean_rre'])} | {_num(m['median_seconds'])} | {m['errors']} |")
    voxel = summary["peer_voxel"]
    lines += ["", "## Notes", "", f"- Peer voxel sizes: {voxel['note']}."]
    if voxel["used_by_domain"]:
        lines.append("- Voxel used per domain: " + ", ".join(
            f"{d} {', '.join(f'{v:g}' for v in vs)} m" for d, vs in voxel["used_by_domain"].items()) + ".")
    for name, reason in summary["skipped_methods"].items():
        lines.append(f"- `{name}` skipped: {reason}.")
    return "\n".join(lines) + "\n"


def print_summary(summary: dict[str, Any], console: Any = None) -> None:
    """The summary table on the console (rich)."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    table = Table(title="bufferx benchmark")
    for name in _HEADER:
        table.add_column(name, justify="left" if name in ("domain", "method") else "right")
    for row in _table_rows(summary):
        table.add_row(*row)
    console.print(table)
    for name, reason in summary["skipped_methods"].items():
        console.print(f"[yellow]skipped[/] {name}: {reason}")
    console.print(f"peer voxel: {summary['peer_voxel']['note']}")


def _method_colors(summary: dict[str, Any]) -> dict[str, str]:
    """The same colour for a method in both plots."""
    return {m: f"C{k % 10}" for k, m in enumerate(sorted(m["method"] for m in summary["methods"]))}


def _plot_success(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in summary["groups"] if g["success_rate"] is not None]
    domains = sorted({g["domain"] for g in groups})
    methods = sorted({g["method"] for g in groups})
    rate = {(g["domain"], g["method"]): 100 * g["success_rate"] for g in groups}
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(domains) * max(1, len(methods)) / 2), 4.5))
    width = 0.8 / max(1, len(methods))
    for k, method in enumerate(methods):
        xs = [d + (k - (len(methods) - 1) / 2) * width for d in range(len(domains))]
        ax.bar(xs, [rate.get((dom, method), 0.0) for dom in domains], width, label=method,
               color=_method_colors(summary)[method])
    ax.set_xticks(range(len(domains)), domains, rotation=30, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    if methods:
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "no pair with ground truth", ha="center", transform=ax.transAxes)
    ax.set_title("Success rate per domain")
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)


def _plot_time(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = sorted((m for m in summary["methods"] if m["success_rate"] is not None and m["median_seconds"] is not None),
                    key=lambda m: m["method"])
    colors = _method_colors(summary)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for m in points:
        ax.scatter(m["median_seconds"], 100 * m["success_rate"], s=50, color=colors[m["method"]])
        ax.annotate(m["method"], (m["median_seconds"], 100 * m["success_rate"]),
                    textcoords="offset points", xytext=(5, 5), fontsize="small")
    if points and max(m["median_seconds"] for m in points) > 20 * max(min(m["median_seconds"] for m in points), 1e-9):
        ax.set_xscale("log")
    if not points:
        ax.text(0.5, 0.5, "no completed pair with ground truth", ha="center", transform=ax.transAxes)
    ax.set_xlabel("median seconds per pair")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("Time vs success (all domains)")
    fig.tight_layout()
    _save_figure(fig, path)
    plt.close(fig)


def _save_figure(fig: Any, path: Path) -> None:
    from ..io import atomic_write

    atomic_write(path, lambda handle: fig.savefig(handle, format="png", dpi=120))


def write_outputs(summary: dict[str, Any], paths: dict[str, Path]) -> None:
    """summary.json, summary.md and the two PNG plots."""
    from ..io import atomic_write

    atomic_write(paths["summary_json"], json.dumps(summary, indent=2) + "\n")
    atomic_write(paths["summary_md"], summary_markdown(summary))
    _plot_success(summary, paths["plot_success"])
    _plot_time(summary, paths["plot_time"])


class Progress:
    """One line per finished task on the console (stderr by default)."""

    def __init__(self, total: int, console: Any = None) -> None:
        if console is None:
            from rich.console import Console

            console = Console(stderr=True)
        self.console, self.total, self.count = console, total, 0

    def update(self, row: dict[str, str]) -> None:
        from rich.markup import escape

        self.count += 1
        if row["error"]:
            status = f"[red]error[/] {escape(row['error'][:120])}"
        elif row["success"] == "":
            status = "no GT"
        else:
            status = "[green]ok[/]" if row["success"] == "1" else "[yellow]fail[/]"
        seconds = f" {float(row['seconds']):.2f} s" if row["seconds"] else ""
        self.console.print(f"[{self.count}/{self.total}] {escape(row['case_id'])} {row['method']}: {status}{seconds}",
                           markup=True, highlight=False)
