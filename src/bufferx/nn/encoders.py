"""Network adapters: what turns a cloud's keypoint patches into descriptors, and matched maps into yaws.

``PatchEncoder`` and ``YawEstimator`` are the two seams of the pipeline (``BufferX(encoder=, yaw=)``):
tests inject ground-truth oracles, research code other descriptors. By default ``load_models``
builds them from the shipped weights: ``NetworkEncoder`` (Mini-SpinNet's frozen inference copy,
nn/inference.py) and ``CostNetYaw`` (CostNet) or ``CorrelationYaw`` (no network).

Shapes: M patches of P points, L matches; the equivariant maps are
(DESCRIPTOR_DIM = 32 channels, NUM_POLAR = 7 elevation rows, NUM_AZIMUTH = 20 azimuth bins).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np
import torch

from .. import patches
from ..config import NetworkConfig
from ..patches import NUM_AZIMUTH, NUM_POLAR
from .spinnet import DESCRIPTOR_DIM, POINT_FEATURES

__all__ = [
    "CorrelationYaw",
    "CostNetYaw",
    "Models",
    "NetworkEncoder",
    "PatchBatch",
    "PatchEncoder",
    "YawEstimator",
    "load_models",
    "thread_probe",
]


@dataclass(frozen=True)
class PatchBatch:
    """Everything known about one cloud's keypoint patches at one scale.

    offsets: (M, P, 3) unit-ball patches in their local frames (patches.framed_patches).
    keypoints: (M, 3) keypoints in the working frame.
    frames: (M, 3, 3) rotations A taking each local z to +Z (identity in gravity mode).
    role: "source" or "target", for oracles that know the true pose. A ``FeatureCache`` shares a cloud's
    features between its roles, so an encoder used with one must not depend on it.
    """

    offsets: np.ndarray
    keypoints: np.ndarray
    frames: np.ndarray
    role: str

    @functools.cached_property
    def binned(self) -> torch.Tensor:
        """(M, 3, 420, 10) float32 spherical grid, Mini-SpinNet's input (built on first use)."""
        return patches.spherical_binning(self.offsets)


class PatchEncoder(Protocol):
    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, torch.Tensor]:
        """-> descriptors (M, D) float32 numpy, equivariant maps (M, 32, 7, 20) torch."""


class YawEstimator(Protocol):
    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        """(L, 32, 7, 20) x 2 -> yaw index d (L,) in [0, 20); theta = nn.yaw.yaw_radians(d)."""


class NetworkEncoder:
    """Mini-SpinNet (its frozen inference copy, nn/inference.py), batched under ``torch.inference_mode``."""

    def __init__(self, spinnet: torch.nn.Module, device: torch.device, batch_size: int):
        self.spinnet, self.device, self.batch_size = spinnet, device, batch_size

    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, torch.Tensor]:
        descriptors, maps = [], []
        weight, bias = self.spinnet.point_layer()
        with torch.inference_mode():
            for start in range(0, len(batch.offsets), self.batch_size):
                # binning fused with the point layer: the dense grid is never built
                features = patches.spherical_point_features(batch.offsets[start : start + self.batch_size], weight, bias)
                desc, eqv = self.spinnet.from_point_features(features.to(self.device))
                descriptors.append(desc.float().cpu())
                maps.append(eqv.float().cpu())
        if not descriptors:
            return (np.zeros((0, DESCRIPTOR_DIM), np.float32),
                    torch.zeros((0, DESCRIPTOR_DIM, NUM_POLAR, NUM_AZIMUTH)))
        return torch.cat(descriptors).numpy(), torch.cat(maps)


class CostNetYaw:
    """The learned yaw head: CostNet scores -> expected index (linear or circular)."""

    def __init__(self, costnet: torch.nn.Module, device: torch.device, batch_size: int, expectation: str):
        self.costnet, self.device, self.batch_size, self.expectation = costnet, device, batch_size, expectation

    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        from .yaw import expected_yaw_index

        out = []
        with torch.inference_mode():
            for start in range(0, len(eqv_source), self.batch_size):
                s = eqv_source[start : start + self.batch_size].to(self.device)
                t = eqv_target[start : start + self.batch_size].to(self.device)
                scores = self.costnet(s, t)
                out.append(expected_yaw_index(scores.float(), self.expectation).cpu())
        return torch.cat(out).numpy().astype(np.float64) if out else np.zeros(0)


