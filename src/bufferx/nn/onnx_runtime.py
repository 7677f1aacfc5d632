"""The networks on ONNX Runtime (CPU), without torch: ``network.runtime`` "onnx" (and "auto" where it is faster).

On the CPU torch only runs the three frozen networks, and a command pays for ``import torch`` and the
.pt weights before any work. This module runs the same functions from ONNX files (written by
``scripts/export_onnx.py`` from the shipped .pt weights, float32, dynamic batch):

- ``OnnxEncoder``: a ``PatchEncoder`` (nn/encoders.py) for ``spinnet.onnx`` or ``compact.onnx``:
  ``patches.spherical_point_features_array`` (the numba binning fused with the point layer, whose
  folded weight and bias the model carries in its metadata) -> the model's
  ``from_point_features`` -> descriptors (M, 32) float32 and equivariant maps (M, 32, 7, 20)
  float32, **both numpy** (``NetworkEncoder`` returns the maps as a torch tensor);
- ``OnnxCostNetYaw``: a ``YawEstimator`` for ``costnet.onnx`` (expected index linear or circular,
  as ``CostNetYaw``); ``NumpyCorrelationYaw``: ``CorrelationYaw`` in numpy. Both take numpy arrays
  or CPU torch tensors, so either encoder's maps fit either.

This module imports no torch: ``onnxruntime`` and ``bufferx.patches`` are imported on first use, and
torch tensors given to the yaw estimators are duck-typed. ``nn.encoders.load_models`` builds these when
``nn.encoders.resolve_runtime`` picks "onnx".

Agreement with the torch float32 path (tests/test_onnx_runtime.py): descriptors and maps to ~1e-6.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .encoders import PatchBatch

__all__ = [
    "NumpyCorrelationYaw",
    "OnnxCostNetYaw",
    "OnnxEncoder",
    "SHIPPED_ONNX",
    "available",
    "expected_yaw_index",
    "make_session",
]

# the shapes of the networks' maps (bufferx.patches holds them; repeated so that importing this costs nothing)
DESCRIPTOR_DIM, NUM_POLAR, NUM_AZIMUTH = 32, 7, 20
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
SHIPPED_ONNX = {name: WEIGHTS_DIR / f"{name}.onnx" for name in ("spinnet", "compact", "costnet")}
FORMAT_NAME = "bufferx-onnx"
YAW_EXPECTATIONS = ("linear", "circular")


def available() -> bool:
    """True when onnxruntime can be imported."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def make_session(path: str | Path, threads: int | None = None) -> Any:
    """An ``onnxruntime.InferenceSession`` on the CPU for ``path``; ``threads``: intra-op threads (None: ORT's
    default, one per physical core), inter-op 1 (the graphs are chains). Raises ``MissingDependencyError``
    without onnxruntime, ``WeightsError`` for a missing file."""
    from ..errors import MissingDependencyError, WeightsError

    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise MissingDependencyError("the ONNX Runtime networks need onnxruntime: pip install onnxruntime") from exc
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"ONNX model '{path}' does not exist (scripts/export_onnx.py writes it)")
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.inter_op_num_threads = 1
    if threads:
        options.intra_op_num_threads = int(threads)
    options.log_severity_level = 3  # errors only
    # no busy-waiting between runs: on shared cores spinning threads stall the others (threads.py)
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def _metadata(session: Any) -> dict[str, str]:
    return dict(session.get_modelmeta().custom_metadata_map)


