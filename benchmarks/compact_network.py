"""Multiply-adds per patch and CPU time per 1,500 patches: CompactSpinNet against Mini-SpinNet.

    python benchmarks/compact_network.py [--repeats 7] [--threads 1] [--variants]
    python benchmarks/compact_network.py --register ../shared/data/pairs.csv --register runs/synth_test/pairs.csv \
        --preset lite --out runs/compact/eval.json [--compact-weights PATH]

MACs: every convolution's multiply-adds for one (1, 3, 420, 10) patch (nn.compact.macs_per_patch).
Time: the frozen inference copies ``register`` runs (BatchNorm folded, float32 here), from the
(1,500, 420, 16) point-layer features (``from_point_features``: the binning and point layer are the
same compiled kernel for both networks and are timed separately), batches of 128 as
``network.batch_size``; the median of ``--repeats``, the two networks alternating within each
repeat so machine load hits them alike. Prints the CPU model and its vector ISA.

``--register``: every pair of the CSVs with the preset and each architecture (Mini-SpinNet with the
preset's yaw and with the correlation yaw, the compact network with the correlation yaw and with
CostNet), seed 0, the variants
alternating per pair; each registration is written to ``--out`` as it ends (resumable). Prints
ground-truth successes (RTE / RRE under the pair's thresholds) and median seconds per registration.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from bufferx import patches
from bufferx.bench.machine import cpu_description
from bufferx.nn.compact import CompactConfig, CompactSpinNet, InferenceCompactSpinNet, macs_per_patch
from bufferx.nn.inference import InferenceSpinNet
from bufferx.nn.spinnet import MiniSpinNet, count_parameters

PATCHES = 1500


def time_network(module, features: torch.Tensor, batch: int) -> float:
    started = time.perf_counter()
    with torch.inference_mode():
        for start in range(0, len(features), batch):
            module.from_point_features(features[start : start + batch])
    return time.perf_counter() - started


VARIANTS = {
    "spinnet": {},
    "spinnet-correlation": {"yaw_method": "correlation"},
    "compact-correlation": {"architecture": "compact", "yaw_method": "correlation"},
    "compact-costnet": {"architecture": "compact", "yaw_method": "costnet"},
}


def register_pairs(csvs: list[str], preset: str, out, compact_weights: str | None, variants: list[str], seed: int = 0) -> None:
    import json
    from pathlib import Path

    import bufferx
    from bufferx.bench.metrics import is_success, registration_errors
    from bufferx.config import get_preset
    from bufferx.datasets import PairsCsv, load_cloud
    from bufferx.io import atomic_write

    out = Path(out)
    done = json.loads(out.read_text()) if out.exists() else {}
    for csv in csvs:
        dataset = PairsCsv(csv)
        for index in range(len(dataset)):
            pair = dataset[index]
            source, target = load_cloud(pair.source), load_cloud(pair.target)
            for variant in variants:
                key = f"{Path(csv).parent.name}/{pair.case_id}/{preset}/{variant}"
                if key in done:
                    continue
                network = dict(VARIANTS[variant])
                if compact_weights and network:
                    network["compact_weights"] = compact_weights
                config = get_preset(preset).replace(network=network) if network else get_preset(preset)
                result = bufferx.register(source, target, config=config, seed=seed)
                rte, rre = registration_errors(result.T_target_source, pair.T_target_source_gt)
                right = bool(is_success(rte, rre, pair.thresholds))
                done[key] = {"right": right, "success": bool(result.success), "rte": float(rte), "rre": float(rre),
                             "inliers": int(result.num_inliers), "seconds": float(result.timings["total"]),
                             "descriptor_s": float(result.timings.get("descriptor", float("nan")))}
                atomic_write(out, json.dumps(done, indent=1))
                print(f"{key}: right={right} success={result.success} inliers={result.num_inliers} "
                      f"{result.timings['total']:.2f} s", flush=True)
    summarise(done)


def summarise(done: dict) -> None:
    groups: dict[tuple[str, str], list[dict]] = {}
    for key, value in done.items():
        csv, _, preset, variant = key.split("/")
        groups.setdefault((csv, f"{preset}/{variant}"), []).append(value)
    print("\n| pairs | preset / network | right (GT) | flagged success | wrong flagged | median s per registration | median descriptor s |")
    print("|---|---|---|---|---|---|---|")
    for (csv, name), values in sorted(groups.items()):
        right = sum(v["right"] for v in values)
        flagged = sum(v["success"] for v in values)
        wrong = sum(v["success"] and not v["right"] for v in values)
        print(f"| {csv} | {name} | {right}/{len(values)} | {flagged} | {wrong} | "
              f"{statistics.median(v['seconds'] for v in values):.2f} | {statistics.median(v['descriptor_s'] for v in values):.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--variants", action="store_true", help="also count the MACs of other widths / depths")
    parser.add_argument("--register", action="append", help="pairs CSV to register (repeatable)")
    parser.add_argument("--preset", default="lite")
    parser.add_argument("--networks", default=",".join(VARIANTS), help="which of " + ", ".join(VARIANTS))
    parser.add_argument("--compact-weights", default=None)
    parser.add_argument("--out", default="runs/compact/eval.json")
    args = parser.parse_args()
    if args.register:
        print(cpu_description())
        register_pairs(args.register, args.preset, args.out, args.compact_weights, args.networks.split(","))
        return
    torch.set_num_threads(args.threads)
    print(cpu_description())

    spinnet = MiniSpinNet().eval()
    compact = CompactSpinNet(CompactConfig(blocks=6)).eval()
    macs_full, macs_compact = macs_per_patch(spinnet), macs_per_patch(compact)
    print("\n| network | parameters | MACs per patch | ratio |\n|---|---|---|---|")
    print(f"| Mini-SpinNet | {count_parameters(spinnet):,} | {macs_full:,} | 1 |")
    print(f"| CompactSpinNet (blocks 6, width 64) | {count_parameters(compact):,} | {macs_compact:,} | 1/{macs_full / macs_compact:.2f} |")
    if args.variants:
        for cfg in (CompactConfig(blocks=4), CompactConfig(width=96, blocks=4), CompactConfig(stem=48, width=96, blocks=5)):
            net = CompactSpinNet(cfg)
            m = macs_per_patch(net)
            print(f"| variant {cfg} | {count_parameters(net):,} | {m:,} | 1/{macs_full / m:.2f} |")

    rng = np.random.default_rng(0)
    offsets = rng.uniform(-0.6, 0.6, (PATCHES, 512, 3))
    w, b = InferenceSpinNet(spinnet).point_layer()
    started = time.perf_counter()
    features = patches.spherical_point_features(offsets, w.numpy(), b.numpy())
    binning = time.perf_counter() - started
    nets = {"Mini-SpinNet": InferenceSpinNet(spinnet), "CompactSpinNet": InferenceCompactSpinNet(compact)}
    for net in nets.values():  # warm-up (oneDNN primitive creation)
        time_network(net, features[:256], args.batch)
    times: dict[str, list[float]] = {name: [] for name in nets}
    for _ in range(args.repeats):
        for name, net in nets.items():
            times[name].append(time_network(net, features, args.batch))
    full, small = statistics.median(times["Mini-SpinNet"]), statistics.median(times["CompactSpinNet"])
    print(f"\n{PATCHES} patches, batches of {args.batch}, median of {args.repeats}, {args.threads} thread(s), float32:")
    print(f"| network | s per {PATCHES} patches (network only) | speed-up |\n|---|---|---|")
    print(f"| Mini-SpinNet | {full:.3f} | 1 |")
    print(f"| CompactSpinNet | {small:.3f} | {full / small:.2f}x |")
    print(f"(binning fused with the point layer, the same for both: {binning:.3f} s, first call incl. compilation)")


if __name__ == "__main__":
    main()
