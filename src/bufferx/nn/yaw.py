"""Yaw (rotation about the patch z axis) from a pair of equivariant maps.

Convention (same as ``nn.costnet``): if the target patch equals the source patch
rotated by +theta about z (counter-clockwise), every point's azimuth index grows by
theta / 18 deg, so ``tgt[..., j] = src[..., j - n]``. Both the cost volume's zero and
the correlation's peak sit at n = theta / 18 deg. Every function here returns a
fractional bin index d in [0, 20); the yaw in radians is ``2 pi d / 20``
(``yaw_radians``).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from ..errors import ConfigError
from ..patches import NUM_AZIMUTH

if TYPE_CHECKING:  # torch is imported by the functions that use it: ``yaw_radians`` needs none
    import numpy as np
    import torch


YAW_EXPECTATIONS = ("linear", "circular")


def wrap_bins(index: torch.Tensor, bins: int = NUM_AZIMUTH) -> torch.Tensor:
    """Wrap fractional bin indices into [0, bins) (float remainder can round up to ``bins``)."""
    import torch

    index = torch.remainder(index, bins)
    return torch.where(index >= bins, index - bins, index)


def expected_yaw_index(scores: torch.Tensor, mode: str = "circular") -> torch.Tensor:
    """(B, 20) yaw-bin scores -> (B,) expected bin index in [0, 20).

    ``"linear"``: sum_w p_w w with p = softmax(scores), the reference; a distribution
    split between bins 19 and 0 gives ~9.5. ``"circular"`` [ours]: the angle of
    sum_w p_w exp(i 2 pi w / 20), which gives ~19.5 there.
    """
    import torch

    if mode not in YAW_EXPECTATIONS:
        raise ConfigError(f"yaw expectation mode must be one of {YAW_EXPECTATIONS}, got {mode!r}")
    bins = scores.shape[-1]
    prob = torch.softmax(scores, dim=-1)
    w = torch.arange(bins, dtype=prob.dtype, device=prob.device)
    if mode == "linear":
        return (prob * w).sum(dim=-1)
    angle = 2 * math.pi * w / bins
    mean_angle = torch.atan2((prob * torch.sin(angle)).sum(-1), (prob * torch.cos(angle)).sum(-1))
    return wrap_bins(mean_angle * bins / (2 * math.pi), bins)


def correlation_scores(src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
    """(B, C, H, 20) x2 -> (B, 20) circular cross-correlation over all rows and channels.

    score[b, n] = sum_{c,k,j} src[b, c, k, (j - n) mod 20] * tgt[b, c, k, j]; the
    reference ``EquiMatch``. Computed as a (20 x 20) azimuth Gram matrix per pair, then
    summed along its shifted diagonals, so memory stays O(B * 400).
    """
    import torch

    from .costnet import shift_index_table

    if src_eqv.shape != tgt_eqv.shape or src_eqv.ndim != 4:
        raise ValueError(f"src_eqv and tgt_eqv must be equal (B, C, H, W) shapes, got {tuple(src_eqv.shape)} and {tuple(tgt_eqv.shape)}")
    bins = src_eqv.shape[-1]
    gram = torch.einsum("bckm,bckj->bmj", src_eqv, tgt_eqv)  # gram[b, m, j] = <src[..., m], tgt[..., j]>
    index = shift_index_table(bins, src_eqv.device)  # (n, j) -> (j - n) mod bins
    columns = torch.arange(bins, device=src_eqv.device).expand(bins, bins)
    return gram[:, index, columns].sum(dim=-1)


def refine_circular_peak(scores: torch.Tensor) -> torch.Tensor:
    """(B, W) scores -> (B,) argmax refined by a parabola through its circular neighbours.

    The vertex offset is clipped to [-0.5, 0.5] and taken as 0 where the three values
    are not concave (flat or degenerate). Result in [0, W).
    """
    import torch

    bins = scores.shape[-1]
    peak = scores.argmax(dim=-1)  # (B,)
    rows = torch.arange(scores.shape[0], device=scores.device)
    centre = scores[rows, peak]
    left = scores[rows, torch.remainder(peak - 1, bins)]
    right = scores[rows, torch.remainder(peak + 1, bins)]
    curvature = left - 2 * centre + right
    concave = curvature < 0
    offset = torch.where(concave, 0.5 * (left - right) / torch.where(concave, curvature, torch.ones_like(curvature)), torch.zeros_like(curvature))
    offset = offset.clamp(-0.5, 0.5)
    return wrap_bins(peak.to(scores.dtype) + offset, bins)


def correlation_yaw_index(src_eqv: torch.Tensor, tgt_eqv: torch.Tensor) -> torch.Tensor:
    """(B, C, H, 20) x2 -> (B,) sub-bin yaw index in [0, 20) [ours]: the cheap CPU alternative to CostNet.

    Argmax of ``correlation_scores`` over all rows, refined by ``refine_circular_peak``.
    """
    return refine_circular_peak(correlation_scores(src_eqv, tgt_eqv))


def yaw_radians(index: torch.Tensor | np.ndarray, bins: int = NUM_AZIMUTH) -> torch.Tensor | np.ndarray:
    """Fractional bin index d -> yaw angle 2 pi d / bins in radians (counter-clockwise about z).

    A multiply: a torch tensor or a numpy array (or a number) in, the same kind out; imports no torch."""
    return index * (2 * math.pi / bins)