def _as_numpy(x: Any) -> np.ndarray:
    """numpy or CPU torch (duck-typed, no torch import) -> contiguous float32 numpy."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().float().numpy()
    return np.ascontiguousarray(x, dtype=np.float32)


class OnnxEncoder:
    """``PatchEncoder`` on ONNX Runtime: ``encode(batch)`` -> (descriptors (M, 32) float32 numpy,
    equivariant maps (M, 32, 7, 20) float32 numpy).

    path: ``spinnet.onnx`` or ``compact.onnx`` (None: the shipped Mini-SpinNet). batch_size: patches per
    ``session.run`` (as ``NetworkConfig.batch_size``). threads: how many batches run side by side, each on one
    thread (None: ``threads.worker_count()`` at each call, which a registration sets).

    Why batches side by side on single-threaded runs rather than one run on all threads: ORT splits each
    operator of these small graphs across its threads and waits at every one, and going back and forth between
    numba's threads and ORT's costs too; the encoders took 0.74-1.0 of the time so (docs/ALGORITHM.md section
    4.4), and a batch's output no longer depends on the thread count. The session is thread-safe: one serves
    every run.
    """

    def __init__(self, path: str | Path | None = None, batch_size: int = 128, threads: int | None = None,
                 session: Any = None):
        from ..errors import WeightsError

        self.path = Path(path) if path is not None else SHIPPED_ONNX["spinnet"]
        self.batch_size = int(batch_size)
        self.threads = None if threads is None else max(1, int(threads))
        self.session = session if session is not None else make_session(self.path, 1)
        meta = _metadata(self.session)
        if meta.get("format") != FORMAT_NAME or "point_weight" not in meta:
            raise WeightsError(f"ONNX model '{self.path}' is not a bufferx encoder export (scripts/export_onnx.py)")
        self.network = meta.get("network", "?")
        self.point_weight = np.asarray(json.loads(meta["point_weight"]), dtype=np.float32)  # (F, 3)
        self.point_bias = np.asarray(json.loads(meta["point_bias"]), dtype=np.float32)  # (F,)
        self.trained = bool(meta.get("weights_sha256"))

    def point_layer(self) -> tuple[np.ndarray, np.ndarray]:
        """The folded point layer: weight (F, 3), bias (F,) float32 (for patches.spherical_point_features_array)."""
        return self.point_weight, self.point_bias

    def from_point_features(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 420, F) point-layer output -> (descriptor (B, 32), map (B, 32, 7, 20)), one ``session.run``."""
        desc, eqv = self.session.run(None, {"features": np.ascontiguousarray(features, dtype=np.float32)})
        return desc, eqv

    def encode(self, batch: "PatchBatch") -> tuple[np.ndarray, np.ndarray]:
        from ..patches import spherical_point_features_array
        from ..threads import side_by_side, worker_count

        workers = self.threads if self.threads is not None else worker_count()
        starts = list(range(0, len(batch.offsets), self.batch_size))
        outputs: list[tuple[np.ndarray, np.ndarray]] = []
        # a few batches per worker at a time: the binned features of all patches at once could be large
        window = max(1, 4 * workers)
        for first in range(0, len(starts), window):
            # the binning on this thread (numba's own threads; its kernels are not launched concurrently)
            features = [spherical_point_features_array(batch.offsets[s : s + self.batch_size], self.point_weight,
                                                       self.point_bias) for s in starts[first : first + window]]
            outputs += side_by_side(self.from_point_features, features, workers)
        if not outputs:
            return (np.zeros((0, DESCRIPTOR_DIM), np.float32),
                    np.zeros((0, DESCRIPTOR_DIM, NUM_POLAR, NUM_AZIMUTH), np.float32))
        return np.concatenate([d for d, _ in outputs]), np.concatenate([m for _, m in outputs])


def wrap_bins(index: np.ndarray, bins: int = NUM_AZIMUTH) -> np.ndarray:
    """``nn.yaw.wrap_bins`` in numpy: fractional bin indices into [0, bins)."""
    index = np.remainder(index, bins)
    return np.where(index >= bins, index - bins, index)


