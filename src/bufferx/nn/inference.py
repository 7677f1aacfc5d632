"""Inference-only copies of the two networks: BatchNorm folded, weights pre-cast, channels-last.

Training and checkpoints use ``MiniSpinNet`` / ``CostNet`` (nn/spinnet.py, nn/costnet.py);
``register`` runs these frozen copies, which compute the same functions:

- every BatchNorm (eval statistics) is folded into the convolution before it, so a layer is
  one conv + an in-place ReLU;
- the weights are cast once to the compute dtype (no per-call autocast casts) and stored
  channels-last, the layout oneDNN's kernels want, so no layout reorders happen between
  layers (measured: 1.85x over bf16 autocast of the plain module on this project's CPU);
- the point MLP (1x1 conv 3 -> 16 + BN + ReLU, then max over a cell's 10 samples) runs fused
  with the spherical binning in a compiled loop (patches.spherical_point_features; the
  (M, 3, 420, 10) grid is never built) and feeds ``from_point_features``; ``forward`` keeps the
  binned-input path, with the ReLU after the max (ReLU is monotonic, so they commute);
- the azimuth padding stays circular (one concatenation per layer) and the elevation
  padding is the convolution's own zero padding.

float32 results equal the plain modules' to ~1e-6 (tests/test_nn.py); bfloat16 results
differ by ~1e-2 in descriptor entries, which BENCHMARKS.md shows does not change
registration success.
"""
from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from .costnet import COST_ROWS, CostNet
from ..patches import NUM_AZIMUTH, NUM_POLAR, NUM_SHELLS
from .spinnet import POINT_FEATURES, MiniSpinNet

PRECISIONS = ("float32", "bfloat16")


def bf16_supported(device: torch.device) -> bool:
    """True when bf16 convolutions are native on ``device`` (CUDA with bf16, or a CPU with AVX512-BF16/AMX)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type == "cpu":
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False
    return False


def resolve_precision(precision: str, device: torch.device) -> torch.dtype:
    """"auto" (bf16 where native, else float32), "float32" or "bfloat16" -> torch dtype."""
    if precision == "auto":
        return torch.bfloat16 if bf16_supported(device) else torch.float32
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be 'auto' or one of {PRECISIONS}, got {precision!r}")
    return torch.bfloat16 if precision == "bfloat16" else torch.float32


def bf16_autocast(device: torch.device, enabled: bool):
    """bfloat16 autocast on ``device`` when enabled, a no-op context otherwise (training's ``TrainConfig.bf16``;
    ``register`` needs none: its frozen copies hold weights pre-cast to the ``resolve_precision`` dtype)."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=enabled)


def fold_batchnorm(conv: nn.Module, bn: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor]:
    """(conv, following eval BatchNorm or None) -> (weight, bias) of one conv computing both."""
    weight = conv.weight.detach().clone()
    bias = conv.bias.detach().clone() if conv.bias is not None else torch.zeros(weight.shape[0])
    if bn is None:
        return weight, bias
    scale = torch.rsqrt(bn.running_var + bn.eps)
    shift = -bn.running_mean * scale
    if bn.affine:
        scale, shift = scale * bn.weight.detach(), shift * bn.weight.detach() + bn.bias.detach()
    return weight * scale.view(-1, *([1] * (weight.ndim - 1))), bias * scale + shift


def _conv_bn_relu_triples(ops: nn.Sequential) -> list[tuple[nn.Module, nn.Module | None, bool]]:
    """Split a conv [BN] [ReLU] ... stack into (conv, bn or None, relu?) triples."""
    layers, items, i = [], list(ops), 0
    while i < len(items):
        conv, i = items[i], i + 1
        bn = items[i] if i < len(items) and isinstance(items[i], nn.modules.batchnorm._BatchNorm) else None
        i += bn is not None
        relu = i < len(items) and isinstance(items[i], nn.ReLU)
        i += relu
        layers.append((conv, bn, relu))
    return layers


def _channels_last(w: torch.Tensor) -> torch.Tensor:
    return w.contiguous(memory_format=torch.channels_last_3d if w.ndim == 5 else torch.channels_last)


