"""CompactSpinNet: a small SO(2)-equivariant patch descriptor network, distilled from Mini-SpinNet.

Same input and outputs as ``MiniSpinNet`` (nn/spinnet.py): (B, 3, 420, 10) binned patches ->
a unit-norm 32-d descriptor, invariant to an azimuth roll of the input, and a (B, 32, 7, 20)
equivariant map, unit-norm over channels at each cell, that rolls exactly with the input.
Every layer is a convolution over (elevation, azimuth) with circular azimuth padding and zero
elevation padding (``pad_cylindrical``), a 1x1 convolution, a BatchNorm, a ReLU or a residual sum,
all of which commute with an azimuth roll; the descriptor is an attention-weighted mean over the
cells, which a roll does not change.

Layers (default widths, ``CompactConfig``):

- point layer 1x1 conv 3 -> 16 + BN + ReLU, max over a cell's 10 samples: Mini-SpinNet's own, copied
  and frozen by the distillation (training/distill.py), so the fused binning kernel
  ``patches.spherical_point_features`` serves both networks and training caches its output;
- radial collapse: Conv3d k3 16 -> 32 over (3 shells, 7, 20) -> (7, 20), BN, ReLU;
- 1x1 conv 32 -> 64, BN, ReLU;
- ``blocks`` residual depthwise-separable blocks at 64 channels: depthwise 3x3 + BN + ReLU,
  1x1 conv + BN, sum with the input, ReLU;
- head: depthwise 3x3 + BN + ReLU, 1x1 conv 64 -> 32 (no BN / ReLU): the cylindrical map;
- attention pool 1x1 32 -> 16 -> 1, as Mini-SpinNet.

``macs_per_patch`` counts multiply-adds of one patch for either network (benchmarks/compact_network.py,
tests/test_compact.py). ``InferenceCompactSpinNet`` is the frozen copy ``register`` runs (BatchNorm
folded, like nn/inference.py does for Mini-SpinNet).
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..patches import DESCRIPTOR_DIM, NUM_AZIMUTH, NUM_CELLS, NUM_POLAR, NUM_SHELLS, SAMPLES_PER_CELL
from .spinnet import RadialCollapseConv3d, init_he, pad_cylindrical


@dataclass(frozen=True)
class CompactConfig:
    point_features: int = 16
    stem: int = 32  # channels out of the radial collapse
    width: int = 64  # channels of the depthwise-separable blocks
    blocks: int = 4


class CircularConv2d(nn.Conv2d):
    """Conv2d (optionally grouped / depthwise) with ``pad_cylindrical`` padding first; keeps (H, W) for k3."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, groups: int = 1):
        super().__init__(in_channels, out_channels, kernel_size=kernel_size, groups=groups)
        self.cylinder_pad = (kernel_size - 1) // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(pad_cylindrical(x, self.cylinder_pad) if self.cylinder_pad else x)


class SeparableBlock(nn.Module):
    """x -> ReLU(x + BN(pw(ReLU(BN(dw3x3(x)))))), channels kept."""

    def __init__(self, channels: int):
        super().__init__()
        self.dw = CircularConv2d(channels, channels, 3, groups=channels)
        self.bn1 = nn.BatchNorm2d(channels)
        self.pw = nn.Conv2d(channels, channels, 1)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.bn1(self.dw(x)))
        return torch.relu(x + self.bn2(self.pw(y)))


