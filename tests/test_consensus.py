import numpy as np
import pytest

from bufferx.consensus import (
    best_hypothesis,
    consensus_margin,
    count_inliers,
    hypotheses_from_matches,
    inlier_thresholds,
    triple_hypotheses,
)
from bufferx.errors import ConfigError, PointCloudError
from bufferx.geometry import random_rotation, rotation_z


def dense_counts(R, t, p, q, eps):
    residual = np.einsum("hij,lj->hli", R, p) + t[:, None, :] - q[None]
    return (np.linalg.norm(residual, axis=2) < eps[None]).sum(axis=1)


def test_hypotheses_recover_a_known_rotation_and_translation():
    rng = np.random.default_rng(0)
    L = 40
    R_true = random_rotation(rng)
    t_true = rng.normal(size=3) * 5
    A_p = np.stack([random_rotation(rng) for _ in range(L)])
    theta = rng.uniform(-np.pi, np.pi, L)
    # choose the target frames so that A_q^T Rz(theta) A_p equals R_true
    A_q = rotation_z(theta) @ A_p @ R_true.T
    p = rng.uniform(-10, 10, (L, 3))
    q = p @ R_true.T + t_true
    R, t = hypotheses_from_matches(p, q, A_p, A_q, theta)
    assert R.shape == (L, 3, 3) and t.shape == (L, 3)
    np.testing.assert_allclose(R, np.broadcast_to(R_true, (L, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(t, np.broadcast_to(t_true, (L, 3)), atol=1e-11)


def test_hypotheses_yaw_only_in_gravity_mode():
    identity = np.repeat(np.eye(3)[None], 2, axis=0)
    theta = np.array([np.pi / 2, 0.0])
    p = np.array([[1.0, 0, 0], [0, 0, 0]])
    q = np.array([[0.0, 1, 0], [3, 4, 5]])
    R, t = hypotheses_from_matches(p, q, identity, identity, theta)
    np.testing.assert_allclose(R[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(t, [[0, 0, 0], [3, 4, 5]], atol=1e-15)


def test_hypotheses_refuse_mismatched_lengths():
    with pytest.raises(PointCloudError, match="same length"):
        hypotheses_from_matches(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3, 3)), np.zeros((2, 3, 3)), np.zeros(3))


def test_range_threshold_uses_distance_to_the_sensor_origin():
    origin = np.array([1.0, 2.0, 3.0])
    p = origin + np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 10.0]])
    eps = inlier_thresholds(p, "range", range_lambda=2.0, origin=origin)
    np.testing.assert_allclose(eps, [5 * np.pi / 20 * 2.0, 10 * np.pi / 20 * 2.0])


def test_voxel_threshold_is_constant():
    eps = inlier_thresholds(np.zeros((4, 3)), "voxel", voxel_size=0.02, voxel_factor=5.0)
    np.testing.assert_allclose(eps, np.full(4, 0.1))


def test_scanner_threshold_is_the_larger_of_range_and_voxel():
    origin = np.array([1.0, 2.0, 3.0])
    p = origin + np.array([[0.5, 0.0, 0.0], [0.0, 30.0, 0.0]])
    eps = inlier_thresholds(p, "scanner", voxel_size=0.05, voxel_factor=5.0, range_lambda=1 / 3, origin=origin)
    np.testing.assert_allclose(eps, [0.25, 30 * np.pi / 20 / 3])


def test_threshold_rule_errors():
    with pytest.raises(ConfigError, match="threshold_rule"):
        inlier_thresholds(np.zeros((2, 3)), "nearest")
    with pytest.raises(ConfigError, match="range_lambda"):
        inlier_thresholds(np.zeros((2, 3)), "range")
    with pytest.raises(ConfigError, match="voxel size"):
        inlier_thresholds(np.zeros((2, 3)), "voxel", voxel_factor=5.0)


