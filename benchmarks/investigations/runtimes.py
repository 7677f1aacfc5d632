"""ONNX Runtime against the torch path for Mini-SpinNet and CompactSpinNet.

    pip install onnxruntime onnx onnxscript
    python benchmarks/investigations/runtimes.py [--repeats 7] [--threads 1] [--compact-weights PATH]

Both networks' frozen inference copies (nn/inference.py, nn/compact.py: BatchNorm folded, float32)
are exported from ``from_point_features`` ((B, 420, 16) point-layer features -> descriptor (B, 32),
map (B, 32, 7, 20)) with a dynamic batch axis, and run by ONNX Runtime's CPU provider with the same
thread count as torch. Same 1,500 patches (random unit-ball patches through the fused binning kernel),
batches of 128 as ``network.batch_size``; prints the largest absolute difference of the outputs and
the median seconds per 1,500 patches over ``--repeats`` (torch and ORT alternating). Also checks that
the ORT map still rolls with an azimuth roll of the features.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bufferx import patches
from bufferx.nn.compact import InferenceCompactSpinNet
from bufferx.nn.inference import InferenceSpinNet
from bufferx.nn.weights import load_compact, load_networks

PATCHES = 1500


class _FromFeatures(torch.nn.Module):
    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, features: torch.Tensor):
        return self.net.from_point_features(features)


def export(net: torch.nn.Module, path: Path, example: torch.Tensor) -> None:
    kwargs = dict(input_names=["features"], output_names=["descriptor", "map"],
                  dynamic_axes={"features": {0: "batch"}, "descriptor": {0: "batch"}, "map": {0: "batch"}},
                  opset_version=17)
    try:
        torch.onnx.export(_FromFeatures(net), (example,), str(path), dynamo=False, **kwargs)
    except Exception as exc:  # the TorchScript exporter may be gone in newer torch
        print(f"(TorchScript export failed: {type(exc).__name__}; using the dynamo exporter)")
        torch.onnx.export(_FromFeatures(net), (example,), str(path), dynamo=True,
                          dynamic_shapes={"features": {0: torch.export.Dim("batch")}}, input_names=["features"],
                          output_names=["descriptor", "map"])


def run_torch(net, features: torch.Tensor, batch: int):
    outs = []
    with torch.inference_mode():
        for start in range(0, len(features), batch):
            outs.append(net.from_point_features(features[start : start + batch]))
    return torch.cat([o[0] for o in outs]).numpy(), torch.cat([o[1] for o in outs]).numpy()


def run_ort(session, features: np.ndarray, batch: int):
    outs = [session.run(None, {"features": features[start : start + batch]}) for start in range(0, len(features), batch)]
    return np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--compact-weights", default=None)
    args = parser.parse_args()
    import onnxruntime as ort

    from bufferx.bench.machine import cpu_description

    torch.set_num_threads(args.threads)
    print(cpu_description(), f"; onnxruntime {ort.__version__}")
    full = InferenceSpinNet(load_networks(None, device="cpu").spinnet)
    compact = InferenceCompactSpinNet(load_compact(args.compact_weights, device="cpu").net)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(PATCHES, 512, 3))
    d *= (rng.uniform(0, 1, (PATCHES, 512, 1)) ** (1 / 3)) / np.linalg.norm(d, axis=2, keepdims=True)
    d[:, -1] = 0.0
    w, b = full.point_layer()
    features = patches.spherical_point_features(d, w.numpy(), b.numpy())  # (1500, 420, 16)
    options = ort.SessionOptions()
    options.intra_op_num_threads = args.threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    print(f"\n{PATCHES} patches, batches of {args.batch}, float32, {args.threads} thread(s), median of {args.repeats}:")
    print("| network | runtime | s per 1,500 patches | max abs diff descriptor | max abs diff map | ORT map rolls (max err) |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, net in (("Mini-SpinNet", full), ("CompactSpinNet", compact)):
            path = Path(tmp) / f"{name}.onnx"
            export(net, path, features[:4])
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            feats_np = features.numpy()
            ref_d, ref_m = run_torch(net, features, args.batch)
            ort_d, ort_m = run_ort(session, feats_np, args.batch)
            rolled = features.view(PATCHES, 3, 7, 20, 16).roll(3, dims=3).reshape(PATCHES, 420, 16).numpy()
            roll_err = float(np.abs(run_ort(session, rolled[:128], args.batch)[1] - np.roll(ort_m[:128], 3, axis=-1)).max())
            run_torch(net, features, args.batch), run_ort(session, feats_np, args.batch)  # warm-up (primitive creation)
            times = {"torch": [], "onnxruntime": []}
            for _ in range(args.repeats):
                t = time.perf_counter(); run_torch(net, features, args.batch); times["torch"].append(time.perf_counter() - t)
                t = time.perf_counter(); run_ort(session, feats_np, args.batch); times["onnxruntime"].append(time.perf_counter() - t)
            print(f"| {name} | torch | {statistics.median(times['torch']):.3f} | - | - | - |")
            print(f"| {name} | onnxruntime | {statistics.median(times['onnxruntime']):.3f} | "
                  f"{np.abs(ort_d - ref_d).max():.1e} | {np.abs(ort_m - ref_m).max():.1e} | {roll_err:.1e} |", flush=True)


if __name__ == "__main__":
    main()
