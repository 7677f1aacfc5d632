"""``bufferx benchmark``: the Typer command (registered in tools/cli.py).

Also runnable alone: ``python -m bufferx.tools.commands.benchmark pairs PAIRS.csv --out DIR``.
Heavy imports happen inside the body so ``bufferx --help`` stays instant.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, List, Optional

import typer

from ..options import RayOption, WorkersOption

DEFAULT_METHODS = "bufferx,bufferx-lite,fpfh-ransac,kiss-matcher"


def parse_dataset_options(options: Optional[List[str]]) -> dict[str, Any]:
    """["gt_root=/x", "min_distance=5"] -> {"gt_root": "/x", "min_distance": 5} (values read as JSON when they parse)."""
    from ...errors import ConfigError

    parsed: dict[str, Any] = {}
    for option in options or []:
        key, sep, value = option.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--dataset-option {option!r}: expected KEY=VALUE")
        try:
            parsed[key.strip()] = json.loads(value)
        except ValueError:
            parsed[key.strip()] = value
    return parsed


def benchmark_command(
    dataset: str = typer.Argument(..., help="dataset loader: pairs, 3dmatch, 3dlomatch, kitti, eth, modelnet40, "
                                            "lidar, tiers, kaist, mit, oxford, wod"),
    root: str = typer.Argument(..., help="the dataset's root folder (for 'pairs': the CSV file)"),
    methods: str = typer.Option(DEFAULT_METHODS, "--methods", "-m",
                                help="comma-separated: bufferx, bufferx-lite, bufferx-icp, fpfh-ransac, fpfh-fgr, kiss-matcher, teaser"),
    out: Path = typer.Option(..., "--out", "-o", help="results folder (created; a rerun resumes it)"),
    workers: WorkersOption = 1,
    ray: RayOption = None,
    timeout: float = typer.Option(600.0, "--timeout", help="seconds a pair may take before it is recorded as a timeout "
                                                           "(with --workers 0: not enforced)"),
    limit: Optional[int] = typer.Option(None, "--limit", help="only the first N pairs"),
    json_output: bool = typer.Option(False, "--json", help="print the summary as one JSON object on stdout"),
    peer_voxel: Optional[float] = typer.Option(None, "--peer-voxel",
                                               help="voxel size (m) for every peer instead of the per-domain oracle table"),
    seed: int = typer.Option(0, "--seed", help="random seed passed to every method"),
    dataset_option: Optional[List[str]] = typer.Option(None, "--dataset-option", "-D",
                                                       help="loader parameter KEY=VALUE, e.g. gt_root=DIR, "
                                                            "sequences=8,9,10, min_distance=10 (repeatable)"),
) -> None:
    """Run registration methods on a dataset; write CSV, summary (Markdown, JSON) and plots to --out."""
    from rich.console import Console

    from ...bench import get_dataset
    from ...bench.report import print_summary
    from ...bench.runner import run_benchmark

    loader_kwargs = parse_dataset_options(dataset_option)
    data = get_dataset(dataset, root=root, **loader_kwargs)
    outcome = run_benchmark(data, methods.split(","), out, workers=workers, ray=ray, timeout=timeout,
                            limit=limit, peer_voxel=peer_voxel, seed=seed, console=Console(stderr=True))
    if json_output:
        payload = {"out": str(outcome.out_dir), "ran": outcome.ran, **outcome.summary}
        sys.stdout.write(json.dumps(payload) + "\n")
    else:
        console = Console() if sys.stdout.isatty() else Console(width=140)  # a pipe: no 80-column wrap
        print_summary(outcome.summary, console)
        console.print(f"results: {outcome.files['csv']} (summary.md, summary.json, plots in {outcome.out_dir})")


def main(argv: Optional[List[str]] = None) -> int:
    """Stand-alone entry: the command alone in a Typer app; bad input -> one line on stderr, exit 2."""
    from ...errors import BufferXError

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                      context_settings={"help_option_names": ["-h", "--help"]})
    app.command()(benchmark_command)
    try:
        app(args=argv, standalone_mode=False)
    except BufferXError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 2
    except typer.Exit as exc:
        return exc.exit_code
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