def test_count_inliers_equals_dense_brute_force_for_every_chunk_size():
    rng = np.random.default_rng(1)
    H, L = 37, 211
    R_gt, t_gt = random_rotation(rng), np.array([40.0, -25.0, 3.0])
    p = rng.uniform(-30, 30, (L, 3))
    q = p @ R_gt.T + t_gt + rng.normal(0, 0.05, (L, 3))
    q[::3] = rng.uniform(-30, 30, (len(q[::3]), 3))
    # hypotheses near the ground truth, so that the counts are spread out
    R = np.stack([random_rotation(np.random.default_rng(s)) for s in range(H)])
    R[: H // 2] = R_gt
    t = t_gt + rng.normal(0, 0.1, (H, 3))
    eps = rng.uniform(0.0, 0.3, L)
    eps[:5] = 0.0  # nothing is an inlier at eps = 0
    expected = dense_counts(R, t, p, q, eps)
    assert expected.max() > 20 and expected.min() == 0
    for chunk in (1, 7, 256):
        counts = count_inliers(R, t, p, q, eps, chunk_size=chunk)
        assert counts.dtype == np.int64
        np.testing.assert_array_equal(counts, expected)


def test_count_inliers_with_no_matches_or_no_hypotheses():
    R = np.repeat(np.eye(3)[None], 4, axis=0)
    np.testing.assert_array_equal(count_inliers(R, np.zeros((4, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 3), np.zeros(4))
    assert count_inliers(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.ones((5, 3)), np.ones((5, 3)), np.ones(5)).shape == (0,)


def test_best_hypothesis_finds_the_ground_truth():
    rng = np.random.default_rng(2)
    L = 200
    R_gt, t_gt = random_rotation(rng), rng.uniform(-5, 5, 3)
    p = rng.uniform(0, 10, (L, 3))
    q = rng.uniform(0, 10, (L, 3))
    consistent = np.zeros(L, dtype=bool)
    consistent[rng.choice(L, 60, replace=False)] = True  # 30 %
    q[consistent] = p[consistent] @ R_gt.T + t_gt
    R = np.stack([random_rotation(rng) for _ in range(51)])
    t = rng.uniform(-5, 5, (51, 3))
    R[17], t[17] = R_gt, t_gt
    eps = np.full(L, 0.05)
    best, mask, counts = best_hypothesis(R, t, p, q, eps, chunk_size=8)
    assert best == 17
    np.testing.assert_array_equal(mask, consistent)
    assert counts[17] == 60 and np.all(np.delete(counts, 17) < 60)


def test_best_hypothesis_tie_goes_to_the_lowest_index():
    p = np.array([[0.0, 0, 0], [1, 0, 0]])
    q = p + [1.0, 0, 0]
    R = np.repeat(np.eye(3)[None], 3, axis=0)
    t = np.array([[5.0, 0, 0], [1, 0, 0], [1, 0, 0]])
    best, mask, counts = best_hypothesis(R, t, p, q, np.full(2, 0.1))
    assert best == 1
    np.testing.assert_array_equal(counts, [0, 2, 2])
    np.testing.assert_array_equal(mask, [True, True])


def test_best_hypothesis_with_no_hypotheses():
    best, mask, counts = best_hypothesis(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    assert best == -1 and mask.shape == (0,) and counts.shape == (0,)


def test_consensus_margin():
    assert consensus_margin(np.array([10, 9, 3, 4])) == 0.9
    # with the winner's inliers left out the rival is the best disagreeing hypothesis
    assert consensus_margin(np.array([10, 9, 3, 4]), np.array([True, True, False, False])) == 0.4
    assert consensus_margin(np.array([10, 9]), np.array([True, True])) == 0.0
    assert consensus_margin(np.array([0, 0])) == 1.0
    assert consensus_margin(np.array([], dtype=np.int64)) == 1.0
    assert consensus_margin(np.array([7])) == 0.0
    with pytest.raises(PointCloudError, match="one hypothesis per match"):
        consensus_margin(np.array([3, 2]), np.array([True]))
    # triple hypotheses after the per-match ones: a triple fitted to a winner inlier is a copy, any other a rival
    counts, mask = np.array([8, 9, 3, 4, 12, 11, 6]), np.array([True, True, False, False])
    assert consensus_margin(counts, mask, np.array([[0, 2, 3], [1, 2, 3], [2, 3, 3]])) == 6 / 12
    assert consensus_margin(counts[:6], mask, np.array([[0, 2, 3], [2, 3, 3]])) == 11 / 12
    with pytest.raises(PointCloudError, match="then one per triple"):
        consensus_margin(counts, mask, np.array([[0, 1, 2]]))


def _matches_with_inliers(rng, L, inliers, noise):
    """L random matches of which ``inliers`` follow a random pose (with noise): p, q, R_gt, t_gt, inlier mask."""
    R_gt, t_gt = random_rotation(rng), rng.uniform(-1, 1, 3)
    p = rng.uniform(0, 1, (L, 3))
    q = rng.uniform(-1, 2, (L, 3))
    right = np.zeros(L, dtype=bool)
    right[rng.choice(L, inliers, replace=False)] = True
    q[right] = p[right] @ R_gt.T + t_gt + rng.normal(0, noise, (inliers, 3))
    return p, q, R_gt, t_gt, right


def test_triple_hypotheses_find_the_pose_that_no_local_frame_gives():
    # 4 % right matches, and every per-match hypothesis wrong (the failure on smooth, sparse objects):
    # triples of compatible matches still give the pose, and the consensus then picks it
    rng = np.random.default_rng(5)
    p, q, R_gt, t_gt, right = _matches_with_inliers(rng, 500, 20, 0.003)
    eps = np.full(len(p), 0.02)
    R1 = np.stack([random_rotation(rng) for _ in range(len(p))])
    t1 = q - np.einsum("lij,lj->li", R1, p)
    R3, t3, used = triple_hypotheses(p, q, eps, np.random.default_rng(0), num_seeds=500)
    assert used.shape == (len(R3), 3) and used.dtype == np.int64
    assert len(R3) > 0
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", R3, R3)[:5], np.repeat(np.eye(3)[None], 5, 0), atol=1e-9)
    assert np.allclose(np.linalg.det(R3), 1.0)
    R, t = np.concatenate([R1, R3]), np.concatenate([t1, t3])
    best, mask, counts = best_hypothesis(R, t, p, q, eps)
    assert best >= len(p)  # a triple won
    angle = np.degrees(np.arccos(np.clip((np.trace(R[best].T @ R_gt) - 1) / 2, -1, 1)))
    assert angle < 1.0 and np.linalg.norm(t[best] - t_gt) < 0.01
    assert mask[right].all() and counts[best] >= 20
    # the same generator state gives the same hypotheses
    again = triple_hypotheses(p, q, eps, np.random.default_rng(0), num_seeds=500)
    np.testing.assert_array_equal(again[0], R3)


def test_triple_hypotheses_refuse_degenerate_triples_and_small_inputs():
    rng = np.random.default_rng(1)
    line = np.linspace(0, 1, 50)[:, None] * np.array([[1.0, 2.0, 0.5]])  # collinear: no triangle fixes a pose
    R, t, used = triple_hypotheses(line, line + 1.0, np.full(50, 0.01), rng, num_seeds=50)
    assert R.shape == (0, 3, 3) and t.shape == (0, 3) and used.shape == (0, 3)
    two = np.eye(3)[:2]
    assert len(triple_hypotheses(two, two, np.ones(2), rng, num_seeds=10)[0]) == 0
    p = rng.uniform(0, 1, (30, 3))
    assert len(triple_hypotheses(p, p, np.full(30, 0.01), rng, num_seeds=0)[0]) == 0


def test_chunk_size_must_be_positive():
    with pytest.raises(ConfigError, match="chunk_size"):
        count_inliers(np.eye(3)[None], np.zeros((1, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.ones(2), chunk_size=0)


def test_triple_hypotheses_in_gravity_mode_are_yaws():
    # levelled clouds: a triple's fit must not tilt (a tilted copy of the winner would pose as a rival)
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 1, (200, 3))
    R_gt, t_gt = rotation_z(0.7), np.array([0.3, -0.2, 0.05])
    q = p @ R_gt.T + t_gt + rng.normal(0, 0.004, p.shape)
    R, t, _ = triple_hypotheses(p, q, np.full(200, 0.02), np.random.default_rng(0), num_seeds=50, yaw_only=True)
    assert len(R) > 0
    np.testing.assert_allclose(R[:, 2], np.repeat([[0.0, 0.0, 1.0]], len(R), 0), atol=1e-12)
    np.testing.assert_allclose(R[:, :, 2], np.repeat([[0.0, 0.0, 1.0]], len(R), 0), atol=1e-12)
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    assert np.median(np.abs(yaw - 0.7)) < np.radians(1.0)
