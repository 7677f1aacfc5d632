"""bufferx align at survey length: the outputs' memory does not grow with the number of scans."""
from __future__ import annotations

import numpy as np
import pytest

from bufferx.tools.align.outputs import VoxelMap, voxel_first


def test_the_map_merged_in_batches_is_the_map_merged_at_once():
    rng = np.random.default_rng(0)
    scans = [rng.uniform(-3, 3, size=(2000, 3)) + [k, 0, 0] for k in range(7)]
    at_once = voxel_first(np.concatenate(scans), np.repeat(np.arange(7, dtype=np.int32), 2000), 0.5, origin=np.zeros(3))
    batched = VoxelMap(0.5, batch_points=3000)
    for k, points in enumerate(scans):
        batched.add(points, k)
        assert batched._pending < 3000 + 2000  # never more than one batch waits
    points, labels = batched.result()
    order = np.lexsort(points.T)
    expected = np.lexsort(at_once[0].T)
    assert np.array_equal(points[order], at_once[0][expected]) and np.array_equal(labels[order], at_once[1][expected])
    assert set(labels.tolist()) == set(range(7)) and len(points) < 7 * 2000


@pytest.mark.slow
def test_a_local_ray_cluster_runs_its_workers_at_the_callers_priority():
    """Ray's workers default to niceness 15; align's workers on a local cluster must not be starved by every
    other process of a shared machine."""
    pytest.importorskip("ray")
    import os

    from bufferx.tools.execution import Worker, run_tasks

    seen = []
    run_tasks([0, 0], Worker(os.nice), workers=2, ray="local", on_result=lambda task, nice: seen.append(nice),
              on_failure=lambda task, error: pytest.fail(error))
    assert seen == [os.nice(0)] * 2
