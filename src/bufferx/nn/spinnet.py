"""Mini-SpinNet: the SO(2)-equivariant patch descriptor network (docs/ALGORITHM.md section 4.2).

Input: the spherical binning of a normalised, z-aligned patch, (B, 3, 420, 10): 3
coordinates, 420 cells ordered [radial 3][polar 7][azimuth 20], 10 samples per cell,
every sample already rotated into azimuth sector 0's frame. Rolling the azimuth
index by one is then the same as rotating the patch by 18 degrees about z, and
because every azimuth padding below is circular the cylindrical map rolls with it.

Layer indices follow the reference checkpoint (``Desc.conv_net.ops.{i}`` is our
``conv_net.{i}``), so a reference state dict maps over by renaming only.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..patches import DESCRIPTOR_DIM, NUM_AZIMUTH, NUM_CELLS, NUM_POLAR, NUM_SHELLS, SAMPLES_PER_CELL

POINT_FEATURES = 16


def pad_cylindrical(x: torch.Tensor, pad: int = 1) -> torch.Tensor:
    """Pad the last dim (azimuth) circularly and the one before (elevation) with zeros.

    (..., H, W) -> (..., H + 2 pad, W + 2 pad). Azimuth wraps around the z axis, so
    its neighbours are real data; elevation ends at the poles, so it gets zeros.
    """
    x = torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1)
    return F.pad(x, (0, 0, pad, pad))


class CylindricalConv2d(nn.Conv2d):
    """Conv2d on (B, C, elevation, azimuth) maps with ``pad_cylindrical`` padding first.

    A plain ``nn.Conv2d`` subclass (no extra parameters, same state-dict keys); the
    output keeps the input's (H, W) for a 3x3 kernel.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3):
        super().__init__(in_channels, out_channels, kernel_size=kernel_size)
        self.cylinder_pad = (kernel_size - 1) // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return super().forward(pad_cylindrical(x, self.cylinder_pad))


class RadialCollapseConv3d(nn.Conv3d):
    """Conv3d k3 on (B, C, 3 radial, 7 elevation, 20 azimuth) -> (B, C_out, 7, 20).

    Pads azimuth circularly and elevation with zeros, the radial dim not at all, so the
    3 shells collapse to one, which is squeezed away.
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__(in_channels, out_channels, kernel_size=3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[2] != self.kernel_size[0]:
            raise ValueError(f"RadialCollapseConv3d expects {self.kernel_size[0]} radial shells, got shape {tuple(x.shape)}")
        return super().forward(pad_cylindrical(x, 1)).squeeze(2)


def _conv_net() -> nn.Sequential:
    """Indices 0..21, as the reference ``Cylindrical_Net.ops``: conv at 0, 3, ..., 21."""
    layers: list[nn.Module] = [RadialCollapseConv3d(POINT_FEATURES, 64), nn.BatchNorm2d(64, affine=False), nn.ReLU()]
    channels = [64, 64, 128, 128, 64, 64, 32]
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [CylindricalConv2d(c_in, c_out), nn.BatchNorm2d(c_out, affine=False), nn.ReLU()]
    layers.append(CylindricalConv2d(DESCRIPTOR_DIM, DESCRIPTOR_DIM))  # no BN / ReLU: the cylindrical map
    return nn.Sequential(*layers)


class MiniSpinNet(nn.Module):
    """(B, 3, 420, 10) binned patches -> descriptor (B, 32), equivariant map (B, 32, 7, 20).

    The descriptor is unit-norm and invariant to an azimuth roll of the input; the
    equivariant map is unit-norm over channels at each cell and rolls with the input.
    425,187 parameters.
    """

    def __init__(self) -> None:
        super().__init__()
        self.pnt_layer = nn.Sequential(nn.Conv2d(3, POINT_FEATURES, kernel_size=1), nn.BatchNorm2d(POINT_FEATURES), nn.ReLU())
        self.conv_net = _conv_net()
        self.pool_layer = nn.Sequential(
            nn.Conv2d(DESCRIPTOR_DIM, 16, kernel_size=1),
            nn.BatchNorm2d(16),
            nn.ReLU(),
            nn.Conv2d(16, 1, kernel_size=1),
            nn.BatchNorm2d(1),
            nn.ReLU(),
        )
        init_he(self)

    def cylindrical_map(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, 3, 420, 10) -> unnormalised cylindrical map C (B, 32, 7, 20)."""
        expected = (3, NUM_CELLS, SAMPLES_PER_CELL)
        if cells.ndim != 4 or tuple(cells.shape[1:]) != expected:
            raise ValueError(f"MiniSpinNet input must have shape (B, {', '.join(map(str, expected))}), got {tuple(cells.shape)}")
        x = self.pnt_layer(cells).amax(dim=-1)  # (B, 16, 420): max over the samples of a cell
        x = x.view(x.shape[0], POINT_FEATURES, NUM_SHELLS, NUM_POLAR, NUM_AZIMUTH)
        return self.conv_net(x)

    def forward(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, 420, 10) -> (descriptor (B, 32), equivariant map (B, 32, 7, 20))."""
        cmap = self.cylindrical_map(cells)
        weights = self.pool_layer(cmap)  # (B, 1, 7, 20) attention over cells
        descriptor = F.normalize((cmap * weights).mean(dim=(2, 3)), p=2, dim=1)
        equivariant = F.normalize(cmap, p=2, dim=1)
        return descriptor, equivariant


def init_he(module: nn.Module) -> None:
    """He-normal conv weights and zero biases, in place.

    With BatchNorm's untrained statistics (mean 0, var 1) this keeps activations at a
    steady scale through the stack, so an untrained network still gives non-zero
    attention weights and descriptors (PyTorch's default init shrinks them to zero).
    """
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.Conv3d)):
            nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
            nn.init.zeros_(layer.bias)


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters (buffers such as BN running stats excluded)."""
    return sum(p.numel() for p in module.parameters())
