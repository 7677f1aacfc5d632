"""Register two Open3D point clouds, then write a PNG, an interactive HTML page and the aligned cloud.

    python examples/open3d_pictures.py [SOURCE TARGET] [--out DIR] [--transform T_target_source.txt]

Without SOURCE and TARGET it uses the simulated pair shipped with bufferx. ``--transform`` reuses a
transform saved earlier (e.g. by ``bufferx register SRC TGT -o T.txt``) instead of registering again.
Needs Open3D: pip install 'bufferx[open3d]'.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import bufferx
from bufferx.tools.demo import demo_pair
from bufferx.geometry import transform_points
from bufferx.io import from_open3d, read_transform, to_open3d
from bufferx.tools.viewer import write_registration_viewer
from bufferx.tools.viz import plot_registration

try:
    import open3d as o3d
except ImportError:
    raise SystemExit("this example needs Open3D: pip install 'bufferx[open3d]'") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", nargs="?", help="source cloud file Open3D can read (default: the demo pair)")
    parser.add_argument("target", nargs="?", help="target cloud file")
    parser.add_argument("--out", default="bufferx_pictures", help="folder for the outputs (default: %(default)s)")
    parser.add_argument("--transform", help="a saved T_target_source text file: skip the registration")
    args = parser.parse_args()
    if (args.source is None) != (args.target is None):
        parser.error("give both SOURCE and TARGET, or neither for the demo pair")

    if args.source is None:
        source_points, target_points, _, _ = demo_pair()
        source_cloud, target_cloud = to_open3d(source_points), to_open3d(target_points)
    else:
        source_cloud, target_cloud = o3d.io.read_point_cloud(args.source), o3d.io.read_point_cloud(args.target)

    if args.transform:
        T_target_source = read_transform(args.transform)
        title = f"T_target_source from {Path(args.transform).name}"
    else:
        result = bufferx.register(source_cloud, target_cloud)  # open3d clouds go in as they are
        T_target_source = result.T_target_source
        title = f"{result.num_inliers} inliers, estimated voxel {result.voxel_size:.4f}"

    out = Path(args.out)
    source_xyz, target_xyz = from_open3d(source_cloud), from_open3d(target_cloud)  # (N, 3), (M, 3) float64
    png = plot_registration(out / "registration.png", source_xyz, target_xyz, T_target_source, title=title)
    page = write_registration_viewer(out / "registration.html", source_xyz, target_xyz, T_target_source, title=title)
    aligned_cloud = to_open3d(transform_points(T_target_source, source_xyz))  # the source in the target frame
    aligned_ply = out / "source_aligned.ply"
    if not o3d.io.write_point_cloud(str(aligned_ply), aligned_cloud):
        raise SystemExit(f"open3d could not write {aligned_ply}")
    for path in (png, page, aligned_ply):
        print(f"wrote {path}")
    print(f"open {page} in a browser: drag to orbit, wheel to zoom, checkboxes toggle the clouds")


if __name__ == "__main__":
    main()
