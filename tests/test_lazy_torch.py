"""torch is imported only where a torch network (or a non-CPU consensus device) runs: importing the
pipeline, and a CPU registration on the ONNX Runtime encoders, never load it."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bufferx import consensus

SRC = Path(__file__).resolve().parents[1] / "src"


def run_without_torch(code: str) -> str:
    """Run ``code`` in a fresh interpreter (this checkout's bufferx first on the path); return its stdout."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_importing_the_pipeline_loads_no_torch():
    out = run_without_torch("""
        import sys
        import bufferx.pipeline, bufferx.api, bufferx.tools.commands.register
        loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith("torch."))
        assert not loaded, loaded
        print("ok")
    """)
    assert out.strip() == "ok"


def test_torch_free_modules_and_lazy_nn_exports():
    run_without_torch("""
        import sys
        import numpy as np
        import bufferx.nn, bufferx.nn.yaw, bufferx.nn.weights, bufferx.nn.onnx_runtime
        import bufferx.consensus, bufferx.feature_cache, bufferx.patches, bufferx.threads
        from bufferx.nn import yaw_radians
        from bufferx.nn.weights import resolve_device
        assert np.allclose(yaw_radians(np.array([0.0, 5.0, 10.0])), [0.0, np.pi / 2, np.pi])
        rng = np.random.default_rng(0)
        out = bufferx.patches.spherical_point_features_array(rng.uniform(-0.5, 0.5, (2, 16, 3)), np.ones((4, 3)), np.zeros(4))
        assert out.shape == (2, 420, 4) and out.dtype == np.float32
        assert "torch" not in sys.modules
        assert resolve_device("cpu").type == "cpu"  # needs torch: imported on the call
        assert "torch" in sys.modules
    """)


def test_nn_exports_resolve_to_their_submodules():
    import bufferx.nn as nn
    from bufferx.nn import costnet, spinnet, weights, yaw

    modules = {"costnet": costnet, "spinnet": spinnet, "weights": weights, "yaw": yaw}
    assert set(nn.__all__) == set(nn._EXPORTS)
    for name, module in nn._EXPORTS.items():
        assert getattr(nn, name) is getattr(modules[module], name)
    assert set(nn.__all__) <= set(dir(nn))
    with pytest.raises(AttributeError):
        nn.not_an_export  # noqa: B018


def test_thread_policy_without_torch():
    run_without_torch("""
        import sys
        import numba
        from bufferx.threads import ThreadPolicy
        calls = []
        policy = ThreadPolicy(None, lambda: calls.append(numba.get_num_threads()))
        assert policy.max_threads == numba.config.NUMBA_NUM_THREADS
        before = numba.get_num_threads()
        with ThreadPolicy(1, None).applied() as threads:
            assert threads == 1 and numba.get_num_threads() == 1
        assert numba.get_num_threads() == before
        two = ThreadPolicy(None, lambda: calls.append(1), max_threads=2)
        with two.applied() as threads:
            assert threads in (1, 2) and numba.get_num_threads() == min(threads, numba.config.NUMBA_NUM_THREADS)
        assert len(calls) == 4  # warm + timed run at 1 and at 2 threads
        assert numba.get_num_threads() == before
        assert "torch" not in sys.modules
    """)


def test_thread_policy_with_torch_sets_and_restores_torch_threads():
    import torch

    from bufferx.threads import ThreadPolicy

    assert ThreadPolicy(None, None).max_threads == torch.get_num_threads()
    before = torch.get_num_threads()
    with ThreadPolicy(1, None).applied() as threads:
        assert threads == 1 and torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


# ---------------------------------------------------------------- consensus on numpy (no torch loaded)

@pytest.fixture
def numpy_consensus(monkeypatch):
    """Force the numpy path even though this test process has torch loaded."""
    monkeypatch.setattr(consensus, "_use_numpy", lambda device: True)


def _formula_counts(R, t, p, q, eps):
    residual = np.linalg.norm(np.einsum("hij,lj->hli", R, p) + t[:, None, :] - q[None], axis=2)
    return (residual < eps[None]) & (eps[None] > 0)


def test_numpy_consensus_small_exact_cases(numpy_consensus):
    p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    shift = np.array([0.5, 0.0, 0.0])
    q = p + shift
    eps = np.array([0.6, 0.4, 0.6, 0.0])  # residual 0.5 under the identity: in, out, in, never (eps <= 0)
    R = np.stack([np.eye(3), np.eye(3)])
    t = np.stack([np.zeros(3), shift])  # identity: residual 0.5; the true shift: residual 0
    counts = consensus.count_inliers(R, t, p, q, eps, chunk_size=1)
    assert counts.dtype == np.int64 and counts.tolist() == [2, 3]
    best, mask, all_counts = consensus.best_hypothesis(R, t, p, q, eps)
    assert best == 1 and isinstance(mask, np.ndarray) and mask.dtype == bool
    assert mask.tolist() == [True, True, True, False] and all_counts.tolist() == [2, 3]
    blocks = list(consensus._inlier_blocks(R, t, p, q, eps, 1, "cpu"))
    assert all(isinstance(m, np.ndarray) for _, m in blocks)


def test_numpy_consensus_no_matches_and_no_hypotheses(numpy_consensus):
    R = np.repeat(np.eye(3)[None], 5, axis=0)
    counts = consensus.count_inliers(R, np.zeros((5, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), chunk_size=2)
    assert counts.tolist() == [0] * 5
    best, mask, _ = consensus.best_hypothesis(R, np.zeros((5, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    assert best == 0 and mask.shape == (0,) and mask.dtype == bool
    best, mask, counts = consensus.best_hypothesis(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((4, 3)), np.zeros((4, 3)), np.ones(4))
    assert best == -1 and mask.tolist() == [False] * 4 and counts.shape == (0,)


@pytest.mark.parametrize("seed", range(5))
def test_numpy_consensus_matches_the_formula_and_torch(seed, monkeypatch):
    rng = np.random.default_rng(seed)
    H, L = 40, 60
    from scipy.spatial.transform import Rotation

    R = Rotation.random(H, random_state=seed).as_matrix()
    t = rng.normal(size=(H, 3))
    p = rng.normal(size=(L, 3)) * 3
    q = p @ R[0].T + t[0] + rng.normal(size=(L, 3)) * 0.05
    eps = rng.uniform(0.02, 0.2, L)
    eps[:5] = 0.0
    eps[5:8] = -0.1
    expected = _formula_counts(R, t, p, q, eps)
    monkeypatch.setattr(consensus, "_use_numpy", lambda device: True)
    masks = np.concatenate([m for _, m in consensus._inlier_blocks(R, t, p, q, eps, 7, "cpu")])
    counts = consensus.count_inliers(R, t, p, q, eps, chunk_size=7)
    np.testing.assert_array_equal(masks, expected)  # no residual within rounding of its eps here
    np.testing.assert_array_equal(counts, expected.sum(axis=1))
    monkeypatch.setattr(consensus, "_use_numpy", lambda device: False)  # torch, as on CUDA / with torch loaded
    np.testing.assert_array_equal(consensus.count_inliers(R, t, p, q, eps, chunk_size=7), counts)


def test_use_numpy_only_on_the_cpu_without_torch():
    run_without_torch("""
        import sys
        import numpy as np
        from bufferx import consensus
        assert consensus._use_numpy("cpu") and consensus._use_numpy("cpu:0")
        assert not consensus._use_numpy("cuda")
        p = np.random.default_rng(0).normal(size=(30, 3))
        R, t = np.eye(3)[None], np.zeros((1, 3))
        best, mask, counts = consensus.best_hypothesis(R, t, p, p + 0.01, np.full(30, 0.1))
        assert best == 0 and counts.tolist() == [30] and mask.all()
        assert "torch" not in sys.modules
    """)
    import torch  # noqa: F401  (loaded in this process: the CPU keeps torch's product, as before)

    assert not consensus._use_numpy("cpu")
