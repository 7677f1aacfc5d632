import math

import numpy as np
import pytest
import torch

from bufferx.errors import PointCloudError
from bufferx.geometry import random_rotation, rotation_taking_to_z, rotation_z
from bufferx.patches import (
    CELL_RADIUS,
    build_patch_tensor,
    canonical_yaw,
    cell_centres,
    gather_patches,
    gather_patches_with_counts,
    lrf_rotations,
    rotate_patches,
    spherical_binning,
)


def reference_binning(patches: np.ndarray) -> np.ndarray:
    """Loop-by-loop ALGORITHM 4 input grid: (M, P, 3) -> (M, 3, 420, 10)."""
    centres = cell_centres()
    out = np.zeros((len(patches), 3, 420, 10))
    for m, patch in enumerate(patches):
        for cell, centre in enumerate(centres):
            members = np.nonzero(((patch - centre) ** 2).sum(axis=1) < CELL_RADIUS**2)[0][:10]
            R = rotation_z(-(cell % 20) * 2 * math.pi / 20)
            out[m, :, cell, : len(members)] = (patch[members] @ R.T).T
    return out


def random_unit_ball_patches(rng, m, p):
    x = rng.normal(size=(m, p, 3))
    radius = rng.uniform(size=(m, p, 1)) ** (1 / 3)
    return x / np.linalg.norm(x, axis=2, keepdims=True) * radius * 0.999


# --- gather_patches --------------------------------------------------------------------
def test_gather_strict_radius_keypoint_last_and_padding():
    points = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0, -0.99, 0], [3.0, 0, 0]])
    keypoints = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    result = gather_patches_with_counts(points, keypoints, 1.0, 4, np.random.default_rng(0))
    offsets = result.offsets
    assert offsets.shape == (2, 4, 3)
    # neighbours of the first keypoint: (0.5,0,0) and (0,-0.99,0); (1,0,0) is at exactly r (excluded), itself excluded
    np.testing.assert_array_equal(result.neighbour_counts, [2, 0])
    got = {tuple(row) for row in offsets[0, :2]}
    assert got == {(0.5, 0.0, 0.0), (0.0, -0.99, 0.0)}
    np.testing.assert_array_equal(offsets[0, 2:], 0.0)  # padding, then the keypoint in the last slot
    np.testing.assert_array_equal(offsets[1], 0.0)  # isolated keypoint: all slots hold the keypoint


def test_framed_patches_of_a_head_and_its_tail_are_those_of_the_whole_list():
    # lite's screen frames its first keypoints alone, the rest later (skip): the same patches, draws, frames
    from bufferx.patches import framed_patches

    rng = np.random.default_rng(3)
    points = rng.uniform(-1, 1, size=(3000, 3))
    keypoints = points[:120]
    whole = framed_patches(points, keypoints, 0.4, 32, "lrf", np.zeros(3), np.random.default_rng(5))
    head = framed_patches(points, keypoints[:50], 0.4, 32, "lrf", np.zeros(3), np.random.default_rng(5))
    tail = framed_patches(points, keypoints[50:], 0.4, 32, "lrf", np.zeros(3), np.random.default_rng(5), skip=50)
    for got_head, got_tail, expected in zip(head, tail, whole):
        np.testing.assert_array_equal(np.concatenate([got_head, got_tail]), expected)


def test_gather_keeps_a_random_subset_not_the_nearest():
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, size=(4000, 3))
    keypoint = np.zeros((1, 3))
    offsets = gather_patches(points, keypoint, 0.8, 64, np.random.default_rng(1))[0]
    inside = points[np.linalg.norm(points, axis=1) < 0.8]
    chosen = offsets[:63] * 0.8
    assert len(np.unique(chosen, axis=0)) == 63
    # every chosen offset is one of the neighbours
    assert np.all(np.min(np.linalg.norm(chosen[:, None] - inside[None], axis=2), axis=1) < 1e-12)
    nearest = np.sort(np.linalg.norm(inside, axis=1))[:63]
    assert np.linalg.norm(chosen, axis=1).max() > 2 * nearest.max()  # far points are in: not the 63 nearest
    np.testing.assert_array_equal(offsets[63], 0.0)
    again = gather_patches(points, keypoint, 0.8, 64, np.random.default_rng(1))[0]
    np.testing.assert_array_equal(offsets, again)


