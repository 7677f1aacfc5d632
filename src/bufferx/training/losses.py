"""Losses of the two training stages (docs/ALGORITHM.md section 9)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..nn.yaw import correlation_scores, expected_yaw_index
from ..patches import NUM_AZIMUTH


def batch_hard_contrastive(
    desc_source: torch.Tensor,
    desc_target: torch.Tensor,
    target_keypoints: torch.Tensor,
    safe_radius: torch.Tensor,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch-hard contrastive loss and the in-batch top-1 matching accuracy.

    desc_*: (B, D) unit descriptors of positive pairs (row i matches row i).
    target_keypoints: (B, 3); safe_radius: (B,) — negatives whose target keypoint lies
    within the safe radius of the positive's are not negatives and are excluded.
    """
    dist = torch.cdist(desc_source.float(), desc_target.float())  # (B, B)
    pos = dist.diagonal()
    near = torch.cdist(target_keypoints, target_keypoints) < safe_radius[:, None]
    big = dist.detach().max() + 10.0
    masked = dist + big * near.float()  # the diagonal is always "near" (distance 0)
    hardest_row = masked.min(dim=1).values
    hardest_col = masked.min(dim=0).values
    loss = F.relu(pos - pos_margin).pow(2).mean() + 0.5 * (
        F.relu(neg_margin - hardest_row).pow(2).mean() + F.relu(neg_margin - hardest_col).pow(2).mean()
    )
    accuracy = (pos < hardest_row).float().mean()
    return loss, accuracy


def equivariance_cross_entropy(eqv_source: torch.Tensor, eqv_target: torch.Tensor, yaw: torch.Tensor):
    """Cross-entropy of the NUM_AZIMUTH (20) circular-correlation scores against the integer yaw label.

    eqv_*: (B, 32, 7, 20); yaw: (B,) continuous label in bins. Returns (loss, accuracy
    within half a bin of the label).
    """
    scores = correlation_scores(eqv_source.float(), eqv_target.float())
    label = torch.round(yaw).long() % NUM_AZIMUTH
    # correlation of unit maps lies in [-140, 140]; a temperature makes the softmax usable
    loss = F.cross_entropy(scores / 10.0, label)
    accuracy = (scores.argmax(dim=1) == label).float().mean()
    return loss, accuracy


def circular_bin_error(estimate: torch.Tensor, label: torch.Tensor, bins: int = NUM_AZIMUTH) -> torch.Tensor:
    """Signed circular difference estimate - label in [-bins/2, bins/2)."""
    return torch.remainder(estimate - label + bins / 2, bins) - bins / 2


def yaw_huber(scores: torch.Tensor, yaw: torch.Tensor, expectation: str = "circular", delta: float = 1.0):
    """Stage 2: Huber loss between the expected yaw index and the label (circular difference)."""
    estimate = expected_yaw_index(scores.float(), expectation)
    error = circular_bin_error(estimate, yaw)
    loss = F.huber_loss(error, torch.zeros_like(error), delta=delta)
    return loss, error.abs()
