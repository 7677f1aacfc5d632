"""Open3D both ways: `bufferx.io.to_open3d` / `from_open3d`, and `bufferx.register` on Open3D clouds."""
from __future__ import annotations

import numpy as np
import pytest

import bufferx
from bufferx.tools.demo import demo_pair
from bufferx.errors import PointCloudError
from bufferx.geometry import transform_errors
from bufferx.inputs import as_points
from bufferx.io import from_open3d, to_open3d

o3d = pytest.importorskip("open3d")


def test_round_trip_keeps_float64_exactly():
    points = np.random.default_rng(0).normal(size=(200, 3)) * 1e3
    cloud = to_open3d(points)
    assert isinstance(cloud, o3d.geometry.PointCloud) and len(cloud.points) == 200
    back = from_open3d(cloud)
    assert back.dtype == np.float64 and back.shape == (200, 3)
    np.testing.assert_array_equal(back, points)


def test_to_open3d_takes_the_first_three_columns_of_any_numeric_array():
    xyzi = np.arange(40, dtype=np.float32).reshape(10, 4)  # x, y, z, intensity
    np.testing.assert_array_equal(from_open3d(to_open3d(xyzi)), xyzi[:, :3])
    assert len(to_open3d(np.zeros((0, 3))).points) == 0


def test_from_open3d_returns_a_copy():
    cloud = to_open3d(np.ones((5, 3)))
    points = from_open3d(cloud)
    points[:] = 7.0
    np.testing.assert_array_equal(np.asarray(cloud.points), np.ones((5, 3)))


def test_empty_open3d_cloud_converts_to_zero_rows():
    assert from_open3d(o3d.geometry.PointCloud()).shape == (0, 3)


@pytest.mark.parametrize("bad", [np.ones((5, 2)), np.array([["a", "b", "c"]]), np.ones(3)])
def test_to_open3d_refuses_what_is_not_a_cloud(bad):
    with pytest.raises(PointCloudError, match="to_open3d"):
        to_open3d(bad)


def test_from_open3d_refuses_other_objects():
    with pytest.raises(PointCloudError, match="ndarray"):
        from_open3d(np.ones((5, 3)))


def test_as_points_accepts_open3d_clouds_like_arrays():
    points = np.random.default_rng(1).normal(size=(100, 3))
    np.testing.assert_array_equal(as_points(to_open3d(points)).points, as_points(points).points)


@pytest.mark.slow
def test_register_open3d_clouds_recovers_the_simulated_transform():
    # The one full registration of this file (about 20 s on 2 free cores).
    source, target, T_target_source_true, _ = demo_pair()
    result = bufferx.register(to_open3d(source), to_open3d(target))
    rte, rre_deg = transform_errors(result.T_target_source, T_target_source_true)
    assert result.success
    assert rte < 0.1 and rre_deg < 2.0, (rte, rre_deg)