def test_gather_rejects_bad_arguments():
    points = np.zeros((5, 3))
    with pytest.raises(PointCloudError, match="radius"):
        gather_patches(points, points, 0.0, 8, np.random.default_rng(0))
    with pytest.raises(PointCloudError, match=r"\(N, 3\)"):
        gather_patches(points[:, :2], points, 1.0, 8, np.random.default_rng(0))


# --- LRF ----------------------------------------------------------------------------------
@pytest.mark.parametrize("sensor_side", [1.0, -1.0])
def test_lrf_maps_the_plane_normal_to_z_toward_the_sensor(sensor_side):
    rng = np.random.default_rng(5)
    normal = rotation_taking_to_z(np.array([0.3, -0.5, 0.8])).T @ np.array([0, 0, 1.0])
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    coeffs = rng.uniform(-0.6, 0.6, size=(3, 200, 2))
    patches = coeffs[..., :1] * u + coeffs[..., 1:] * v  # three plane patches (M=3, P=200)
    keypoints = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 1.0], [0.0, 0.0, -2.0]])
    # sensor on the +normal or -normal side of each plane
    sensors = keypoints + sensor_side * 5.0 * normal
    A = lrf_rotations(patches, keypoints - sensors)
    rotated = rotate_patches(patches, A)
    np.testing.assert_allclose(rotated[..., 2], 0.0, atol=1e-12)
    z_world = np.einsum("mji,j->mi", A, [0, 0, 1.0])  # A^T e_z = the frame's z in world coordinates
    np.testing.assert_allclose(z_world, np.tile(sensor_side * normal, (3, 1)), atol=1e-12)
    np.testing.assert_allclose(np.einsum("mij,mkj->mik", A, A), np.tile(np.eye(3), (3, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(A), 1.0, atol=1e-12)


def test_lrf_handles_z_equal_minus_z():
    rng = np.random.default_rng(0)
    patch = np.c_[rng.uniform(-0.5, 0.5, size=(100, 2)), np.zeros(100)][None]
    # the sensor is below the keypoint: z must point down, A takes -Z to +Z
    A = lrf_rotations(patch, np.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(A[0] @ [0, 0, -1.0], [0, 0, 1.0], atol=1e-12)
    np.testing.assert_allclose(A[0], np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def test_rotate_patches_is_per_patch_matmul():
    rng = np.random.default_rng(1)
    patches = rng.normal(size=(4, 7, 3))
    A = np.stack([random_rotation(rng) for _ in range(4)])
    np.testing.assert_allclose(rotate_patches(patches, A), patches @ A.transpose(0, 2, 1), atol=1e-14)


# --- spherical binning ----------------------------------------------------------------------
def test_binning_equals_loop_reference_with_padding():
    rng = np.random.default_rng(2)
    patches = random_unit_ball_patches(rng, 4, 300)
    patches[:, 150:] = 0.0  # a long run of padding (the keypoint offset)
    patches[1, 5:40] = 0.0  # zeros in the middle of the patch order, too
    got = spherical_binning(patches)
    assert got.shape == (4, 3, 420, 10) and got.dtype == torch.float32
    np.testing.assert_allclose(got.numpy(), reference_binning(patches), atol=1e-6)


def test_binning_of_dense_planar_patches_equals_loop_reference():
    # real patches are surfaces through the keypoint: inner cells fill within the first points
    rng = np.random.default_rng(7)
    radius = np.sqrt(rng.uniform(size=(3, 512))) * 0.999
    angle = rng.uniform(0, 2 * np.pi, size=(3, 512))
    patches = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.normal(0, 0.02, (3, 512))], axis=2)
    patches[:, -1] = 0.0
    np.testing.assert_allclose(spherical_binning(patches).numpy(), reference_binning(patches), atol=1e-6)


def test_binning_takes_numpy_and_torch_alike():
    patches = random_unit_ball_patches(np.random.default_rng(8), 160, 24)
    assert torch.equal(spherical_binning(patches), spherical_binning(torch.from_numpy(patches)))


def test_binning_first_ten_in_patch_order_and_zero_slots():
    centres = cell_centres()
    cell = (1 * 7 + 3) * 20 + 4  # middle shell, polar 3, azimuth 4
    rng = np.random.default_rng(3)
    near = centres[cell] + rng.normal(scale=0.01, size=(15, 3))  # 15 points in this cell only
    patch = np.vstack([near, np.zeros((1, 3))])[None]  # keypoint last
    got = spherical_binning(patch)[0].numpy()
    R = rotation_z(-4 * 2 * math.pi / 20)
    np.testing.assert_allclose(got[:, cell, :], (near[:10] @ R.T).T, atol=1e-6)  # first 10, in order
    members = ((near[:, None] - centres[None]) ** 2).sum(-1) < CELL_RADIUS**2
    untouched = ~members.any(axis=0)
    untouched[:140] = False  # inner-shell cells hold the keypoint (offset 0, |c| = 1/6 < 0.2667)
    np.testing.assert_array_equal(got[:, untouched], 0.0)
    np.testing.assert_array_equal(got[:, :140, 0], 0.0)  # the keypoint's value is the zero vector
    assert members[:, cell].all()


def test_binning_rotation_by_one_bin_shifts_the_azimuth_index():
    rng = np.random.default_rng(4)
    patches = random_unit_ball_patches(rng, 8, 512)
    R = rotation_z(2 * math.pi / 20)
    base = spherical_binning(patches).view(8, 3, 3, 7, 20, 10)
    turned = spherical_binning(patches @ R.T).view(8, 3, 3, 7, 20, 10)
    assert torch.count_nonzero(base) > 10_000
    assert torch.allclose(turned, torch.roll(base, shifts=1, dims=4), atol=1e-6)


def test_binning_of_points_outside_every_cell_and_empty_input():
    far = np.array([[[1.2, 0.0, 0.0], [0.0, 0.0, -1.5]]])
    np.testing.assert_array_equal(spherical_binning(far).numpy(), 0.0)
    assert spherical_binning(np.zeros((0, 512, 3))).shape == (0, 3, 420, 10)
    with pytest.raises(PointCloudError, match=r"\(M, P, 3\)"):
        spherical_binning(np.zeros((2, 3)))


def test_build_patch_tensor_chains_the_stages():
    rng = np.random.default_rng(6)
    points = np.c_[rng.uniform(-2, 2, size=(3000, 2)), rng.normal(0, 0.01, 3000)]
    keypoints = points[:5]
    origin = np.array([0.0, 0.0, 2.0])
    lrf = build_patch_tensor(points, keypoints, 0.5, 64, "lrf", origin, np.random.default_rng(0))
    offsets = gather_patches(points, keypoints, 0.5, 64, np.random.default_rng(0))
    A = lrf_rotations(offsets, keypoints - origin)
    framed = rotate_patches(offsets, A)
    yaw = canonical_yaw(framed)
    np.testing.assert_allclose(lrf.frames, yaw @ A)
    assert torch.equal(lrf.binned, spherical_binning(rotate_patches(framed, yaw)))
    gravity = build_patch_tensor(points, keypoints, 0.5, 64, "gravity", origin, np.random.default_rng(0))
    yaw = canonical_yaw(offsets)
    np.testing.assert_allclose(gravity.frames, yaw)  # gravity mode: the canonical yaw about the vertical only
    np.testing.assert_allclose(gravity.frames[:, 2], np.tile([0.0, 0.0, 1.0], (5, 1)), atol=1e-15)
    assert torch.equal(gravity.binned, spherical_binning(rotate_patches(offsets, yaw)))
    with pytest.raises(PointCloudError, match="mode"):
        build_patch_tensor(points, keypoints, 0.5, 64, "other", origin, np.random.default_rng(0))


def test_fused_point_features_equal_binning_then_the_point_layer():
    from bufferx.patches import spherical_point_features

    rng = np.random.default_rng(21)
    patches = random_unit_ball_patches(rng, 40, 300)
    patches[:5, 100:] = 0.0  # padded patches: many empty slots
    weight = rng.normal(size=(16, 3)).astype(np.float32)
    bias = rng.normal(size=16).astype(np.float32)
    binned = spherical_binning(patches).numpy()  # (M, 3, 420, 10)
    expected = np.maximum(np.einsum("mcks,fc->mkfs", binned, weight).max(axis=-1) + bias, 0.0)
    got = spherical_point_features(patches, weight, bias).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-5)
    with pytest.raises(PointCloudError, match="weight"):
        spherical_point_features(patches, weight[:, :2], bias)
