"""A/B timings of the speed steps (compiled kernels, inference copies, bf16) on real patches: each new stage against the one it replaced.

    python benchmarks/investigations/stage_ab.py [--case rgbd_3dm_redkitchen_4_to_0] [--repeats 5] [--old-patches FILE]

Alternates old and new in one process (medians of repeats; ratios are what to compare on a noisy
machine). ``--old-patches``: a copy of the previous patches.py (``git show <rev>:src/bufferx/patches.py``)
for the gather / binning rows; without it those rows are skipped.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import numpy as np
import torch

import bufferx  # noqa: F401  (sets the OpenMP wait policy before torch's runtime starts)
from bufferx import bootstrap, patches, sampling
from bufferx.datasets import get_dataset, load_cloud
from bufferx.config import BootstrapConfig
from bufferx.nn.inference import InferenceSpinNet
from bufferx.nn.weights import load_networks


def ab(name: str, variants: dict, repeats: int) -> None:
    seconds = {k: [] for k in variants}
    for _ in range(repeats):
        for key, fn in variants.items():
            start = time.perf_counter()
            fn()
            seconds[key].append(time.perf_counter() - start)
    medians = {k: statistics.median(v) for k, v in seconds.items()}
    first = list(medians)[0]
    cells = " | ".join(f"{k}: {v:.3f} s" for k, v in medians.items())
    print(f"| {name} | {cells} | {medians[first] / medians[list(medians)[-1]]:.1f}x |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--csv", default=str(Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "pairs.csv"))
    parser.add_argument("--case", default="rgbd_3dm_redkitchen_4_to_0")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--keypoints", type=int, default=1500)
    parser.add_argument("--old-patches", default=None)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dataset = get_dataset("pairs", root=args.csv)
    pair = next(dataset[i] for i in range(len(dataset)) if dataset[i].case_id == args.case)
    target = load_cloud(pair.target)
    target = target - target.mean(axis=0)
    boot = bootstrap.run_bootstrap(target, target, BootstrapConfig(), np.random.default_rng(0))
    down, radius = boot.target_down, boot.radii["middle"]
    keypoints = down[sampling.farthest_point_sampling(down, args.keypoints, np.random.default_rng(0))]
    print(f"{args.case}: {len(down)} downsampled points, {len(keypoints)} keypoints, middle radius {radius:.3f}, "
          f"{torch.get_num_threads()} threads\n")
    print("| step | before | after | speed-up |\n|---|---|---|---|")
    offsets = patches.gather_patches(down, keypoints, radius, 512, np.random.default_rng(0))
    if args.old_patches:
        spec = importlib.util.spec_from_file_location("bufferx._old_patches", args.old_patches)
        old = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(old)
        ab("patch gather (KD-tree ball lists -> compiled hash-grid reservoir)", {
            "scipy": lambda: old.gather_patches(down, keypoints, radius, 512, np.random.default_rng(0)),
            "numba": lambda: patches.gather_patches(down, keypoints, radius, 512, np.random.default_rng(0)),
        }, args.repeats)
        ab("spherical binning (vectorised torch -> compiled loop)", {
            "torch": lambda: old.spherical_binning(offsets), "numba": lambda: patches.spherical_binning(offsets),
        }, args.repeats)
    networks = load_networks(None, "cpu")
    plain, fast32 = networks.spinnet, InferenceSpinNet(networks.spinnet, torch.float32)
    fast16 = InferenceSpinNet(networks.spinnet, torch.bfloat16)
    binned = patches.spherical_binning(offsets)
    weight, bias = fast16.point_layer()

    def run(model, cells, autocast=False):
        def call():
            with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                for s in range(0, len(cells), 128):
                    model(cells[s : s + 128])
        return call

    def fused():
        with torch.inference_mode():
            for s in range(0, len(offsets), 128):
                fast16.from_point_features(patches.spherical_point_features(offsets[s : s + 128], weight, bias))

    def dense():
        with torch.inference_mode():
            for s in range(0, len(offsets), 128):
                fast16(patches.spherical_binning(offsets[s : s + 128]))

    ab("Mini-SpinNet float32: plain module -> folded BN, channels-last", {"plain": run(plain, binned), "inference": run(fast32, binned)}, args.repeats)
    ab("Mini-SpinNet: float32 -> bf16 autocast of the plain module", {"float32": run(plain, binned), "bf16 autocast": run(plain, binned, True)}, args.repeats)
    ab("Mini-SpinNet bf16: autocast -> inference copy (pre-cast weights, channels-last)", {"autocast": run(plain, binned, True), "inference": run(fast16, binned)}, args.repeats)
    ab("binning + point layer: dense grid -> fused compiled loop (bf16 network)", {"dense": dense, "fused": fused}, args.repeats)


if __name__ == "__main__":
    main()
