"""Which pairs a bootstrap switch reaches: the mode and the levelling of every pair, before and after.

    python benchmarks/investigations/bootstrap_diff.py --before bootstrap.level_above_tilt_deg=null \\
        runs/moved/seed0/pairs.csv runs/synth_test/pairs.csv

Runs the input stage and the bootstrap alone (no features, no solve) with the default preset, and with the
preset changed by ``--before`` (KEY=VALUE,KEY=VALUE as in ``ablation.py``'s variants). Prints one line
per pair: (mode, levelled, source tilt or "L" when levelled, up disagreement) before -> after, and CHANGED
where the mode or the levelling differ: the pairs a same-run registration A/B must cover.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bufferx import bootstrap
from bufferx.config import get_preset
from bufferx.datasets import get_dataset, load_cloud
from bufferx.inputs import prepare_pair

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/, for ablation.py
from ablation import parse_variant  # noqa: E402


def summary(boot: bootstrap.BootstrapEstimate) -> tuple:
    tilt = "L" if boot.levelling is not None else round(bootstrap.tilt_deg(boot.up["source"]), 1)
    return boot.mode, boot.levelling is not None, tilt, round(boot.up_disagreement_deg, 2)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", nargs="+", help="pairs CSV files")
    parser.add_argument("--before", default="", metavar="KEY=VALUE,...", help="as a variant of ablation.py")
    parser.add_argument("--preset", default="default")
    args = parser.parse_args()
    after = get_preset(args.preset)
    before = after.replace(**parse_variant("before:" + args.before)[1])
    changed = 0
    for csv in args.csv:
        dataset = get_dataset("pairs", root=csv)
        for index in range(len(dataset)):
            pair = dataset[index]
            source, target = load_cloud(pair.source), load_cloud(pair.target)
            states = []
            for cfg in (before, after):
                rng = np.random.default_rng(0)
                prepared = prepare_pair(source, target, cfg.input, rng)
                states.append(summary(bootstrap.run_bootstrap(prepared.source, prepared.target, cfg.bootstrap, rng,
                                                              prepared.sensor_origin)))
            flag = states[0][:2] != states[1][:2]
            changed += flag
            print(f"{csv} {pair.case_id}: {states[0]} -> {states[1]}{'  CHANGED' if flag else ''}", flush=True)
    print(f"{changed} pair(s) change mode or levelling")


if __name__ == "__main__":
    main()
