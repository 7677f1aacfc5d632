"""Mini-SpinNet, CostNet, yaw estimators and weights I/O (random weights, small batches)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bufferx.errors import ConfigError, WeightsError
from bufferx.nn import (
    CostNet,
    MiniSpinNet,
    build_networks,
    correlation_scores,
    correlation_yaw_index,
    cost_volume,
    count_parameters,
    expected_yaw_index,
    load_networks,
    map_reference_state_dict,
    resolve_device,
    save_networks,
    to_reference_state_dict,
    yaw_radians,
)

from oracles import random_cells, roll_cells_azimuth

W = 20


@pytest.fixture(scope="module")
def nets() -> tuple[MiniSpinNet, CostNet]:
    spinnet, costnet = build_networks(seed=123)
    # untrained BN statistics are (0, 1); give them non-trivial values so the mapping tests see every buffer
    gen = torch.Generator().manual_seed(7)
    for module in list(spinnet.modules()) + list(costnet.modules()):
        if isinstance(module, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            module.running_mean.copy_(0.1 * torch.randn(module.running_mean.shape, generator=gen))
            module.running_var.copy_(1.0 + 0.2 * torch.rand(module.running_var.shape, generator=gen))
            module.num_batches_tracked.fill_(42)
    return spinnet.eval(), costnet.eval()


def random_eqv(batch: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn((batch, 32, 7, W), generator=gen), dim=1)


# ---------------------------------------------------------------- MiniSpinNet

def test_parameter_counts_are_exact():
    assert count_parameters(MiniSpinNet()) == 425_187
    assert count_parameters(CostNet()) == 482_420


def test_spinnet_shapes_and_unit_norms(nets):
    spinnet, _ = nets
    with torch.inference_mode():
        desc, eqv = spinnet(random_cells(3))
    assert desc.shape == (3, 32) and eqv.shape == (3, 32, 7, W)
    torch.testing.assert_close(desc.norm(dim=1), torch.ones(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(eqv.norm(dim=1), torch.ones(3, 7, W), atol=1e-5, rtol=0)


def test_spinnet_rejects_wrong_input_shape(nets):
    with pytest.raises(ValueError, match=r"\(B, 3, 420, 10\)"):
        nets[0](torch.zeros(2, 3, 400, 10))


@pytest.mark.parametrize("shift", [1, 7])
def test_spinnet_is_so2_equivariant(nets, shift):
    spinnet, _ = nets
    cells = random_cells(2, seed=shift)
    with torch.inference_mode():
        desc, eqv = spinnet(cells)
        desc_rolled, eqv_rolled = spinnet(roll_cells_azimuth(cells, shift))
    assert torch.allclose(eqv_rolled, eqv.roll(shift, dims=-1), atol=1e-5)
    assert torch.allclose(desc_rolled, desc, atol=1e-5)
    assert not torch.allclose(eqv_rolled, eqv, atol=1e-3)  # the map really moved


def test_state_dict_keys_follow_reference_indices(nets):
    keys = set(nets[0].state_dict())
    convs = [0, 3, 6, 9, 12, 15, 18, 21]
    assert {k for k in keys if k.startswith("conv_net.") and k.endswith(".weight")} == {f"conv_net.{i}.weight" for i in convs}
    assert nets[0].state_dict()["conv_net.0.weight"].shape == (64, 16, 3, 3, 3)
    assert {k.split(".")[1] for k in keys if k.startswith("pool_layer.")} == {"0", "1", "3", "4"}
    assert {int(k.split(".")[1]) for k in nets[1].state_dict() if k.endswith(".weight")} == set(range(0, 28, 3))


# ---------------------------------------------------------------- CostNet

def test_cost_volume_matches_brute_force():
    src, tgt = random_eqv(2, seed=1), random_eqv(2, seed=2)
    volume = cost_volume(src, tgt)
    assert volume.shape == (2, 32, W, 5, W)
    expected = torch.empty_like(volume)
    for n in range(W):
        for j in range(W):
            for k in range(5):
                expected[:, :, n, k, j] = src[:, :, 1 + k, (j - n) % W] - tgt[:, :, 1 + k, j]
    torch.testing.assert_close(volume, expected, atol=0, rtol=0)


def test_cost_volume_is_zero_at_the_true_shift():
    src = random_eqv(1, seed=3)
    volume = cost_volume(src, src.roll(4, dims=-1))
    norms = volume.abs().sum(dim=(0, 1, 3, 4))
    assert norms[4] == 0 and torch.all(norms[torch.arange(W) != 4] > 0)


def test_costnet_shape_path(nets):
    _, costnet = nets
    shapes = []
    hooks = [m.register_forward_hook(lambda m, i, o: shapes.append(tuple(o.shape[1:]))) for m in costnet.conv if isinstance(m, torch.nn.Conv3d)]
    with torch.inference_mode():
        scores = costnet(random_eqv(3, 4), random_eqv(3, 5))
    for h in hooks:
        h.remove()
    assert scores.shape == (3, W)
    assert shapes == [(32, 18, 3, 18), (64, 16, 1, 16), (64, 14, 1, 14), (128, 12, 1, 12), (128, 10, 1, 10),
                      (64, 8, 1, 8), (64, 6, 1, 6), (32, 4, 1, 4), (32, 2, 1, 2), (20, 1, 1, 1)]


def test_first_cost_layer_equals_the_convolution_of_the_cost_volume(nets):
    # the split convolution (source term read back at j - n, target term constant along the shift) is the
    # first layer of CostNet on the volume itself, for every shift, row and azimuth
    from bufferx.nn.inference import FirstCostLayer, _conv_bn_relu_triples, fold_batchnorm

    conv, bn, _ = _conv_bn_relu_triples(nets[1].eval().conv)[0]
    weight, bias = fold_batchnorm(conv, bn)
    layer = FirstCostLayer(weight, bias, torch.float64, torch.device("cpu"))
    src, tgt = random_eqv(3, seed=8).double(), random_eqv(3, seed=9).double()
    expected = torch.nn.functional.conv3d(cost_volume(src, tgt), weight.double(), bias.double())
    with torch.inference_mode():
        got = layer(src, tgt)
    assert got.shape == expected.shape == (3, 32, 18, 3, 18)
    torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-12)


def test_costnet_single_pair_keeps_batch_dim(nets):
    with torch.inference_mode():
        assert nets[1](random_eqv(1), random_eqv(1)).shape == (1, W)


# ---------------------------------------------------------------- yaw

def test_correlation_scores_match_definition():
    src, tgt = random_eqv(2, 6), random_eqv(2, 7)
    expected = torch.stack([(src.roll(n, dims=-1) * tgt).sum(dim=(1, 2, 3)) for n in range(W)], dim=1)
    torch.testing.assert_close(correlation_scores(src, tgt), expected, atol=1e-4, rtol=1e-5)


def test_correlation_recovers_every_integer_roll():
    src = random_eqv(W, seed=8)
    shifts = torch.arange(W)
    tgt = torch.stack([src[i].roll(int(n), dims=-1) for i, n in enumerate(shifts)])
    # autocorrelation is symmetric about its peak, so the parabolic offset is zero
    torch.testing.assert_close(correlation_yaw_index(src, tgt), shifts.float(), atol=1e-4, rtol=0)


def smooth_map(delta_bins: float, seed: int = 0) -> torch.Tensor:
    """(1, 32, 7, 20) map with harmonics 0..2 in azimuth, shifted by ``delta_bins``: f(phi - delta)."""
    gen = torch.Generator().manual_seed(seed)
    coeffs = torch.randn((3, 2, 32, 7), generator=gen, dtype=torch.float64)
    phi = 2 * math.pi * (torch.arange(W, dtype=torch.float64) - delta_bins) / W
    out = sum(coeffs[h, 0, ..., None] * torch.cos(h * phi) + coeffs[h, 1, ..., None] * torch.sin(h * phi) for h in range(3))
    return out[None]


@pytest.mark.parametrize("delta", [0.5, 6.5, 19.5])
def test_correlation_half_bin_shift_lands_between_bins(delta):
    # band-limited maps: the sampled correlation equals the continuous one, symmetric about delta,
    # so the parabola through the two equal top bins and their neighbours peaks exactly at delta
    est = correlation_yaw_index(smooth_map(0.0), smooth_map(delta))
    assert abs(float(est) - delta) < 1e-6


def test_correlation_quarter_bin_shift_is_refined():
    est = float(correlation_yaw_index(smooth_map(0.0, seed=2), smooth_map(3.25, seed=2)))
    assert 3.0 < est < 3.5 and abs(est - 3.25) < 0.1


def test_expected_yaw_linear_vs_circular_at_the_wrap():
    scores = torch.full((1, W), -30.0)
    scores[0, 19] = scores[0, 0] = 10.0
    assert abs(float(expected_yaw_index(scores, "linear")) - 9.5) < 1e-4
    assert abs(float(expected_yaw_index(scores, "circular")) - 19.5) < 1e-4
    scores[0, 0] = 10.5  # leaning towards 0: circular mean just above 19.5, wrapped into [0, 20)
    est = float(expected_yaw_index(scores, "circular"))
    assert 19.5 < est < 20.0


def test_expected_yaw_agrees_away_from_the_wrap():
    scores = torch.full((2, W), -30.0)
    scores[0, 7] = 5.0
    scores[1, 3] = scores[1, 4] = 5.0
    torch.testing.assert_close(expected_yaw_index(scores, "linear"), torch.tensor([7.0, 3.5]), atol=1e-4, rtol=0)
    torch.testing.assert_close(expected_yaw_index(scores, "circular"), torch.tensor([7.0, 3.5]), atol=1e-4, rtol=0)


def test_expected_yaw_rejects_unknown_mode():
    with pytest.raises(ConfigError, match="nearest"):
        expected_yaw_index(torch.zeros(1, W), "nearest")


def test_yaw_radians():
    torch.testing.assert_close(yaw_radians(torch.tensor([0.0, 5.0, 10.0])), torch.tensor([0.0, math.pi / 2, math.pi]))


# ---------------------------------------------------------------- weights

def outputs(spinnet, costnet, cells):
    with torch.inference_mode():
        desc, eqv = spinnet(cells)
        return desc, eqv, costnet(eqv, eqv.roll(3, dims=-1))


def reference_key_set() -> set[str]:
    """Every key of a reference BUFFER-X checkpoint, written out from its layout."""
    bn_affine = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    bn_plain = ("running_mean", "running_var", "num_batches_tracked")
    keys = {f"Desc.pnt_layer.0.{p}" for p in ("weight", "bias")} | {f"Desc.pnt_layer.1.{p}" for p in bn_affine}
    keys |= {f"Desc.pool_layer.{i}.{p}" for i in (0, 3) for p in ("weight", "bias")}
    keys |= {f"Desc.pool_layer.{i}.{p}" for i in (1, 4) for p in bn_affine}
    keys |= {f"Desc.conv_net.ops.{i}.{p}" for i in range(0, 22, 3) for p in ("weight", "bias")}
    keys |= {f"Desc.conv_net.ops.{i}.{p}" for i in range(1, 20, 3) for p in bn_plain}
    keys |= {f"Pose.conv.ops.{i}.{p}" for i in range(0, 28, 3) for p in ("weight", "bias")}
    keys |= {f"Pose.conv.ops.{i}.{p}" for i in range(1, 26, 3) for p in bn_plain}
    return keys


def test_reference_layout_round_trip(nets, tmp_path):
    spinnet, costnet = nets
    reference = to_reference_state_dict(spinnet, costnet)
    assert set(reference) == reference_key_set()
    assert reference["Desc.conv_net.ops.21.weight"].shape == (32, 32, 3, 3)
    assert reference["Pose.conv.ops.27.weight"].shape == (20, 32, 2, 1, 2)
    path = tmp_path / "reference.pth"
    torch.save({"state_dict": {"module." + k: v for k, v in reference.items()}, "epoch": 3}, path)
    loaded = load_networks(path, device="cpu")
    assert loaded.trained and loaded.source == str(path) and loaded.device == torch.device("cpu")
    assert not loaded.spinnet.training and not loaded.costnet.training
    cells = random_cells(2, seed=9)
    for a, b in zip(outputs(spinnet, costnet, cells), outputs(loaded.spinnet, loaded.costnet, cells)):
        assert torch.equal(a, b)


def test_reference_run_folder_takes_each_stage_from_its_file(nets, tmp_path):
    spinnet, costnet = nets
    other_spin, other_cost = build_networks(seed=99)
    (tmp_path / "Desc").mkdir()
    (tmp_path / "Pose").mkdir()
    torch.save(to_reference_state_dict(spinnet, other_cost), tmp_path / "Desc" / "best.pth")
    torch.save(to_reference_state_dict(other_spin, costnet), tmp_path / "Pose" / "best.pth")
    loaded = load_networks(tmp_path, device="cpu")
    cells = random_cells(1, seed=10)
    for a, b in zip(outputs(spinnet, costnet, cells), outputs(loaded.spinnet, loaded.costnet, cells)):
        assert torch.equal(a, b)


def test_map_reference_state_dict_rejects_foreign_keys(nets):
    reference = to_reference_state_dict(*nets)
    reference["Keypt.conv.weight"] = torch.zeros(1)
    with pytest.raises(WeightsError, match="Keypt.conv.weight"):
        map_reference_state_dict(reference)


def test_missing_num_batches_tracked_is_tolerated(nets, tmp_path):
    reference = {k: v for k, v in to_reference_state_dict(*nets).items() if not k.endswith("num_batches_tracked")}
    torch.save(reference, tmp_path / "old.pth")
    loaded = load_networks(tmp_path / "old.pth", device="cpu")
    cells = random_cells(1, seed=11)
    for a, b in zip(outputs(*nets, cells), outputs(loaded.spinnet, loaded.costnet, cells)):
        assert torch.equal(a, b)


def test_own_format_round_trip(nets, tmp_path):
    path = save_networks(tmp_path / "sub" / "w.pt", *nets, meta={"epochs": 2, "note": "test"})
    assert path.is_file() and list(path.parent.iterdir()) == [path]  # no temp file left
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "bufferx-weights" and raw["version"] == 1
    loaded = load_networks(str(path), device="cpu")
    assert loaded.meta == {"epochs": 2, "note": "test"} and loaded.trained
    cells = random_cells(2, seed=12)
    for a, b in zip(outputs(*nets, cells), outputs(loaded.spinnet, loaded.costnet, cells)):
        assert torch.equal(a, b)


def test_save_rejects_unserialisable_meta(nets, tmp_path):
    with pytest.raises(WeightsError, match="JSON"):
        save_networks(tmp_path / "w.pt", *nets, meta={"array": np.zeros(2)})


def test_default_is_deterministic_random_init_when_nothing_is_shipped(monkeypatch, tmp_path):
    import bufferx.nn.weights as weights

    monkeypatch.setattr(weights, "SHIPPED_WEIGHTS", tmp_path / "absent.pt")
    first, second = load_networks(None, device="cpu"), load_networks(None, device="cpu")
    assert not first.trained and "random" in first.source
    for k, v in first.spinnet.state_dict().items():
        assert torch.equal(v, second.spinnet.state_dict()[k])


def test_default_uses_shipped_file_when_present(nets, monkeypatch, tmp_path):
    import bufferx.nn.weights as weights

    shipped = save_networks(tmp_path / "bufferx.pt", *nets)
    monkeypatch.setattr(weights, "SHIPPED_WEIGHTS", shipped)
    loaded = load_networks(None, device="cpu")
    assert loaded.trained and loaded.source == str(shipped)
    assert torch.equal(loaded.costnet.state_dict()["conv.27.weight"], nets[1].state_dict()["conv.27.weight"])


def test_missing_file_raises_with_path(tmp_path):
    with pytest.raises(WeightsError, match="nope.pt"):
        load_networks(tmp_path / "nope.pt", device="cpu")


def test_garbage_file_raises_with_path(tmp_path):
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"\x00\x01 this is not a checkpoint \xff" * 10)
    with pytest.raises(WeightsError, match="garbage.pt.*not a PyTorch checkpoint"):
        load_networks(path, device="cpu")


def test_pickled_objects_need_trust(nets, tmp_path):
    path = tmp_path / "with_numpy.pth"
    torch.save({"state_dict": to_reference_state_dict(*nets), "best_loss": np.float64(0.5)}, path)
    with pytest.raises(WeightsError, match="trust_pickle=True"):
        load_networks(path, device="cpu")
    loaded = load_networks(path, device="cpu", trust_pickle=True)
    assert torch.equal(loaded.spinnet.state_dict()["conv_net.21.bias"], nets[0].state_dict()["conv_net.21.bias"])


def test_wrong_shape_raises_with_key(nets, tmp_path):
    reference = to_reference_state_dict(*nets)
    reference["Desc.conv_net.ops.3.weight"] = torch.zeros(64, 64, 5, 5)
    torch.save(reference, tmp_path / "bad.pth")
    with pytest.raises(WeightsError, match=r"conv_net\.3\.weight \(64, 64, 5, 5\)"):
        load_networks(tmp_path / "bad.pth", device="cpu")


def test_missing_key_raises_with_key(nets, tmp_path):
    reference = to_reference_state_dict(*nets)
    del reference["Pose.conv.ops.27.bias"]
    torch.save({"model": reference}, tmp_path / "short.pth")
    with pytest.raises(WeightsError, match=r"missing conv\.27\.bias"):
        load_networks(tmp_path / "short.pth", device="cpu")


def test_unrelated_state_dict_raises(tmp_path):
    torch.save({"encoder.weight": torch.zeros(2)}, tmp_path / "other.pth")
    with pytest.raises(WeightsError, match="neither"):
        load_networks(tmp_path / "other.pth", device="cpu")


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="tpu"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA"):
            resolve_device("cuda:0")
