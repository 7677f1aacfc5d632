"""CompactSpinNet (nn/compact.py): equivariance, invariance, shapes, cost, weights and a registration."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bufferx import BufferXConfig
from bufferx.errors import WeightsError
from bufferx.nn.compact import CompactConfig, CompactSpinNet, InferenceCompactSpinNet, macs_per_patch
from bufferx.nn.spinnet import MiniSpinNet
from bufferx.nn.weights import SHIPPED_COMPACT_WEIGHTS, load_compact, load_networks, save_compact

from oracles import random_cells, roll_cells_azimuth


@pytest.fixture(scope="module")
def net() -> CompactSpinNet:
    torch.manual_seed(3)
    net = CompactSpinNet(CompactConfig(blocks=6))
    gen = torch.Generator().manual_seed(7)
    for module in net.modules():  # non-trivial BN statistics, so folding is tested on every layer
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.copy_(0.1 * torch.randn(module.running_mean.shape, generator=gen))
            module.running_var.copy_(1.0 + 0.2 * torch.rand(module.running_var.shape, generator=gen))
    return net.eval()


def test_shapes_and_unit_norms(net):
    with torch.no_grad():
        desc, eqv = net(random_cells(5))
    assert desc.shape == (5, 32) and eqv.shape == (5, 32, 7, 20)
    torch.testing.assert_close(desc.norm(dim=1), torch.ones(5))
    torch.testing.assert_close(eqv.norm(dim=1), torch.ones(5, 7, 20))
    with pytest.raises(ValueError):
        net(torch.zeros(2, 3, 400, 10))


@pytest.mark.parametrize("shift", [1, 7, 19])
def test_map_rolls_exactly_with_an_azimuth_roll_and_descriptor_is_invariant(net, shift):
    cells = random_cells(4, seed=shift)
    with torch.no_grad():
        desc, eqv = net(cells)
        desc_r, eqv_r = net(roll_cells_azimuth(cells, shift))
    assert torch.equal(eqv_r, torch.roll(eqv, shift, dims=-1)) or (eqv_r - torch.roll(eqv, shift, dims=-1)).abs().max() < 1e-6
    assert (desc_r - desc).abs().max() < 1e-5


def test_inference_copy_computes_the_same_functions(net):
    cells = random_cells(6, seed=11)
    frozen = InferenceCompactSpinNet(net)
    with torch.no_grad():
        desc, eqv = net(cells)
        desc_f, eqv_f = frozen(cells)
        roll_f = frozen(roll_cells_azimuth(cells, 5))[1]
    torch.testing.assert_close(desc_f, desc, atol=1e-5, rtol=0)
    torch.testing.assert_close(eqv_f, eqv, atol=1e-5, rtol=0)
    assert (roll_f - torch.roll(eqv_f, 5, dims=-1)).abs().max() < 1e-6


def test_multiply_adds_at_most_an_eighth_of_mini_spinnet(net):
    full, small = macs_per_patch(MiniSpinNet()), macs_per_patch(net)
    assert full == 59_626_560  # 3x420x10 point layer + Conv3d + 7 Conv2d 3x3 + pooling MLP
    assert small * 8 <= full, (small, full)


def test_weights_round_trip_tensors_only(net, tmp_path):
    path = save_compact(tmp_path / "c.pt", net, {"note": "test"})
    torch.load(path, weights_only=True)  # no pickle trust needed
    loaded = load_compact(path, device="cpu")
    assert loaded.trained and loaded.meta["note"] == "test"
    cells = random_cells(3)
    with torch.no_grad():
        torch.testing.assert_close(loaded.net(cells)[0], net(cells)[0])


def test_full_network_weights_are_refused_as_compact_and_still_load_as_spinnet(tmp_path):
    from bufferx.nn.weights import SHIPPED_WEIGHTS

    with pytest.raises(WeightsError, match="not a bufferx-compact-weights file"):
        load_compact(SHIPPED_WEIGHTS, device="cpu")
    assert load_networks(None, device="cpu").trained


@pytest.mark.skipif(not SHIPPED_COMPACT_WEIGHTS.is_file(), reason="no shipped compact weights")
def test_shipped_compact_weights_load_and_are_small():
    assert SHIPPED_COMPACT_WEIGHTS.stat().st_size < 1_000_000
    loaded = load_compact(None, device="cpu")
    assert loaded.trained and macs_per_patch(loaded.net) * 8 <= macs_per_patch(MiniSpinNet())


def test_registration_with_the_compact_architecture_runs():
    from bufferx.nn.compact import InferenceCompactSpinNet
    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    # torch pinned: "auto" takes ONNX Runtime on a CPU without native bfloat16 (tests/test_runtime.py)
    config = BufferXConfig().replace(network={"architecture": "compact", "yaw_method": "correlation", "device": "cpu",
                                              "runtime": "torch"},
                                     keypoints={"num_keypoints": 300})
    pipeline = BufferX(config)
    result = pipeline.register(pair.source, pair.target, seed=0)
    assert isinstance(pipeline._encoder.spinnet, InferenceCompactSpinNet)
    assert isinstance(pipeline._yaw, CorrelationYaw)
    assert np.all(np.isfinite(result.T_target_source)) and result.num_correspondences > 0


def test_distillation_runs_resumes_and_exports(tmp_path):
    from bufferx.training.distill import DistillConfig, Distiller

    gen = torch.Generator().manual_seed(0)
    k = 24
    shard = {
        "source": (torch.rand((k, 3, 420, 10), generator=gen) * 2 - 1).half(),
        "target": (torch.rand((k, 3, 420, 10), generator=gen) * 2 - 1).half(),
        "yaw": torch.rand(k, generator=gen) * 20,
        "target_keypoints": torch.rand((k, 3), generator=gen),
        "voxel": torch.full((k,), 0.01),
        "gravity": torch.zeros(k, dtype=torch.bool),
    }
    torch.save(shard, tmp_path / "shard_00000.pt")
    cfg = DistillConfig(steps=3, batch_size=8, validate_every=2, val_fraction=0.34, num_threads=None)
    first = Distiller([tmp_path / "shard_00000.pt"], tmp_path / "work", cfg, log=lambda _: None)
    frozen = {n: p.clone() for n, p in first.net.pnt_layer.named_parameters()}
    state = first.run(max_minutes=0.0)  # stops after one step, with a checkpoint
    assert state.step == 1 and (tmp_path / "work" / "checkpoint.pt").exists()
    second = Distiller([tmp_path / "shard_00000.pt"], tmp_path / "work", cfg, log=lambda _: None)
    state = second.run()
    assert state.step == 3 and any("val_match_acc" in h for h in state.history)
    for name, p in second.net.pnt_layer.named_parameters():  # the teacher's point layer, frozen
        torch.testing.assert_close(p, frozen[name])
    loaded = load_compact(second.export(tmp_path / "c.pt"), device="cpu")
    assert loaded.trained and loaded.meta["steps_done"] == 3