class CompactSpinNet(nn.Module):
    """(B, 3, 420, 10) binned patches -> descriptor (B, 32), equivariant map (B, 32, 7, 20)."""

    def __init__(self, config: CompactConfig = CompactConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.pnt_layer = nn.Sequential(nn.Conv2d(3, c.point_features, 1), nn.BatchNorm2d(c.point_features), nn.ReLU())
        self.stem = nn.Sequential(RadialCollapseConv3d(c.point_features, c.stem), nn.BatchNorm2d(c.stem), nn.ReLU(),
                                  nn.Conv2d(c.stem, c.width, 1), nn.BatchNorm2d(c.width), nn.ReLU())
        self.blocks = nn.Sequential(*[SeparableBlock(c.width) for _ in range(c.blocks)])
        self.head = nn.Sequential(CircularConv2d(c.width, c.width, 3, groups=c.width), nn.BatchNorm2d(c.width), nn.ReLU(),
                                  nn.Conv2d(c.width, DESCRIPTOR_DIM, 1))
        self.pool_layer = nn.Sequential(
            nn.Conv2d(DESCRIPTOR_DIM, 16, 1), nn.BatchNorm2d(16), nn.ReLU(),
            nn.Conv2d(16, 1, 1), nn.BatchNorm2d(1), nn.ReLU(),
        )
        init_he(self)

    def point_features(self, cells: torch.Tensor) -> torch.Tensor:
        expected = (3, NUM_CELLS, SAMPLES_PER_CELL)
        if cells.ndim != 4 or tuple(cells.shape[1:]) != expected:
            raise ValueError(f"CompactSpinNet input must have shape (B, {', '.join(map(str, expected))}), got {tuple(cells.shape)}")
        return self.pnt_layer(cells).amax(dim=-1)  # (B, F, 420)

    def cylindrical_map(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, 3, 420, 10) -> unnormalised cylindrical map (B, 32, 7, 20)."""
        return self._map_from_channels(self.point_features(cells))

    def _map_from_channels(self, x: torch.Tensor) -> torch.Tensor:
        x = x.reshape(x.shape[0], -1, NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH)
        return self.head(self.blocks(self.stem(x)))

    def from_point_features(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 420, F) point-layer output (after the max and ReLU) -> (descriptor, map). Distillation trains
        from these: the point layer is Mini-SpinNet's, frozen, so its output is cached once."""
        return self._outputs(self._map_from_channels(features.transpose(1, 2)))

    def forward(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._outputs(self.cylindrical_map(cells))

    def _outputs(self, cmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        weights = self.pool_layer(cmap)
        descriptor = F.normalize((cmap * weights).mean(dim=(2, 3)), p=2, dim=1)
        return descriptor, F.normalize(cmap, p=2, dim=1)


# ---------------------------------------------------------------- inference copy

def _fold(conv: nn.Module, bn: nn.Module | None) -> tuple[torch.Tensor, torch.Tensor]:
    from .inference import fold_batchnorm

    return fold_batchnorm(conv, bn)


class InferenceCompactSpinNet(nn.Module):
    """Frozen CompactSpinNet, BatchNorm folded into the convolutions; same functions as the module.

    ``point_layer()`` / ``from_point_features`` as ``nn.inference.InferenceSpinNet``, so the
    pipeline's ``NetworkEncoder`` runs either network.
    """

    def __init__(self, net: CompactSpinNet, dtype: torch.dtype = torch.float32, device: torch.device | None = None):
        super().__init__()
        device = device or next(net.parameters()).device
        net = copy.deepcopy(net).eval()
        self.dtype = dtype
        self.point_features_count = net.config.point_features
        w, b = _fold(net.pnt_layer[0], net.pnt_layer[1])
        self._store("point", w.view(-1, 3), b, device)
        self._store("stem0", *_fold(net.stem[0], net.stem[1]), device)
        self._store("stem1", *_fold(net.stem[3], net.stem[4]), device)
        self.n_blocks = len(net.blocks)
        for k, block in enumerate(net.blocks):
            self._store(f"dw{k}", *_fold(block.dw, block.bn1), device)
            self._store(f"pw{k}", *_fold(block.pw, block.bn2), device)
        self._store("head_dw", *_fold(net.head[0], net.head[1]), device)
        self._store("head_pw", *_fold(net.head[3], None), device)
        self._store("pool0", *_fold(net.pool_layer[0], net.pool_layer[1]), device)
        self._store("pool1", *_fold(net.pool_layer[3], net.pool_layer[4]), device)

    def _store(self, name: str, weight: torch.Tensor, bias: torch.Tensor, device) -> None:
        self.register_buffer(f"{name}_w", weight.to(device, self.dtype))
        self.register_buffer(f"{name}_b", bias.to(device, self.dtype))

    def _wb(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, f"{name}_w"), getattr(self, f"{name}_b")

    def point_layer(self) -> tuple[torch.Tensor, torch.Tensor]:
        w, b = self._wb("point")
        return w.float().cpu(), b.float().cpu()

    def forward(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w, b = self._wb("point")
        x = (cells.to(self.dtype).permute(0, 2, 3, 1) @ w.t()).amax(dim=2)  # (B, 420, F)
        return self.from_point_features(torch.relu_(x + b))

    def _dw(self, name: str, x: torch.Tensor) -> torch.Tensor:
        w, b = self._wb(name)
        x = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)
        return F.conv2d(x, w, b, padding=(1, 0), groups=w.shape[0])

    def from_point_features(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 420, F) point-layer output (after the max and ReLU) -> (descriptor, map)."""
        b = features.shape[0]
        x = features.to(self.dtype).reshape(b, NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH, self.point_features_count)
        x = x.permute(0, 4, 1, 2, 3)
        x = torch.cat([x[..., -1:], x, x[..., :1]], dim=-1)
        w, bias = self._wb("stem0")
        x = torch.relu_(F.conv3d(x, w, bias, padding=(0, 1, 0)).squeeze(2))
        w, bias = self._wb("stem1")
        x = torch.relu_(F.conv2d(x, w, bias))
        for k in range(self.n_blocks):
            y = torch.relu_(self._dw(f"dw{k}", x))
            w, bias = self._wb(f"pw{k}")
            x = torch.relu_(x + F.conv2d(y, w, bias))
        x = torch.relu_(self._dw("head_dw", x))
        w, bias = self._wb("head_pw")
        cmap = F.conv2d(x, w, bias)
        w, bias = self._wb("pool0")
        attention = torch.relu_(F.conv2d(cmap, w, bias))
        w, bias = self._wb("pool1")
        attention = torch.relu_(F.conv2d(attention, w, bias))
        cmap = cmap.float()
        descriptor = F.normalize((cmap * attention.float()).mean(dim=(2, 3)), p=2, dim=1)
        return descriptor, F.normalize(cmap, p=2, dim=1).contiguous()


# ---------------------------------------------------------------- multiply-adds

def macs_per_patch(net: nn.Module) -> int:
    """Multiply-adds of one (1, 3, 420, 10) patch through ``net``'s convolutions (biases, BN, ReLU,
    pooling and normalisation not counted; they are a few per output element), by forward hooks."""
    total = 0

    def hook(module: nn.Module, inputs, output) -> None:
        nonlocal total
        kernel = int(torch.tensor(module.weight.shape[1:]).prod())  # in_channels / groups * k...
        total += int(output.numel()) * kernel

    handles = [m.register_forward_hook(hook) for m in net.modules() if isinstance(m, (nn.Conv2d, nn.Conv3d))]
    was_training = net.training
    try:
        net.eval()
        with torch.no_grad():
            net(torch.zeros(1, 3, NUM_CELLS, SAMPLES_PER_CELL))
    finally:
        for h in handles:
            h.remove()
        net.train(was_training)
    return total


def config_to_dict(config: CompactConfig) -> dict:
    return asdict(config)
