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
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

import numpy as np

from .. import patches
from ..config import NetworkConfig
from ..errors import ConfigError, MissingDependencyError
from ..patches import NUM_AZIMUTH, NUM_POLAR

if TYPE_CHECKING:  # torch is imported where a torch network runs: the ONNX Runtime path never loads it
    import torch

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
    frames: (M, 3, 3) rotations A taking each local z to +Z, then about +Z by the patch's canonical yaw (patches.framed_patches; gravity mode: that yaw only).
    role: "source" or "target", for oracles that know the true pose. A ``FeatureCache`` shares a cloud's
    features between its roles, so an encoder used with one must not depend on it.
    """

    offsets: np.ndarray
    keypoints: np.ndarray
    frames: np.ndarray
    role: str

    @functools.cached_property
    def binned(self) -> "torch.Tensor":
        """(M, 3, 420, 10) float32 spherical grid, Mini-SpinNet's input (built on first use)."""
        return patches.spherical_binning(self.offsets)


class PatchEncoder(Protocol):
    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, Any]:
        """-> descriptors (M, D) float32 numpy, equivariant maps (M, 32, 7, 20): a torch tensor (the torch
        networks) or a float32 numpy array (the ONNX Runtime ones); a yaw estimator takes either."""


class YawEstimator(Protocol):
    def yaw_index(self, eqv_source: Any, eqv_target: Any) -> np.ndarray:
        """(L, 32, 7, 20) x 2 -> yaw index d (L,) in [0, 20); theta = nn.yaw.yaw_radians(d)."""


class NetworkEncoder:
    """Mini-SpinNet (its frozen inference copy, nn/inference.py), batched under ``torch.inference_mode``."""

    def __init__(self, spinnet: "torch.nn.Module", device: "torch.device", batch_size: int):
        self.spinnet, self.device, self.batch_size = spinnet, device, batch_size

    def encode(self, batch: PatchBatch) -> tuple[np.ndarray, "torch.Tensor"]:
        import torch

        from .spinnet import DESCRIPTOR_DIM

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

    def __init__(self, costnet: "torch.nn.Module", device: "torch.device", batch_size: int, expectation: str):
        self.costnet, self.device, self.batch_size, self.expectation = costnet, device, batch_size, expectation

    def yaw_index(self, eqv_source: "torch.Tensor", eqv_target: "torch.Tensor") -> np.ndarray:
        import torch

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

    def yaw_index(self, eqv_source: "torch.Tensor", eqv_target: "torch.Tensor") -> np.ndarray:
        import torch

        from .yaw import correlation_yaw_index

        with torch.inference_mode():
            return correlation_yaw_index(eqv_source, eqv_target).cpu().numpy().astype(np.float64)


@dataclass(frozen=True)
class Models:
    """The encoder and yaw estimator a pipeline runs; ``warnings`` say when the weights are untrained."""

    encoder: PatchEncoder
    yaw: YawEstimator
    warnings: tuple[str, ...] = ()
    runtime: str | None = None  # "torch" or "onnx" for networks built here; None for injected ones


def load_models(cfg: NetworkConfig, encoder: PatchEncoder | None = None, yaw: YawEstimator | None = None) -> Models:
    """The given encoder / yaw estimator, the missing ones built from the weights ``cfg`` names, on the
    runtime ``resolve_runtime(cfg)`` picks when neither is given (else torch).

    The weights are read only when a network is needed: no encoder, or no yaw estimator with
    ``cfg.yaw_method == "costnet"``; ``"correlation"`` needs none.
    """
    if encoder is None and yaw is None and resolve_runtime(cfg) == "onnx":
        return _onnx_models(cfg)
    built = encoder is None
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
    return Models(encoder, yaw if yaw is not None else CorrelationYaw(), warnings, "torch" if built else None)


