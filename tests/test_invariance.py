"""The result does not depend on how the source was placed (docs/ALGORITHM.md section 1.7).

Every grid (voxel downsampling, the viewpoint cells) is laid out in the cloud's own canonical frame, the
patch draw does not depend on the order the grid is walked in, and each local frame's yaw follows from its
patch: registering a moved copy of the source gives the moved pose, up to rounding.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import bufferx
from bufferx.bench.metrics import registration_errors
from bufferx.bootstrap.viewpoint import estimate_viewpoint
from bufferx.geometry import canonical_frame
from bufferx.patches import framed_patches, gather_patches
from bufferx.sampling import voxel_downsample
from scenes import box_scene, ring_scan

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pairs.csv"


def _motion(seed: int, yaw_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = (Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)) if yaw_only else Rotation.random(random_state=seed)
         ).as_matrix()
    return R, rng.normal(0.0, 5.0, 3)


def test_the_canonical_frame_moves_with_the_cloud():
    points = box_scene(np.random.default_rng(0), 4000)
    centre, axes = canonical_frame(points)
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    for seed in range(4):
        R, t = _motion(seed)
        moved_centre, moved_axes = canonical_frame(points @ R.T + t)
        np.testing.assert_allclose(moved_centre, R @ centre + t, atol=1e-9)
        np.testing.assert_allclose(moved_axes, R @ axes, atol=1e-9)


def test_voxel_centroids_in_the_canonical_grid_are_the_moved_centroids_in_the_same_order():
    points = box_scene(np.random.default_rng(1), 6000)
    base = voxel_downsample(points, 0.1, canonical_frame(points))
    R, t = _motion(3)
    moved_points = points @ R.T + t
    moved = voxel_downsample(moved_points, 0.1, canonical_frame(moved_points))
    np.testing.assert_allclose(moved, base @ R.T + t, atol=1e-9)
    # the input-axes grid is what a moved copy changes: other voxels, another count
    assert len(voxel_downsample(moved_points, 0.1)) != len(base) or not np.allclose(
        voxel_downsample(moved_points, 0.1), base @ R.T + t)


def test_the_viewpoint_estimate_moves_with_the_scan():
    scan = ring_scan((0.0, 0.0), 30.0, seed=2)
    scan = scan[np.abs(scan[:, 1]) < 12.0]  # a street, not a disc: distinct principal axes (a disc's are not)
    view = estimate_viewpoint(scan, canonical_frame(scan))
    assert view is not None
    R, t = _motion(5, yaw_only=True)
    moved = scan @ R.T + t
    np.testing.assert_allclose(estimate_viewpoint(moved, canonical_frame(moved)), R @ view + t, atol=1e-9)


def test_the_patch_draw_and_the_local_frames_do_not_depend_on_the_placement():
    points = box_scene(np.random.default_rng(4), 6000)
    keypoints = points[::300]
    R, t = _motion(7)
    moved, moved_keys = points @ R.T + t, keypoints @ R.T + t
    # more members than slots, so the draw matters: the same members, in the same order, rotated
    base = gather_patches(points, keypoints, 0.6, 32, np.random.default_rng(0))
    again = gather_patches(moved, moved_keys, 0.6, 32, np.random.default_rng(0))
    np.testing.assert_allclose(again, base @ R.T, atol=1e-12)
    origin = np.array([1.0, 1.0, 3.0])
    framed = framed_patches(points, keypoints, 0.6, 32, "lrf", origin, np.random.default_rng(0))
    framed_moved = framed_patches(moved, moved_keys, 0.6, 32, "lrf", R @ origin + t, np.random.default_rng(0))
    # the local patches are identical (not only alike up to a yaw), the frames carry the motion
    np.testing.assert_allclose(framed_moved.offsets, framed.offsets, atol=1e-9)
    np.testing.assert_allclose(framed_moved.frames @ R, framed.frames, atol=1e-9)


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.exists(), reason="needs ../shared/data")
@pytest.mark.parametrize("case, yaw_only", [("rgbd_3dm_redkitchen_4_to_0", False),
                                            ("outdoor_lidar_kitti00_000010_to_000000", True)])
def test_a_moved_source_gives_the_moved_pose_and_the_same_confidence(case, yaw_only):
    from bufferx.datasets import PairsCsv, load_cloud

    dataset = PairsCsv(SHARED)
    pair = next(dataset[i] for i in range(len(dataset)) if dataset[i].case_id == case)
    source, target = load_cloud(pair.source), load_cloud(pair.target)
    base = bufferx.register(source, target, preset="lite")
    R, t = _motion(11, yaw_only)
    moved = bufferx.register(source @ R.T + t, target, preset="lite")
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    translation_error, rotation_error_deg = registration_errors(moved.T_target_source @ M, base.T_target_source)
    assert rotation_error_deg < 1e-3 and translation_error < 1e-4
    assert moved.confidence == pytest.approx(base.confidence, abs=1e-6)
    assert moved.success == base.success
