"""Register two point-cloud files and print T_target_source.

    python examples/register_two_files.py SOURCE TARGET [-o T_target_source.txt]
    python examples/register_two_files.py            # the simulated pair shipped with bufferx

T_target_source (4, 4) maps source points into the target frame: x_target = R x_source + t.
Any reader bufferx has works: .ply .pcd .xyz/.txt/.csv .npy/.npz KITTI .bin (.las/.laz, .e57 with extras).
"""
from __future__ import annotations

import argparse

import numpy as np

import bufferx
from bufferx.tools.demo import demo_pair
from bufferx.io import write_transform


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", nargs="?", help="source cloud file (default: the shipped demo pair)")
    parser.add_argument("target", nargs="?", help="target cloud file")
    parser.add_argument("-o", "--output", help="also write T_target_source to this text file")
    args = parser.parse_args()
    if (args.source is None) != (args.target is None):
        parser.error("give both SOURCE and TARGET, or neither for the demo pair")

    if args.source is None:
        source, target, _, _ = demo_pair()  # (N, 3) numpy arrays work like file paths
    else:
        source, target = args.source, args.target
    result = bufferx.register(source, target)  # about 20-30 s on 2 CPU cores; the first call loads the weights

    print("T_target_source (maps source points into the target frame):")
    print(np.array2string(result.T_target_source, precision=6, suppress_small=True, floatmode="fixed"))
    print(f"success: {result.success}")
    print(f"inliers: {result.num_inliers} of {result.num_correspondences} matches")
    print(f"estimated voxel size: {result.voxel_size:.4f}")
    for warning in result.warnings:
        print(f"warning: {warning}")
    if args.output:
        write_transform(args.output, result.T_target_source)  # read it back with bufferx.io.read_transform
        print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