RUNTIMES = ("auto", "torch", "onnx")
# oneDNN's ISA caps (ONEDNN_MAX_CPU_ISA) below bf16 convolutions: torch then runs float32
_NO_BF16_CAPS = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (AVX512-BF16 or AMX in /proc/cpuinfo, and no
    ``ONEDNN_MAX_CPU_ISA`` cap below them), read without importing torch. False where it cannot tell."""
    if os.environ.get("ONEDNN_MAX_CPU_ISA", "").upper() in _NO_BF16_CAPS:
        return False
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                if line.startswith("flags"):
                    flags = line.split(":", 1)[1].split()
                    return "avx512_bf16" in flags or "amx_bf16" in flags
    except OSError:
        pass
    return False


def _torch_may_use_cuda() -> bool:
    """Whether ``device="auto"`` may find CUDA: torch's own answer when torch is loaded, else whether the
    installed torch is a CUDA build (its version file, read without importing torch)."""
    import importlib.util
    import sys

    if "torch" in sys.modules:
        return bool(sys.modules["torch"].cuda.is_available())
    spec = importlib.util.find_spec("torch")
    if spec is None or not spec.submodule_search_locations:
        return False
    version = os.path.join(list(spec.submodule_search_locations)[0], "version.py")
    try:
        text = open(version, encoding="utf-8").read()
    except OSError:
        return True  # cannot tell: let torch decide
    return not any(line.replace(" ", "").startswith(("cuda:Optional[str]=None", "cuda=None"))
                   for line in text.splitlines())


def resolve_runtime(cfg: NetworkConfig) -> str:
    """``network.runtime`` -> "torch" or "onnx" (see the field's comment in config.py).

    "onnx" asked for where it cannot run (no onnxruntime, a GPU device, bfloat16, other weights) is an
    error naming what to change; "auto" then picks torch."""
    from . import onnx_runtime

    if cfg.runtime not in RUNTIMES:
        raise ConfigError(f"network.runtime must be one of {RUNTIMES}, got {cfg.runtime!r}")
    if cfg.runtime == "torch":
        return "torch"
    blockers = []
    if cfg.weights is not None or cfg.compact_weights is not None:
        blockers.append("it runs the shipped weights only (network.weights / compact_weights are set; "
                        "scripts/export_onnx.py exports other weights)")
    if cfg.device not in ("auto", "cpu"):
        blockers.append(f"it runs on the CPU (network.device is {cfg.device!r})")
    if cfg.precision == "bfloat16":
        blockers.append("it runs float32 (network.precision is 'bfloat16')")
    if cfg.runtime == "onnx":
        if blockers:
            raise ConfigError("network.runtime = 'onnx' cannot run here: " + "; ".join(blockers))
        if not onnx_runtime.available():
            raise MissingDependencyError("network.runtime = 'onnx' needs onnxruntime: pip install onnxruntime")
        return "onnx"
    if blockers or not onnx_runtime.available():
        return "torch"
    if cfg.precision == "auto" and cpu_has_native_bf16():
        return "torch"  # its bfloat16 kernels are faster there
    if cfg.device == "auto" and _torch_may_use_cuda():
        return "torch"
    return "onnx"


def _onnx_models(cfg: NetworkConfig) -> Models:
    """The shipped networks on ONNX Runtime (nn/onnx_runtime.py): the encoder of ``cfg.architecture`` and the
    yaw of ``cfg.yaw_method``; equivariant maps as numpy, and no torch import."""
    from . import onnx_runtime

    name = "compact" if cfg.architecture == "compact" else "spinnet"
    encoder = onnx_runtime.OnnxEncoder(onnx_runtime.SHIPPED_ONNX[name], cfg.batch_size, cfg.num_threads)
    if cfg.yaw_method == "costnet":
        yaw: YawEstimator = onnx_runtime.OnnxCostNetYaw(onnx_runtime.SHIPPED_ONNX["costnet"], cfg.batch_size,
                                                        cfg.yaw_expectation, cfg.num_threads)
    else:
        yaw = onnx_runtime.NumpyCorrelationYaw()
    warnings = () if encoder.trained else (
        f"the ONNX model {encoder.path} carries no trained weights; registration will not be meaningful",)
    return Models(encoder, yaw, warnings, "onnx")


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
    import torch

    from .spinnet import POINT_FEATURES

    features = torch.rand(16, patches.NUM_CELLS, POINT_FEATURES)
    spinnet = encoder.spinnet

    def probe() -> None:
        with torch.inference_mode():
            spinnet.from_point_features(features)

    return probe
