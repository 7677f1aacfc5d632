import numpy as np
import pytest

from bufferx.errors import PointCloudError
from bufferx.sampling import farthest_point_sampling, voxel_downsample


def reference_fps(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """Textbook FPS: full distance update every step."""
    nearest = np.full(len(points), np.inf)
    chosen = [start]
    for _ in range(k - 1):
        c = points[chosen[-1]]
        d = (points[:, 0] - c[0]) ** 2 + (points[:, 1] - c[1]) ** 2 + (points[:, 2] - c[2]) ** 2
        nearest = np.minimum(nearest, d)
        chosen.append(int(np.argmax(nearest)))
    return np.array(chosen)


# --- voxel_downsample ----------------------------------------------------------
def test_voxel_centroids_hand_example():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.1], [1.5, 0.2, 0.2], [-0.2, 0.0, 0.0], [0.5, 0.0, 0.4]])
    out = voxel_downsample(points, 1.0)
    # voxels (-1,0,0), (0,0,0), (1,0,0) in key order
    expected = np.array([[-0.2, 0.0, 0.0], [0.3, 0.1, 0.2], [1.5, 0.2, 0.2]])
    np.testing.assert_allclose(out, expected, atol=1e-15)


def test_voxel_order_is_by_key_and_independent_of_input_order():
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 3, size=(2000, 3))
    out = voxel_downsample(points, 0.5)
    again = voxel_downsample(points[rng.permutation(len(points))], 0.5)
    np.testing.assert_allclose(out, again, atol=1e-12)
    keys = np.floor(out / 0.5).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(out) == len(np.unique(np.floor(points / 0.5), axis=0))
    assert np.all(np.diff(keys[:, 0]) >= 0)  # x-major order
    np.testing.assert_array_equal(np.lexsort(keys.T[::-1]), np.arange(len(keys)))


def test_voxel_wide_key_range_uses_rowwise_unique():
    points = np.array([[0.2, 0.2, 0.2], [1e18, 1e18, 1e18], [0.6, 0.4, 0.2]])
    out = voxel_downsample(points, 1.0)
    np.testing.assert_allclose(out, [[0.4, 0.3, 0.2], [1e18, 1e18, 1e18]])


@pytest.mark.parametrize("voxel", [0.0, -1.0, float("nan"), float("inf")])
def test_voxel_size_must_be_positive_finite(voxel):
    with pytest.raises(PointCloudError, match="voxel size"):
        voxel_downsample(np.zeros((4, 3)), voxel)


def test_voxel_overflow_and_bad_input_are_refused():
    with pytest.raises(PointCloudError, match="overflow"):
        voxel_downsample(np.array([[1e30, 0.0, 0.0]]), 1.0)
    with pytest.raises(PointCloudError, match="NaN"):
        voxel_downsample(np.array([[np.nan, 0.0, 0.0]]), 1.0)
    with pytest.raises(PointCloudError, match=r"\(N, 3\)"):
        voxel_downsample(np.zeros((4, 2)), 1.0)
    assert voxel_downsample(np.empty((0, 3)), 1.0).shape == (0, 3)


# --- farthest_point_sampling -------------------------------------------------------
@pytest.mark.parametrize("n, k", [(3000, 200), (20000, 300)])
def test_fps_equals_textbook_reference(n, k):
    points = np.random.default_rng(n).uniform(size=(n, 3))
    got = farthest_point_sampling(points, k, np.random.default_rng(7))
    start = int(np.random.default_rng(7).integers(n))
    np.testing.assert_array_equal(got, reference_fps(points, k, start))
    assert got.dtype == np.int64 and len(np.unique(got)) == k


def test_fps_is_deterministic_per_seed():
    points = np.random.default_rng(1).normal(size=(5000, 3))
    a = farthest_point_sampling(points, 100, np.random.default_rng(3))
    b = farthest_point_sampling(points, 100, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


def test_fps_never_repeats_with_duplicate_points():
    distinct = np.random.default_rng(2).normal(size=(10, 3))
    points = np.repeat(distinct, 5, axis=0)  # 50 points, 10 locations
    got = farthest_point_sampling(points, 30, np.random.default_rng(0))
    assert len(np.unique(got)) == 30
    # the first 10 picks cover the 10 distinct locations
    assert len(np.unique(points[got[:10]], axis=0)) == 10


def test_fps_returns_all_points_when_k_is_not_smaller():
    points = np.random.default_rng(0).normal(size=(7, 3))
    np.testing.assert_array_equal(farthest_point_sampling(points, 7, np.random.default_rng(0)), np.arange(7))
    np.testing.assert_array_equal(farthest_point_sampling(points, 1500, np.random.default_rng(0)), np.arange(7))
    assert farthest_point_sampling(points, 0, np.random.default_rng(0)).shape == (0,)
    with pytest.raises(PointCloudError, match="k must be"):
        farthest_point_sampling(points, -1, np.random.default_rng(0))


def test_bounds_are_the_column_minima_and_maxima():
    from bufferx.geometry import bounds

    rng = np.random.default_rng(0)
    for points in (rng.normal(size=(1000, 3)), rng.integers(-5, 5, size=(50, 3)), rng.normal(size=(7, 2))):
        low, high = bounds(points)
        np.testing.assert_array_equal(low, points.min(axis=0))
        np.testing.assert_array_equal(high, points.max(axis=0))
        assert low.dtype == points.dtype


def test_voxel_group_sums_match_the_sorted_grouping_bit_for_bit():
    from bufferx.kernels import voxel_group_sums

    rng = np.random.default_rng(3)
    points = rng.normal(size=(30_000, 3))
    packed = rng.integers(0, 700, size=len(points)).astype(np.int64)
    keys, sums, counts = voxel_group_sums(packed, points)
    order = np.argsort(keys)
    unique, group = np.unique(packed, return_inverse=True)
    np.testing.assert_array_equal(keys[order], unique)
    np.testing.assert_array_equal(counts[order], np.bincount(group).astype(np.float64))
    for axis in range(3):  # the same additions in the same order as bincount's
        np.testing.assert_array_equal(sums[order, axis], np.bincount(group, weights=points[:, axis]))
    assert list(keys[:3]) == list(dict.fromkeys(packed.tolist()))[:3]  # in order of first appearance


def test_voxel_downsample_of_keys_too_wide_to_pack_groups_by_rows():
    # coordinates 1e15 voxels apart on every axis: the packed key would not fit 62 bits
    points = np.array([[0.0, 0.0, 0.0], [0.2, 0.2, 0.2], [1e15, -1e15, 1e15], [1e15 + 0.4, -1e15, 1e15]])
    down = voxel_downsample(points, 1.0)
    np.testing.assert_allclose(down, [[0.1, 0.1, 0.1], [1e15 + 0.2, -1e15, 1e15]])


def test_strided_sample_keeps_distinct_rows_in_order():
    from bufferx.geometry import strided_sample

    points = np.arange(3 * 1001, dtype=np.float64).reshape(1001, 3)
    for cap in (2, 3, 500, 999, 1000):
        sample = strided_sample(points, cap)
        assert len(sample) == cap
        assert np.all(np.diff(sample[:, 0]) > 0)  # distinct and in storage order
        assert sample[0, 0] == points[0, 0] and sample[-1, 0] == points[-1, 0]
    assert strided_sample(points, 5000) is points
