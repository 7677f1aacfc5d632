"""Benchmark harness: named dataset loaders, named methods, one timed loop, reports.

    from bufferx.bench import get_dataset, run_benchmark
    dataset = get_dataset("pairs", root="../shared/data/pairs.csv")
    outcome = run_benchmark(dataset, ["fpfh-ransac", "kiss-matcher"], out_dir="results")

The command line is ``bufferx benchmark DATASET ROOT --methods ... --out DIR``
(``bufferx.tools.commands.benchmark.benchmark_command``). Every loader and method is found
by name in a registry, so plug-ins add their own with ``register_dataset`` /
``register_method``. Nothing here is imported by the algorithm.
"""
from __future__ import annotations

from ..datasets import CloudFile, Pair, dataset_names, get_dataset, load_cloud, register_dataset
from .methods import MethodOutput, get_method, method_names, register_method
from .runner import BenchmarkOutcome, run_benchmark

__all__ = [
    "BenchmarkOutcome",
    "CloudFile",
    "MethodOutput",
    "Pair",
    "dataset_names",
    "get_dataset",
    "get_method",
    "load_cloud",
    "method_names",
    "register_dataset",
    "register_method",
    "run_benchmark",
]
