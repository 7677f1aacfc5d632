"""Do the matches find the true pose? Per registration attempt, how many pooled mutual matches agree with the
ground truth and how many with the pose returned.

    python benchmarks/investigations/match_support.py runs/synth60/pairs.csv --case low_overlap --case 00018_rgbd

Registers each pair whose case id contains one of ``--case`` (all pairs without it) with ``--preset``, seed 0,
and records every consensus the pipeline runs (``BufferX._solve``: each scale pooled, the retry, the overlap
pass): its number of pooled mutual matches (``evidence.ScaleMatches``) and how many of them lie within
``--voxels`` (3) voxels of their partner under the ground truth and under that attempt's own pose, both in the
attempt's working frame (offset, units and any levelling applied to the truth). A truth that almost no match
agrees with cannot be reached by ranking hypotheses: the descriptors did not find the overlap. For LiDAR pairs
the consensus threshold grows with range, so a fixed voxel count undercounts there. Prints a Markdown table.
"""
from __future__ import annotations

import argparse

import numpy as np

import bufferx.pipeline as pipeline_module
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.config import get_preset
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.evidence import ScaleMatches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("csv", help="pairs CSV with ground truth")
    parser.add_argument("--case", action="append", default=[], help="case id substring (repeatable)")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--voxels", type=float, default=3.0)
    args = parser.parse_args()

    attempts: list[tuple[np.ndarray, np.ndarray, object, np.ndarray]] = []  # (p, q, bootstrap estimate, pose)
    prepared_pairs: list = []
    solve, register_rigid = pipeline_module.BufferX._solve, pipeline_module.BufferX._register_rigid

    def recording_solve(self, scales, boot, source_view, seed, run):
        solution = solve(self, scales, boot, source_view, seed, run)
        pooled = ScaleMatches.pool(scales)
        attempts.append((pooled.p, pooled.q, boot, solution.T_target_source))
        return solution

    def recording_register_rigid(self, prepared, *rest, **kwargs):
        prepared_pairs.append(prepared)
        return register_rigid(self, prepared, *rest, **kwargs)

    pipeline_module.BufferX._solve = recording_solve
    pipeline_module.BufferX._register_rigid = recording_register_rigid
    bx = pipeline_module.BufferX(get_preset(args.preset))
    print(f"| pair | right | confidence | per attempt: matches, within {args.voxels:g} voxels of the truth / of the "
          "returned pose |")
    print("|---|---|---|---|")
    dataset = PairsCsv(args.csv)
    for index in range(len(dataset)):
        pair = dataset[index]
        if args.case and not any(part in pair.case_id for part in args.case):
            continue
        attempts.clear()
        prepared_pairs.clear()
        result = bx.register(load_cloud(pair.source), load_cloud(pair.target), seed=0)
        prepared = prepared_pairs[0]
        right = is_success(*registration_errors(result.T_target_source, pair.T_target_source_gt), pair.thresholds)
        cells = []
        for p, q, boot, T_attempt in attempts:
            if len(p) == 0:
                continue
            # the truth between this attempt's clouds: working frame (offset, units), then its levelling
            to_work = {role: _working(prepared, boot, role) for role in ("source", "target")}
            T_truth = to_work["target"] @ pair.T_target_source_gt @ np.linalg.inv(to_work["source"])
            bound = args.voxels * boot.voxel_size
            within = [int((np.linalg.norm(p @ T[:3, :3].T + T[:3, 3] - q, axis=1) <= bound).sum())
                      for T in (T_truth, T_attempt)]
            cells.append(f"{len(p)}: {within[0]} / {within[1]}")
        print(f"| {pair.case_id} | {'yes' if right else 'no'} | {result.confidence:.3f} | {'; '.join(cells)} |",
              flush=True)


def _working(prepared, boot, role: str) -> np.ndarray:
    """(4, 4) input frame -> the attempt's frame for ``role``: ``(x - offset) * scale``, then its levelling."""
    M = np.eye(4)
    M[:3, :3] *= prepared.scale
    M[:3, 3] = -prepared.offset * prepared.scale
    return M if boot.levelling is None else boot.levelling[role] @ M


if __name__ == "__main__":
    main()
