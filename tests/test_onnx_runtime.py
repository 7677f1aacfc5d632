"""The ONNX Runtime networks (nn/onnx_runtime.py) against the torch float32 inference copies.

Skipped without onnxruntime. Tolerances: measured on 1,500 real patches (benchmarks/onnx_runtime.py),
ORT float32 differs from torch float32 by at most 1.1e-6 in descriptor entries and 2.3e-6 in map
entries (bfloat16, the "auto" precision on a bf16 CPU, differs by ~1e-2); the tests allow 2e-5.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ort = pytest.importorskip("onnxruntime")

from bufferx.nn import onnx_runtime as onnx_rt  # noqa: E402
from bufferx.nn.compact import InferenceCompactSpinNet  # noqa: E402
from bufferx.nn.encoders import CorrelationYaw, CostNetYaw, NetworkEncoder, PatchBatch  # noqa: E402
from bufferx.nn.inference import InferenceCostNet, InferenceSpinNet  # noqa: E402
from bufferx.nn.weights import SHIPPED_COMPACT_WEIGHTS, SHIPPED_WEIGHTS, load_compact, load_networks  # noqa: E402
from bufferx.nn.yaw import expected_yaw_index  # noqa: E402
from bufferx import patches  # noqa: E402

ATOL = 2e-5
CPU = torch.device("cpu")
MODULE = Path(onnx_rt.__file__)


def _onnx_files() -> dict[str, Path]:
    if not all(p.is_file() for p in onnx_rt.SHIPPED_ONNX.values()):
        pytest.skip("no exported .onnx files in bufferx/weights (scripts/export_onnx.py writes them)")
    return onnx_rt.SHIPPED_ONNX


def synthetic_batch(m: int = 24, p: int = 512, seed: int = 0) -> PatchBatch:
    """Unit-ball patches: a noisy tilted plane plus scattered points, as framed patches look."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, (m, p, 2))
    z = 0.3 * xy[..., :1] * rng.uniform(-1, 1, (m, 1, 1)) + 0.05 * rng.standard_normal((m, p, 1))
    pts = np.concatenate([xy, z], axis=-1)
    pts[:, ::5] = rng.uniform(-0.7, 0.7, (m, len(range(0, p, 5)), 3))
    pts /= np.maximum(1.0, np.linalg.norm(pts, axis=-1, keepdims=True) * 1.001)
    pts[:, -1] = 0.0
    return PatchBatch(pts, np.zeros((m, 3)), np.repeat(np.eye(3)[None], m, axis=0), "source")


@pytest.fixture(scope="module")
def networks():
    return load_networks(None, device="cpu")


@pytest.mark.parametrize("name", ["spinnet", "compact"])
def test_encoder_agrees_with_torch_float32(name, networks):
    files = _onnx_files()
    if name == "spinnet":
        net = InferenceSpinNet(networks.spinnet, torch.float32, CPU)
    else:
        net = InferenceCompactSpinNet(load_compact(None, device="cpu").net, torch.float32, CPU)
    batch = synthetic_batch()
    ref_desc, ref_maps = NetworkEncoder(net, CPU, batch_size=10).encode(batch)
    encoder = onnx_rt.OnnxEncoder(files[name], batch_size=7, threads=1)  # batches cut differently from torch's
    w, b = net.point_layer()
    np.testing.assert_array_equal(encoder.point_layer()[0], w.numpy())
    np.testing.assert_array_equal(encoder.point_layer()[1], b.numpy())
    desc, maps = encoder.encode(batch)
    assert isinstance(desc, np.ndarray) and isinstance(maps, np.ndarray)
    assert desc.dtype == np.float32 and maps.dtype == np.float32
    assert desc.shape == (24, 32) and maps.shape == (24, 32, 7, 20)
    np.testing.assert_allclose(desc, ref_desc, atol=ATOL, rtol=0)
    np.testing.assert_allclose(maps, ref_maps.numpy(), atol=ATOL, rtol=0)


_WORKERS_CHECK = """
import sys
import numpy as np
from bufferx.nn import onnx_runtime as m
from bufferx.nn.encoders import PatchBatch
rng = np.random.default_rng(4)
offsets = rng.uniform(-1, 1, (45, 512, 3))
offsets /= np.maximum(1.0, np.linalg.norm(offsets, axis=-1, keepdims=True) * 1.001)
batch = PatchBatch(offsets, np.zeros((45, 3)), np.repeat(np.eye(3)[None], 45, axis=0), "source")
outputs = [m.OnnxEncoder(sys.argv[1], batch_size=4, threads=w).encode(batch) for w in (1, 2, 3)]
assert all(np.array_equal(a, b) for out in outputs[1:] for a, b in zip(outputs[0], out)), "outputs differ"
assert "torch" not in sys.modules
print("same")
"""


