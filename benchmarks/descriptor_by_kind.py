"""Validation figures per simulated kind: how well each weights file's Mini-SpinNet matches held-out patch pairs.

    python benchmarks/descriptor_by_kind.py --weights shipped --weights runs/train_ft/weights.pt [--pairs-per-kind 4]

Per kind, ``--pairs-per-kind`` simulated pairs from a seed no training run used (``--seed``, default 9; the
shipped weights used seed 0, the further training of BENCHMARKS.md "Tried and not kept" seed 1), cut into positive patch pairs exactly as
training cuts them (``training.data.extract_samples``). For each weights file and kind, the mean over the pairs
of the in-batch top-1 match (a source patch's nearest target descriptor among the pair's positives is its own
partner: the trainer's ``match_acc``, over a batch of that pair's up-to-96 samples) and of the equivariance
accuracy (the correlation argmax of the two maps is the yaw label: ``eqv_acc``). Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from bufferx.nn.weights import load_networks
from bufferx.synth.pairs import PAIR_KINDS
from bufferx.training.data import extract_samples, synthetic_pair
from bufferx.training.losses import batch_hard_contrastive, equivariance_cross_entropy
from bufferx.training.trainer import TrainConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", action="append", required=True, help="'shipped' or a weights file (repeat)")
    parser.add_argument("--kinds", default=",".join(PAIR_KINDS))
    parser.add_argument("--pairs-per-kind", type=int, default=4)
    parser.add_argument("--seed", type=int, default=9)
    args = parser.parse_args()
    networks = {w: load_networks(None if w == "shipped" else w, device="cpu").spinnet.eval() for w in args.weights}
    kinds = args.kinds.split(",")
    figures = {(w, k): [] for w in args.weights for k in kinds}
    for kind in kinds:
        for index in range(args.pairs_per_kind):
            pair = synthetic_pair(args.seed, index, kinds=(kind,))
            sample = extract_samples(pair, np.random.default_rng([args.seed, index]))
            if sample is None:
                print(f"{kind} {index}: too few samples, skipped", file=sys.stderr)
                continue
            safe = TrainConfig().safe_radius_voxels * sample["voxel"].float()  # negatives excluded as in training
            for name, spinnet in networks.items():
                with torch.inference_mode():
                    desc_s, eqv_s = spinnet(sample["source"].float())
                    desc_t, eqv_t = spinnet(sample["target"].float())
                    _, match = batch_hard_contrastive(desc_s, desc_t, sample["target_keypoints"].float(), safe)
                    _, yaw = equivariance_cross_entropy(eqv_s, eqv_t, sample["yaw"])
                figures[(name, kind)].append((float(match), float(yaw)))
            print(f"{kind} {index}: " + ", ".join(f"{n} match {figures[(n, kind)][-1][0]:.3f}" for n in networks),
                  file=sys.stderr)
    print("| kind | pairs | " + " | ".join(f"{w}: match / yaw" for w in args.weights) + " |")
    print("|---|---|" + "---|" * len(args.weights))
    for kind in kinds:
        cells = []
        for w in args.weights:
            rows = figures[(w, kind)]
            cells.append(f"{np.mean([r[0] for r in rows]):.3f} / {np.mean([r[1] for r in rows]):.3f}" if rows else "-")
        print(f"| {kind} | {len(figures[(args.weights[0], kind)])} | " + " | ".join(cells) + " |")
    for w in args.weights:
        rows = [r for k in kinds for r in figures[(w, k)]]
        print(f"\n{w}: all kinds match {np.mean([r[0] for r in rows]):.3f}, yaw {np.mean([r[1] for r in rows]):.3f}")


if __name__ == "__main__":
    main()
