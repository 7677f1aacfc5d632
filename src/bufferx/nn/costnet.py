"""CostNet: the learned yaw head on a pair of equivariant maps (docs/ALGORITHM.md section 5.2).

Shift convention (shared with ``nn.yaw``): if the target patch is the source patch
rotated by +theta about z (counter-clockwise), every azimuth index grows by
n = theta / 18 deg, so ``tgt[..., j] = src[..., j - n]``. The cost volume's slice n
compares ``src`` shifted by n with ``tgt``; it is zero at the true n. This is the
reference's ``index_list`` ordering, so reference CostNet weights keep their meaning.

Layer indices follow the reference ``Pose.conv.ops.{i}`` (our ``conv.{i}``).
"""
from __future__ import annotations

import torch
from torch import nn

from ..patches import DESCRIPTOR_DIM, NUM_AZIMUTH, NUM_POLAR
from .spinnet import init_he

COST_ROWS = slice(1, NUM_POLAR - 1)  # elevation rows 1..5: the pole rows are left out


def shift_index_table(bins: int = NUM_AZIMUTH, device: torch.device | str | None = None) -> torch.Tensor:
    """(bins, bins) long table, entry [n, j] = (j - n) mod bins: src index seen at j under shift n."""
    n = torch.arange(bins, device=device).view(-1, 1)
    j = torch.arange(bins, device=device).view(1, -1)
    return torch.remainder(j - n, bins)


def _check_equivariant_pair(src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> None:
    expected = (DESCRIPTOR_DIM, NUM_POLAR, NUM_AZIMUTH)
    for name, x in (("src_eqv", src_eqv), ("tgt_eqv", tgt_eqv)):
        if x.ndim != 4 or tuple(x.shape[1:]) != expected:
            raise ValueError(f"{name} must have shape (B, {', '.join(map(str, expected))}), got {tuple(x.shape)}")
    if src_eqv.shape[0] != tgt_eqv.shape[0]:
        raise ValueError(f"src_eqv and tgt_eqv batch sizes differ: {src_eqv.shape[0]} vs {tgt_eqv.shape[0]}")


def cost_volume(src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
    """(B, 32, 7, 20) x2 -> V (B, 32, 20 shifts, 5 rows, 20 azimuth).

    V[b, c, n, k, j] = src[b, c, 1 + k, (j - n) mod 20] - tgt[b, c, 1 + k, j].
    """
    _check_equivariant_pair(src_eqv, tgt_eqv)
    src, tgt = src_eqv[:, :, COST_ROWS], tgt_eqv[:, :, COST_ROWS]  # (B, 32, 5, 20)
    index = shift_index_table(NUM_AZIMUTH, src.device)  # (n, j)
    shifted = src[..., index]  # (B, 32, 5, n, j)
    return shifted.permute(0, 1, 3, 2, 4) - tgt.unsqueeze(2)


def _conv_block(c_in: int, c_out: int, kernel: tuple[int, int, int]) -> list[nn.Module]:
    return [nn.Conv3d(c_in, c_out, kernel_size=kernel), nn.BatchNorm3d(c_out, affine=False), nn.ReLU()]


def _cost_conv() -> nn.Sequential:
    """Indices 0..27 as the reference ``CostNet.ops``; no padding anywhere.

    (32, 20, 5, 20) -> 3x3x3 (32, 18, 3, 18) -> 3x3x3 (64, 16, 1, 16) -> seven 3x1x3
    (.., 14..2, 1, 14..2) -> (32, 2, 1, 2) -> 2x1x2 (20, 1, 1, 1).
    """
    layers = _conv_block(DESCRIPTOR_DIM, 32, (3, 3, 3)) + _conv_block(32, 64, (3, 3, 3))
    channels = [64, 64, 128, 128, 64, 64, 32, 32]
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += _conv_block(c_in, c_out, (3, 1, 3))
    layers.append(nn.Conv3d(32, NUM_AZIMUTH, kernel_size=(2, 1, 2)))  # no BN / ReLU: the scores
    return nn.Sequential(*layers)


class CostNet(nn.Module):
    """(B, 32, 7, 20) src and tgt equivariant maps -> yaw-bin scores (B, 20). 482,420 parameters.

    Score w is the (unnormalised) belief that tgt is src rotated by w * 18 deg.
    """

    def __init__(self) -> None:
        super().__init__()
        self.conv = _cost_conv()
        init_he(self)

    def forward(self, src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
        return self.conv(cost_volume(src_eqv, tgt_eqv)).flatten(1)