@pytest.mark.parametrize("name", ["spinnet", "compact"])
def test_encoder_output_does_not_depend_on_the_workers(name):
    """Each batch runs on one thread, so the outputs are the same bit for bit however many batches run side by
    side and however the windows of binned batches fall (12 batches of 4, the last one patch). Checked in a
    fresh process without torch, as a registration on ONNX Runtime runs: in this test process a torch network
    run earlier can change the last bit on one thread and not another. A multi-threaded session agrees to float
    rounding."""
    path = _onnx_files()[name]
    done = subprocess.run([sys.executable, "-c", _WORKERS_CHECK, str(path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "same", done.stderr[-2000:]
    batch = synthetic_batch(m=45, seed=4)
    one_desc, one_maps = onnx_rt.OnnxEncoder(path, batch_size=4, threads=2).encode(batch)
    session = onnx_rt.make_session(path, threads=2)
    desc, maps = onnx_rt.OnnxEncoder(path, batch_size=4, threads=1, session=session).encode(batch)
    np.testing.assert_allclose(desc, one_desc, atol=1e-6, rtol=0)
    np.testing.assert_allclose(maps, one_maps, atol=1e-6, rtol=0)


def test_encoder_empty_batch():
    encoder = onnx_rt.OnnxEncoder(_onnx_files()["spinnet"], threads=1)
    desc, maps = encoder.encode(PatchBatch(np.zeros((0, 512, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), "target"))
    assert desc.shape == (0, 32) and maps.shape == (0, 32, 7, 20)


def test_costnet_yaw_agrees_with_torch(networks):
    files = _onnx_files()
    gen = torch.Generator().manual_seed(3)
    src = torch.nn.functional.normalize(torch.randn((40, 32, 7, 20), generator=gen), dim=1)
    tgt = torch.roll(src, 4, dims=-1) + 0.05 * torch.randn(src.shape, generator=gen)
    costnet = InferenceCostNet(networks.costnet, torch.float32, CPU)
    with torch.inference_mode():
        ref_scores = costnet(src, tgt).numpy()
    yaw = onnx_rt.OnnxCostNetYaw(files["costnet"], batch_size=16, threads=1)
    scores = yaw.scores(src.numpy(), tgt.numpy())
    np.testing.assert_allclose(scores, ref_scores, atol=ATOL * max(1.0, np.abs(ref_scores).max()), rtol=0)
    for mode in ("linear", "circular"):
        ref = CostNetYaw(costnet, CPU, 16, mode).yaw_index(src, tgt)
        got = onnx_rt.OnnxCostNetYaw(files["costnet"], 16, mode, session=yaw.session).yaw_index(src, tgt)  # torch in
        assert got.dtype == np.float64
        np.testing.assert_allclose((got - ref + 10) % 20 - 10, 0, atol=1e-3)
    assert yaw.yaw_index(np.zeros((0, 32, 7, 20), np.float32), np.zeros((0, 32, 7, 20), np.float32)).shape == (0,)


@pytest.mark.parametrize("mode", ["linear", "circular"])
def test_expected_yaw_index_matches_torch(mode):
    scores = np.random.default_rng(1).normal(0, 3, (64, 20)).astype(np.float32)
    ref = expected_yaw_index(torch.from_numpy(scores), mode).numpy()
    np.testing.assert_allclose((onnx_rt.expected_yaw_index(scores, mode) - ref + 10) % 20 - 10, 0, atol=1e-4)


def test_numpy_correlation_yaw_matches_torch():
    gen = torch.Generator().manual_seed(5)
    src = torch.nn.functional.normalize(torch.randn((50, 32, 7, 20), generator=gen), dim=1)
    tgt = torch.roll(src, 7, dims=-1) + 0.2 * torch.randn(src.shape, generator=gen)
    ref = CorrelationYaw().yaw_index(src, tgt)
    got = onnx_rt.NumpyCorrelationYaw().yaw_index(src.numpy(), tgt.numpy())
    np.testing.assert_allclose((got - ref + 10) % 20 - 10, 0, atol=1e-4)
    assert onnx_rt.NumpyCorrelationYaw().yaw_index(np.zeros((0, 32, 7, 20)), np.zeros((0, 32, 7, 20))).shape == (0,)


def test_point_features_array_equals_the_tensor_variant():
    batch = synthetic_batch(m=5)
    w, b = np.random.default_rng(2).normal(size=(16, 3)), np.random.default_rng(3).normal(size=16)
    array = patches.spherical_point_features_array(batch.offsets, w, b)
    assert isinstance(array, np.ndarray) and array.dtype == np.float32
    np.testing.assert_array_equal(array, patches.spherical_point_features(batch.offsets, w, b).numpy())


def test_shapes_repeated_in_the_module_match_patches():
    assert (onnx_rt.DESCRIPTOR_DIM, onnx_rt.NUM_POLAR, onnx_rt.NUM_AZIMUTH) == (
        patches.DESCRIPTOR_DIM, patches.NUM_POLAR, patches.NUM_AZIMUTH)


def test_module_imports_no_torch():
    """No torch import anywhere in the module's source, and none in a process that uses it with bufferx.nn's
    torch-importing __init__ stood in by an empty package."""
    tree = ast.parse(MODULE.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert not any(a.name.split(".")[0] == "torch" for a in node.names)
        if isinstance(node, ast.ImportFrom):
            assert (node.module or "").split(".")[0] != "torch"
    files = _onnx_files()
    code = (
        "import sys, types, bufferx; pkg = types.ModuleType('bufferx.nn'); pkg.__path__ = [sys.argv[1]];"
        "sys.modules['bufferx.nn'] = pkg; import bufferx.nn.onnx_runtime as m; import numpy as np;"
        "y = m.OnnxCostNetYaw(sys.argv[2], threads=1); z = np.ones((2, 32, 7, 20), np.float32);"
        "y.yaw_index(z, z); m.NumpyCorrelationYaw().yaw_index(z, z); print('torch' in sys.modules)"
    )
    src_dir = str(MODULE.parents[2])
    out = subprocess.run([sys.executable, "-c", code, str(MODULE.parent), str(files["costnet"])],
                         capture_output=True, text=True, check=True, env={"PYTHONPATH": src_dir, "PATH": ""})
    assert out.stdout.strip() == "False"


def test_shipped_onnx_files_come_from_the_shipped_weights():
    """The .onnx metadata records the SHA-256 of the .pt it was exported from: a retrained .pt needs a re-export."""
    import hashlib

    files = _onnx_files()
    for name, pt in (("spinnet", SHIPPED_WEIGHTS), ("costnet", SHIPPED_WEIGHTS), ("compact", SHIPPED_COMPACT_WEIGHTS)):
        session = onnx_rt.make_session(files[name], threads=1)
        meta = dict(session.get_modelmeta().custom_metadata_map)
        assert meta["network"] == name
        assert meta["weights_sha256"] == hashlib.sha256(pt.read_bytes()).hexdigest(), (
            f"{files[name].name} is stale: python scripts/export_onnx.py")


def test_make_session_errors(tmp_path):
    from bufferx.errors import WeightsError

    with pytest.raises(WeightsError, match="does not exist"):
        onnx_rt.make_session(tmp_path / "missing.onnx")
    with pytest.raises(WeightsError, match="not a bufferx encoder"):
        onnx_rt.OnnxEncoder(_onnx_files()["costnet"], threads=1)


@pytest.mark.slow
def test_export_script_round_trip(tmp_path, networks):
    """scripts/export_onnx.py writes models that agree with torch (needs onnx and onnxscript, the exporter)."""
    pytest.importorskip("onnxscript")
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, str(root / "scripts" / "export_onnx.py"), "--out", str(tmp_path)],
                   check=True, capture_output=True)
    batch = synthetic_batch(m=6)
    ref_desc, _ = NetworkEncoder(InferenceSpinNet(networks.spinnet, torch.float32, CPU), CPU, 8).encode(batch)
    desc, _ = onnx_rt.OnnxEncoder(tmp_path / "spinnet.onnx", threads=1).encode(batch)
    np.testing.assert_allclose(desc, ref_desc, atol=ATOL, rtol=0)
    meta = dict(onnx_rt.make_session(tmp_path / "compact.onnx", threads=1).get_modelmeta().custom_metadata_map)
    assert len(json.loads(meta["point_weight"])) == 16
