"""network.runtime: which runtime runs the networks, and a registration on ONNX Runtime."""
from __future__ import annotations

import numpy as np
import pytest

from bufferx import BufferXConfig
from bufferx.config import NetworkConfig
from bufferx.errors import ConfigError
from bufferx.nn import encoders
from bufferx.nn.encoders import cpu_has_native_bf16, resolve_runtime

onnxruntime = pytest.importorskip("onnxruntime")


@pytest.fixture
def no_bf16(monkeypatch):
    monkeypatch.setattr(encoders, "cpu_has_native_bf16", lambda: False)
    monkeypatch.setattr(encoders, "_torch_may_use_cuda", lambda: False)


def test_auto_picks_onnx_on_a_cpu_without_bf16_and_torch_where_onnx_cannot_run(no_bf16):
    assert resolve_runtime(NetworkConfig()) == "onnx"
    assert resolve_runtime(NetworkConfig(runtime="torch")) == "torch"
    # what ONNX Runtime cannot run sends "auto" to torch
    assert resolve_runtime(NetworkConfig(weights="my.pt")) == "torch"
    assert resolve_runtime(NetworkConfig(compact_weights="my_compact.pt")) == "torch"
    assert resolve_runtime(NetworkConfig(device="cuda")) == "torch"
    assert resolve_runtime(NetworkConfig(precision="bfloat16")) == "torch"


def test_auto_keeps_torch_where_bf16_is_native_or_cuda_may_run(monkeypatch):
    monkeypatch.setattr(encoders, "_torch_may_use_cuda", lambda: False)
    monkeypatch.setattr(encoders, "cpu_has_native_bf16", lambda: True)
    assert resolve_runtime(NetworkConfig()) == "torch"
    assert resolve_runtime(NetworkConfig(precision="float32")) == "onnx"  # float32 asked for: no bf16 to lose
    monkeypatch.setattr(encoders, "cpu_has_native_bf16", lambda: False)
    monkeypatch.setattr(encoders, "_torch_may_use_cuda", lambda: True)
    assert resolve_runtime(NetworkConfig()) == "torch"
    assert resolve_runtime(NetworkConfig(device="cpu")) == "onnx"


def test_onnx_asked_for_where_it_cannot_run_says_what_to_change():
    with pytest.raises(ConfigError, match="shipped weights only"):
        resolve_runtime(NetworkConfig(runtime="onnx", weights="my.pt"))
    with pytest.raises(ConfigError, match="on the CPU"):
        resolve_runtime(NetworkConfig(runtime="onnx", device="cuda"))
    with pytest.raises(ConfigError, match="float32"):
        resolve_runtime(NetworkConfig(runtime="onnx", precision="bfloat16"))
    with pytest.raises(ConfigError, match="network.runtime must be one of"):
        resolve_runtime(NetworkConfig(runtime="tensorflow"))


def test_an_onnxdnn_cap_below_bf16_means_no_native_bf16(monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert cpu_has_native_bf16() is False


def test_a_registration_on_onnx_runtime_matches_torch_float32(no_bf16):
    """The same pair through both runtimes in float32: the same matches, so poses within a hair."""
    from bufferx.pipeline import BufferX
    from bufferx.synth.pairs import make_pair

    pair = make_pair(2, kind="object")
    config = BufferXConfig().replace(keypoints={"num_keypoints": 400}, network={"precision": "float32"},
                                     early_exit={"cascade": False})
    on_onnx = BufferX(config.replace(network={"runtime": "onnx"})).register(pair.source, pair.target, seed=0)
    on_torch = BufferX(config.replace(network={"runtime": "torch"})).register(pair.source, pair.target, seed=0)
    assert on_onnx.runtime == "onnx" and on_torch.runtime == "torch"
    assert on_onnx.num_correspondences == on_torch.num_correspondences
    np.testing.assert_allclose(on_onnx.T_target_source, on_torch.T_target_source, atol=1e-4)
    assert on_onnx.success == on_torch.success
    assert on_onnx.to_dict()["runtime"] == "onnx"
