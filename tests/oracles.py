"""Stand-ins for the networks shared by the tests (importable as ``oracles``: pyproject's
``[tool.pytest.ini_options] pythonpath = ["tests"]``): encoders that know the answer, and random
binned-patch cells with the azimuth roll that the equivariance tests apply."""
from __future__ import annotations

import numpy as np
import torch

from bufferx import BufferXConfig
from bufferx.nn.encoders import CorrelationYaw, PatchBatch
from bufferx.pipeline import BufferX


class GroundTruthOracle:
    """PatchEncoder that knows T_target_source in the pipeline's working frame."""

    def __init__(self, T_target_source: np.ndarray, offset: np.ndarray):
        # working frame = original frame minus the target centroid (InputConfig.subtract_offset)
        R = T_target_source[:3, :3]
        self.R = R
        self.t_work = T_target_source[:3, 3] + R @ offset - offset
        self.calls = 0

    def encode(self, batch: PatchBatch):
        self.calls += 1
        if batch.role == "source":
            positions = batch.keypoints @ self.R.T + self.t_work
            heading_vector = batch.frames @ (self.R.T @ np.array([1.0, 0.0, 0.0]))
        else:
            positions = batch.keypoints
            heading_vector = batch.frames @ np.array([1.0, 0.0, 0.0])
        heading_bins = np.arctan2(heading_vector[:, 1], heading_vector[:, 0]) / (2 * np.pi / 20)
        j = np.arange(20)
        channel_phase = np.linspace(0, np.pi, 32, endpoint=False)
        # f_c(j - heading): tgt[j] = src[j - n] exactly when n = heading_t - heading_s
        pattern = np.cos(2 * np.pi * (j[None, None, :] - heading_bins[:, None, None]) / 20 + channel_phase[None, :, None])
        eqv = np.repeat(pattern[:, :, None, :], 7, axis=2)
        eqv /= np.linalg.norm(eqv, axis=1, keepdims=True)
        return positions.astype(np.float32), torch.from_numpy(eqv).float()


def oracle_pipeline(pair, config: BufferXConfig) -> BufferX:
    offset = pair.target.mean(axis=0)
    return BufferX(config, encoder=GroundTruthOracle(pair.T_target_source, offset), yaw=CorrelationYaw())


class IdentityOracle:
    """PatchEncoder standing in for Mini-SpinNet: positions as descriptors, one constant equivariant map."""

    def encode(self, batch):
        maps = torch.ones(len(batch.keypoints), 32, 7, 20) / np.sqrt(32.0)
        return batch.keypoints.astype(np.float32), maps


FAST_CONFIG = BufferXConfig().replace(keypoints={"num_keypoints": 16}, scales=("middle",))


def random_cells(batch: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand((batch, 3, 420, 10), generator=gen) * 2 - 1


def roll_cells_azimuth(cells: torch.Tensor, shift: int) -> torch.Tensor:
    """(B, 3, 420, 10) with 420 = [radial 3][polar 7][azimuth 20]: roll the azimuth index by +shift."""
    b = cells.shape[0]
    return cells.view(b, 3, 3, 7, 20, 10).roll(shift, dims=4).reshape(b, 3, 420, 10)