def expected_yaw_index(scores: np.ndarray, mode: str = "circular") -> np.ndarray:
    """``nn.yaw.expected_yaw_index`` in numpy: (B, 20) scores -> (B,) expected bin index in [0, 20)."""
    from ..errors import ConfigError

    if mode not in YAW_EXPECTATIONS:
        raise ConfigError(f"yaw expectation mode must be one of {YAW_EXPECTATIONS}, got {mode!r}")
    scores = np.asarray(scores)
    bins = scores.shape[-1]
    shifted = scores - scores.max(axis=-1, keepdims=True)
    prob = np.exp(shifted)
    prob /= prob.sum(axis=-1, keepdims=True)
    w = np.arange(bins, dtype=prob.dtype)
    if mode == "linear":
        return (prob * w).sum(axis=-1)
    angle = 2 * math.pi * w / bins
    mean_angle = np.arctan2((prob * np.sin(angle)).sum(-1), (prob * np.cos(angle)).sum(-1))
    return wrap_bins(mean_angle * bins / (2 * math.pi), bins)


class OnnxCostNetYaw:
    """``YawEstimator`` on ONNX Runtime: CostNet scores -> expected index (as ``CostNetYaw``), float64 (L,).

    path: ``costnet.onnx`` (None: the shipped one); the maps may be numpy or CPU torch.
    """

    def __init__(self, path: str | Path | None = None, batch_size: int = 128, expectation: str = "circular",
                 threads: int | None = None, session: Any = None):
        self.path = Path(path) if path is not None else SHIPPED_ONNX["costnet"]
        self.batch_size, self.expectation = int(batch_size), expectation
        self.session = session if session is not None else make_session(self.path, threads)

    def scores(self, eqv_source: Any, eqv_target: Any) -> np.ndarray:
        """(L, 32, 7, 20) x 2 -> (L, 20) float32 yaw-bin scores."""
        src, tgt = _as_numpy(eqv_source), _as_numpy(eqv_target)
        out = [self.session.run(None, {"source": src[s : s + self.batch_size], "target": tgt[s : s + self.batch_size]})[0]
               for s in range(0, len(src), self.batch_size)]
        return np.concatenate(out) if out else np.zeros((0, NUM_AZIMUTH), np.float32)

    def yaw_index(self, eqv_source: Any, eqv_target: Any) -> np.ndarray:
        scores = self.scores(eqv_source, eqv_target)
        return expected_yaw_index(scores, self.expectation).astype(np.float64) if len(scores) else np.zeros(0)


def correlation_scores(src_eqv: np.ndarray, tgt_eqv: np.ndarray) -> np.ndarray:
    """``nn.yaw.correlation_scores`` in numpy: (B, C, H, W) x 2 -> (B, W) circular cross-correlation."""
    bins = src_eqv.shape[-1]
    b = src_eqv.shape[0]
    # gram[b, m, j] = <src[..., m], tgt[..., j]> over channels and rows, as one batched matmul
    gram = np.matmul(src_eqv.reshape(b, -1, bins).transpose(0, 2, 1), tgt_eqv.reshape(b, -1, bins))
    n = np.arange(bins)[:, None]
    j = np.arange(bins)[None, :]
    return gram[:, (j - n) % bins, np.broadcast_to(j, (bins, bins))].sum(axis=-1)


def refine_circular_peak(scores: np.ndarray) -> np.ndarray:
    """``nn.yaw.refine_circular_peak`` in numpy: (B, W) -> (B,) parabola-refined argmax in [0, W)."""
    bins = scores.shape[-1]
    peak = scores.argmax(axis=-1)
    rows = np.arange(len(scores))
    centre = scores[rows, peak]
    left = scores[rows, (peak - 1) % bins]
    right = scores[rows, (peak + 1) % bins]
    curvature = left - 2 * centre + right
    concave = curvature < 0
    offset = np.where(concave, 0.5 * (left - right) / np.where(concave, curvature, 1.0), 0.0)
    return wrap_bins(peak.astype(scores.dtype) + np.clip(offset, -0.5, 0.5), bins)


class NumpyCorrelationYaw:
    """``CorrelationYaw`` (argmax of the circular cross-correlation, sub-bin refined) in numpy."""

    def yaw_index(self, eqv_source: Any, eqv_target: Any) -> np.ndarray:
        src, tgt = _as_numpy(eqv_source), _as_numpy(eqv_target)
        if len(src) == 0:
            return np.zeros(0)
        return refine_circular_peak(correlation_scores(src, tgt)).astype(np.float64)