class CorrelationYaw:
    """[ours] argmax of the circular cross-correlation of the two maps, sub-bin refined."""

    def yaw_index(self, eqv_source: torch.Tensor, eqv_target: torch.Tensor) -> np.ndarray:
        from .yaw import correlation_yaw_index

        with torch.inference_mode():
            return correlation_yaw_index(eqv_source, eqv_target).cpu().numpy().astype(np.float64)


@dataclass(frozen=True)
class Models:
    """The encoder and yaw estimator a pipeline runs; ``warnings`` say when the weights are untrained."""

    encoder: PatchEncoder
    yaw: YawEstimator
    warnings: tuple[str, ...] = ()


def load_models(cfg: NetworkConfig, encoder: PatchEncoder | None = None, yaw: YawEstimator | None = None) -> Models:
    """The given encoder / yaw estimator, the missing ones built from the weights ``cfg`` names.

    The weights are read only when a network is needed: no encoder, or no yaw estimator with
    ``cfg.yaw_method == "costnet"``; ``"correlation"`` needs none.
    """
    warnings: tuple[str, ...] = ()
    if encoder is None and cfg.architecture == "compact":
        encoder, warnings = _compact_encoder(cfg)
    if encoder is None or (yaw is None and cfg.yaw_method == "costnet"):
        from .inference import InferenceCostNet, InferenceSpinNet, resolve_precision
        from .weights import load_networks

        networks = load_networks(cfg.weights, device=cfg.device)
        precision = resolve_precision(cfg.precision, networks.device)
        if not networks.trained:
            warnings += (
                f"no trained weights found ({networks.source}); the networks are randomly initialised "
                "and registration will not be meaningful — pass weights=PATH",
            )
        if encoder is None:
            encoder = NetworkEncoder(InferenceSpinNet(networks.spinnet, precision, networks.device),
                                     networks.device, cfg.batch_size)
        if yaw is None and cfg.yaw_method == "costnet":
            yaw = CostNetYaw(InferenceCostNet(networks.costnet, precision, networks.device),
                             networks.device, cfg.batch_size, cfg.yaw_expectation)
    return Models(encoder, yaw if yaw is not None else CorrelationYaw(), warnings)


def _compact_encoder(cfg: NetworkConfig) -> tuple[NetworkEncoder, tuple[str, ...]]:
    """``network.architecture == "compact"``: CompactSpinNet's frozen copy from ``cfg.compact_weights``
    (None: the shipped weights/compact.pt). A CostNet yaw head, if asked for, still comes from
    ``cfg.weights`` (it was trained on Mini-SpinNet's maps, which the compact network imitates)."""
    from .compact import InferenceCompactSpinNet
    from .inference import resolve_precision
    from .weights import load_compact

    compact = load_compact(cfg.compact_weights, device=cfg.device)
    precision = resolve_precision(cfg.precision, compact.device)
    warnings: tuple[str, ...] = ()
    if not compact.trained:
        warnings = (f"no trained compact weights found ({compact.source}); the compact network is randomly "
                    "initialised and registration will not be meaningful — pass network.compact_weights=PATH",)
    encoder = NetworkEncoder(InferenceCompactSpinNet(compact.net, precision, compact.device), compact.device, cfg.batch_size)
    return encoder, warnings


def thread_probe(encoder: PatchEncoder) -> Callable[[], None] | None:
    """A short Mini-SpinNet run for ``threads.ThreadPolicy`` to time (16 patches), or None when the
    encoder is not the network on the CPU (nothing to choose a thread count for)."""
    if not (isinstance(encoder, NetworkEncoder) and encoder.device.type == "cpu"):
        return None
    features = torch.rand(16, patches.NUM_CELLS, POINT_FEATURES)
    spinnet = encoder.spinnet

    def probe() -> None:
        with torch.inference_mode():
            spinnet.from_point_features(features)

    return probe