class _FoldedStack(nn.Module):
    """conv(+folded BN)(+ReLU) layers with pre-cast channels-last weights."""

    def __init__(self, ops: nn.Sequential, dtype: torch.dtype, device: torch.device):
        super().__init__()
        self.relu: list[bool] = []
        for k, (conv, bn, relu) in enumerate(_conv_bn_relu_triples(ops)):
            weight, bias = fold_batchnorm(conv, bn)
            self.register_buffer(f"w{k}", _channels_last(weight.to(device, dtype)))
            self.register_buffer(f"b{k}", bias.to(device, dtype))
            self.relu.append(relu)

    def layer(self, k: int) -> tuple[torch.Tensor, torch.Tensor, bool]:
        return getattr(self, f"w{k}"), getattr(self, f"b{k}"), self.relu[k]


class InferenceSpinNet(nn.Module):
    """Frozen Mini-SpinNet: (B, 3, 420, 10) -> (descriptor (B, 32), equivariant map (B, 32, 7, 20)), float32 out."""

    def __init__(self, spinnet: MiniSpinNet, dtype: torch.dtype = torch.float32, device: torch.device | None = None):
        super().__init__()
        device = device or next(spinnet.parameters()).device
        spinnet = copy.deepcopy(spinnet).eval()
        self.dtype = dtype
        point_weight, point_bias = fold_batchnorm(spinnet.pnt_layer[0], spinnet.pnt_layer[1])
        self.register_buffer("point_weight", point_weight.view(POINT_FEATURES, 3).to(device, dtype))
        self.register_buffer("point_bias", point_bias.to(device, dtype))
        self.conv = _FoldedStack(spinnet.conv_net, dtype, device)
        self.pool = _FoldedStack(spinnet.pool_layer, dtype, device)

    def point_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The folded point layer: weight (16, 3), bias (16,) float32 (for patches.spherical_point_features)."""
        return self.point_weight.float().cpu(), self.point_bias.float().cpu()

    def forward(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, 420, 10) binned patches -> (descriptor (B, 32), equivariant map (B, 32, 7, 20))."""
        x = cells.to(self.dtype)
        # point MLP, max over the samples, then ReLU (monotonic, so it commutes with the max)
        x = (x.permute(0, 2, 3, 1) @ self.point_weight.t()).amax(dim=2)  # (B, 420, 16)
        return self.from_point_features(torch.relu_(x + self.point_bias))

    def from_point_features(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 420, 16) point-layer output (after the max and ReLU) -> (descriptor (B, 32), map (B, 32, 7, 20))."""
        b = features.shape[0]
        # (B, 420, 16) memory is (B, 3, 7, 20, 16): exactly a channels-last (B, 16, 3, 7, 20) tensor
        x = features.to(self.dtype).reshape(b, NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH, POINT_FEATURES)
        x = x.permute(0, 4, 1, 2, 3)
        for k in range(len(self.conv.relu)):
            weight, bias, relu = self.conv.layer(k)
            x = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)  # circular azimuth
            if weight.ndim == 5:  # the radial collapse: 3 shells -> 1
                x = F.conv3d(x, weight, bias, padding=(0, 1, 0)).squeeze(2).contiguous(memory_format=torch.channels_last)
            else:
                x = F.conv2d(x, weight, bias, padding=(1, 0))
            if relu:
                x = torch.relu_(x)
        cmap = x.float()
        attention = x
        for k in range(len(self.pool.relu)):
            weight, bias, relu = self.pool.layer(k)
            attention = F.conv2d(attention, weight, bias)
            if relu:
                attention = torch.relu_(attention)
        descriptor = F.normalize((cmap * attention.float()).mean(dim=(2, 3)), p=2, dim=1)
        return descriptor, F.normalize(cmap, p=2, dim=1).contiguous()


class FirstCostLayer(nn.Module):
    """CostNet's first convolution (+ folded BN) applied to ``costnet.cost_volume(src, tgt)`` without building
    the volume: (B, 32, 7, 20) x 2 -> (B, O, 18, 3, 18) before the ReLU.

    The volume's entry at (shift n, row k, azimuth j) is src[k, j - n] - tgt[k, j] (azimuth mod 20) and a
    convolution is linear, so it splits. The target term does not depend on n: the kernel summed over its
    shift taps, one 2D convolution over (row, azimuth). The source term depends on j - n alone: a tap (a, d)
    (shift, azimuth) lands on azimuth offset d - a, so it is a 2D convolution with a 5-wide circular kernel,
    read back at (j - n) mod 20 by one gather. 1.4M multiply-adds a pair instead of the volume's 27M: CostNet
    1.9x faster on ONNX Runtime (BENCHMARKS.md, "Speed"); the same function to float rounding (tests/test_nn.py).
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, dtype: torch.dtype, device: torch.device):
        super().__init__()
        weight = weight.detach().to(device, torch.float64)  # (O, C, shift, row, azimuth) taps, summed exactly
        out_channels, in_channels, shifts, rows, azimuths = weight.shape
        source_kernel = weight.new_zeros(out_channels, in_channels, rows, azimuths + shifts - 1)
        for a in range(shifts):  # tap (a, d) -> azimuth offset d - a, stored at d - a + shifts - 1
            source_kernel[..., shifts - 1 - a : shifts - 1 - a + azimuths] += weight[:, :, a]
        self.register_buffer("source_kernel", source_kernel.to(dtype))
        self.register_buffer("target_kernel", weight.sum(dim=2).to(dtype))
        self.register_buffer("bias", bias.detach().to(device, dtype))
        self.wrap = (shifts - 1, azimuths - 1)  # azimuth bins wrapped onto each side of the source rows
        n = torch.arange(NUM_AZIMUTH - shifts + 1, device=device).view(-1, 1, 1)
        k = torch.arange(COST_ROWS.stop - COST_ROWS.start - rows + 1, device=device).view(1, -1, 1)
        j = torch.arange(NUM_AZIMUTH - azimuths + 1, device=device).view(1, 1, -1)
        self.register_buffer("read_back", k * NUM_AZIMUTH + torch.remainder(j - n, NUM_AZIMUTH))  # (18, 3, 18)

    def forward(self, src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
        src, tgt = src_eqv[:, :, COST_ROWS], tgt_eqv[:, :, COST_ROWS]  # (B, 32, 5, 20)
        left, right = self.wrap
        wrapped = torch.cat([src[..., NUM_AZIMUTH - left :], src, src[..., :right]], dim=-1)  # (B, 32, 5, 24)
        source_term = F.conv2d(wrapped, self.source_kernel, self.bias)  # (B, O, 3, 20): at azimuth j - n
        target_term = F.conv2d(tgt, self.target_kernel)  # (B, O, 3, 18)
        return source_term.flatten(2)[:, :, self.read_back] - target_term.unsqueeze(2)


class InferenceCostNet(nn.Module):
    """Frozen CostNet: (B, 32, 7, 20) x 2 -> yaw-bin scores (B, 20) float32."""

    def __init__(self, costnet: CostNet, dtype: torch.dtype = torch.float32, device: torch.device | None = None):
        super().__init__()
        device = device or next(costnet.parameters()).device
        self.dtype = dtype
        ops = copy.deepcopy(costnet).eval().conv
        self.conv = _FoldedStack(ops, dtype, device)  # layer 0 runs as ``first``
        conv, bn, relu = _conv_bn_relu_triples(ops)[0]
        self.first, self.first_relu = FirstCostLayer(*fold_batchnorm(conv, bn), dtype, device), relu

    def forward(self, src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
        x = self.first(src_eqv.to(self.dtype), tgt_eqv.to(self.dtype))
        x = (torch.relu_(x) if self.first_relu else x).contiguous(memory_format=torch.channels_last_3d)
        for k in range(1, len(self.conv.relu)):
            weight, bias, relu = self.conv.layer(k)
            x = F.conv3d(x, weight, bias)
            if relu:
                x = torch.relu_(x)
        return x.flatten(1).float()
