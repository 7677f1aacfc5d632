"""bufferx.bench on a local Ray cluster (ray.init(num_cpus=2)): the same tasks, crash and timeout records."""
from __future__ import annotations

import io
import os
import textwrap
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from bufferx.bench import Pair, run_benchmark  # noqa: E402
from bufferx.bench.runner import CSV_COLUMNS, read_results_csv  # noqa: E402
from scenes import ListDataset, box_scene  # noqa: E402
from bufferx.geometry import make_transform, rotation_z, transform_points  # noqa: E402

SRC = Path(__file__).resolve().parents[1] / "src"






@pytest.fixture
def local_cluster(tmp_path):
    (tmp_path / "bench_plugin_ray.py").write_text(textwrap.dedent('''
        import time
        from bufferx.bench.methods import Method, register_method

        @register_method("boom")
        class Boom(Method):
            def run(self, source, target, *, voxel_size, seed):
                raise ValueError("kaput")

        @register_method("sleepy")
        class Sleepy(Method):
            def run(self, source, target, *, voxel_size, seed):
                time.sleep(120)
    '''))
    path = os.pathsep.join([str(tmp_path), str(SRC), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    import sys

    sys.path.insert(0, str(tmp_path))
    try:
        yield "bench_plugin_ray"
    finally:
        sys.path.remove(str(tmp_path))
        ray.shutdown()


@pytest.mark.slow  # ~25 s with the cluster start
def test_tasks_run_on_a_local_ray_cluster(tmp_path, local_cluster):
    from rich.console import Console

    source = box_scene(np.random.default_rng(0))
    T = make_transform(rotation_z(0.6), [0.3, -0.2, 0.1])
    dataset = ListDataset([Pair("box0", "synthetic", source, transform_points(T, source), T, (0.3, 15.0), {})])
    out = tmp_path / "res"
    quiet = Console(file=io.StringIO())
    first = run_benchmark(dataset, ["fpfh-ransac", "boom"], out, ray="auto", timeout=300, peer_voxel=0.1,
                          plugins=[local_cluster], console=quiet)
    assert first.ran == 2
    # resumed on the cluster: only the new method runs, and it is abandoned at the timeout
    second = run_benchmark(dataset, ["fpfh-ransac", "boom", "sleepy"], out, ray="auto", timeout=5,
                           peer_voxel=0.1, plugins=[local_cluster], console=quiet)
    assert second.ran == 1
    rows = {r["method"]: r for r in read_results_csv(out / "results.csv")}
    assert list(rows) == ["fpfh-ransac", "boom", "sleepy"]
    assert rows["fpfh-ransac"]["success"] == "1" and rows["fpfh-ransac"]["error"] == ""
    assert float(rows["fpfh-ransac"]["rte"]) < 0.3 and int(rows["fpfh-ransac"]["num_inliers"]) > 0
    assert rows["boom"]["error"] == "ValueError: kaput" and rows["boom"]["success"] == "0"
    assert rows["sleepy"]["error"] == "timeout: no result after 5 s" and rows["sleepy"]["success"] == "0"
    assert tuple(second.rows[0]) == CSV_COLUMNS
    assert ray.is_initialized()  # a cluster the caller started is left running
