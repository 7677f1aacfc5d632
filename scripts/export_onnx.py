"""Export the inference networks of the shipped weights to ONNX (float32, dynamic batch axis).

    python scripts/export_onnx.py                      # -> src/bufferx/weights/{spinnet,compact,costnet}.onnx
    python scripts/export_onnx.py --out /tmp/onnx      # another folder
    python scripts/export_onnx.py --weights W.pt --compact-weights C.pt

What is exported (the functions ``register`` runs on the CPU, nn/inference.py and nn/compact.py):

- ``spinnet.onnx``: ``InferenceSpinNet.from_point_features``, input ``features`` (B, 420, 16) -> outputs
  ``descriptor`` (B, 32), ``equivariant`` (B, 32, 7, 20);
- ``compact.onnx``: ``InferenceCompactSpinNet.from_point_features``, same input and outputs;
- ``costnet.onnx``: ``InferenceCostNet``, inputs ``source``, ``target`` (B, 32, 7, 20) -> ``scores`` (B, 20).

The point layer that ``patches.spherical_point_features`` fuses with the binning (folded weight (16, 3),
bias (16,)) is not a graph node: the two encoder models carry it in their metadata (``point_weight``,
``point_bias``, JSON lists of float32 values), so ``bufferx.nn.onnx_runtime`` needs no torch to read it.
Each model's metadata also names the weights file it came from and its SHA-256.

Needs torch, onnx and onnxscript (the exporter); running the files needs onnxruntime only.
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from bufferx.nn.compact import InferenceCompactSpinNet
from bufferx.nn.inference import InferenceCostNet, InferenceSpinNet
from bufferx.nn.weights import SHIPPED_COMPACT_WEIGHTS, SHIPPED_WEIGHTS, load_compact, load_networks
from bufferx.patches import DESCRIPTOR_DIM, NUM_AZIMUTH, NUM_CELLS, NUM_POLAR

ROOT = Path(__file__).resolve().parents[1]
OPSET = 18
FORMAT_NAME = "bufferx-onnx"
FORMAT_VERSION = 1


class _FromPointFeatures(nn.Module):
    """``net.from_point_features`` as a module's forward (what the exporter traces)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net.from_point_features(features)


class _CostNetGraph(nn.Module):
    """``InferenceCostNet`` as the exporter should trace it: its first layer as it is (``FirstCostLayer``: no
    cost volume), the later ones as plain (not channels-last) convolutions."""

    def __init__(self, net: InferenceCostNet):
        super().__init__()
        self.net = net

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        x = self.net.first(source, target)  # (B, 32, 18, 3, 18)
        x = torch.relu(x) if self.net.first_relu else x
        for k in range(1, len(self.net.conv.relu)):
            weight, bias, relu = self.net.conv.layer(k)
            if x.ndim == 5 and x.shape[3] == 1:  # one row left: the (3, 1, 3) kernels are 2D convolutions over
                x = x.squeeze(3)                 # (shift, azimuth), which ORT runs in its faster NCHWc kernels
            if x.ndim == 4:
                x = F.conv2d(x, weight.contiguous().squeeze(3), bias)
            else:
                x = F.conv3d(x, weight.contiguous(), bias)
            if relu:
                x = torch.relu(x)
        return x.flatten(1)


def _contiguous_weights(module: nn.Module) -> nn.Module:
    """Channels-last buffers -> plain contiguous ones (same values; the graph stores them as plain arrays)."""
    for sub in module.modules():
        for name, buf in list(sub.named_buffers(recurse=False)):
            sub._buffers[name] = buf.contiguous()
    return module


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _export(module: nn.Module, args: tuple[torch.Tensor, ...], inputs: list[str], outputs: list[str], path: Path,
            metadata: dict[str, str]) -> None:
    import onnx

    batch = torch.export.Dim("batch", min=1)
    dynamic = {name: {0: batch} for name in inputs}
    program = torch.onnx.export(module.eval(), args, dynamo=True, input_names=inputs, output_names=outputs,
                                dynamic_shapes=dynamic, opset_version=OPSET, optimize=True, external_data=False)
    model = program.model_proto
    for key, value in {"format": FORMAT_NAME, "version": str(FORMAT_VERSION), **metadata}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".onnx.tmp")
    tmp.write_bytes(model.SerializeToString())
    tmp.replace(path)


def _point_metadata(net: nn.Module) -> dict[str, str]:
    weight, bias = net.point_layer()
    return {"point_weight": json.dumps(weight.double().tolist()), "point_bias": json.dumps(bias.double().tolist())}


def export_all(out: Path, weights: Path | None = None, compact_weights: Path | None = None) -> dict[str, Path]:
    """Write spinnet.onnx, compact.onnx and costnet.onnx under ``out``; -> {name: path}."""
    torch.manual_seed(0)
    networks = load_networks(weights, device="cpu")
    compact = load_compact(compact_weights, device="cpu")
    spin_src = Path(networks.source) if networks.trained else None
    comp_src = Path(compact.source) if compact.trained else None

    def origin(src: Path | None, what: str) -> dict[str, str]:
        if src is None:
            return {"weights": f"random initialisation ({what} untrained)", "weights_sha256": ""}
        return {"weights": src.name, "weights_sha256": _sha256(src)}

    features = torch.rand(4, NUM_CELLS, 16)
    maps = F.normalize(torch.randn(4, DESCRIPTOR_DIM, NUM_POLAR, NUM_AZIMUTH), dim=1)
    spinnet = _contiguous_weights(InferenceSpinNet(networks.spinnet, torch.float32, torch.device("cpu")))
    compact_net = _contiguous_weights(InferenceCompactSpinNet(compact.net, torch.float32, torch.device("cpu")))
    costnet = _contiguous_weights(InferenceCostNet(networks.costnet, torch.float32, torch.device("cpu")))
    paths = {name: out / f"{name}.onnx" for name in ("spinnet", "compact", "costnet")}
    _export(_FromPointFeatures(spinnet), (features,), ["features"], ["descriptor", "equivariant"], paths["spinnet"],
            {"network": "spinnet", **origin(spin_src, "Mini-SpinNet"), **_point_metadata(spinnet)})
    _export(_FromPointFeatures(compact_net), (features,), ["features"], ["descriptor", "equivariant"],
            paths["compact"], {"network": "compact", **origin(comp_src, "CompactSpinNet"), **_point_metadata(compact_net)})
    _export(_CostNetGraph(costnet), (maps, maps.roll(3, dims=-1)), ["source", "target"], ["scores"],
            paths["costnet"], {"network": "costnet", **origin(spin_src, "CostNet")})
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "src" / "bufferx" / "weights", help="folder of the .onnx files")
    parser.add_argument("--weights", type=Path, default=None, help=f"Mini-SpinNet + CostNet weights (default {SHIPPED_WEIGHTS.name})")
    parser.add_argument("--compact-weights", type=Path, default=None,
                        help=f"CompactSpinNet weights (default {SHIPPED_COMPACT_WEIGHTS.name})")
    args = parser.parse_args()
    for name, path in export_all(args.out, args.weights, args.compact_weights).items():
        print(f"{name}: {path} ({path.stat().st_size:,} bytes)")


if __name__ == "__main__":
    main()
