"""bufferx.inputs: the input stage every cloud goes through (as_points; prepare_pair through the pipeline tests)."""
from __future__ import annotations

import numpy as np
import pytest

from bufferx.errors import InputFileError, PointCloudError
from bufferx.inputs import CloudInput, as_points
from bufferx.io import write_points

def plane_cloud(n: int = 100, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.zeros(n)])


def test_as_points_array_ignores_extra_columns_and_copies():
    array = np.column_stack([plane_cloud(), np.arange(100)])
    before = array.copy()
    cloud = as_points(array, name="source")
    assert isinstance(cloud, CloudInput) and cloud.warnings == () and cloud.source_label == "numpy array"
    np.testing.assert_array_equal(cloud.points, before[:, :3])
    assert cloud.points.dtype == np.float64 and cloud.points.flags.c_contiguous
    cloud.points[:] = 0  # writing the result must not reach the caller's array
    np.testing.assert_array_equal(array, before)


def test_as_points_float64_n3_input_is_not_aliased():
    array = plane_cloud()
    cloud = as_points(array)
    assert not np.shares_memory(cloud.points, array)


def test_as_points_drops_nan_rows_with_a_warning_and_leaves_the_caller_array():
    array = plane_cloud(1000)
    array[[3, 10, 500], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    before = array.copy()
    cloud = as_points(array, name="source")
    assert cloud.warnings == ("source: dropped 3 of 1000 points with NaN/Inf coordinates",)
    np.testing.assert_array_equal(cloud.points, np.delete(before, [3, 10, 500], axis=0))
    np.testing.assert_array_equal(array, before)  # NaNs still there: nothing modified in place


def test_as_points_nan_in_an_ignored_column_is_kept():
    array = np.column_stack([plane_cloud(), np.full(100, np.nan)])
    cloud = as_points(array)
    assert len(cloud.points) == 100 and cloud.warnings == ()


def test_as_points_integer_and_nested_list_inputs():
    grid = [[x, y, 0] for x in range(6) for y in range(6)]
    from_list = as_points(grid, name="grid")
    from_ints = as_points(np.array(grid, dtype=np.int32))
    from_tuple = as_points(tuple(map(tuple, grid)))
    for cloud in (from_list, from_ints, from_tuple):
        np.testing.assert_array_equal(cloud.points, np.array(grid, dtype=np.float64))
    assert from_list.source_label == "list"


def test_as_points_string_array_that_converts():
    cloud = as_points(plane_cloud().astype(str))
    np.testing.assert_allclose(cloud.points, plane_cloud(), rtol=1e-15)


def test_as_points_torch_tensor():
    torch = pytest.importorskip("torch")
    tensor = torch.tensor(plane_cloud(), dtype=torch.float32, requires_grad=True)
    cloud = as_points(tensor, name="target")
    np.testing.assert_array_equal(cloud.points, plane_cloud().astype(np.float32))
    assert cloud.source_label == "torch tensor"
    half = as_points(torch.tensor(plane_cloud()).to(torch.bfloat16))
    assert half.points.shape == (100, 3)


def test_as_points_open3d_cloud():
    o3d = pytest.importorskip("open3d")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(plane_cloud()))
    cloud = as_points(pcd)
    np.testing.assert_array_equal(cloud.points, plane_cloud())
    assert cloud.source_label == "PointCloud"
    cloud.points[:] = 7
    np.testing.assert_array_equal(np.asarray(pcd.points), plane_cloud())


@pytest.mark.parametrize("as_str", [True, False])
def test_as_points_path(tmp_path, as_str):
    path = write_points(tmp_path / "plane.ply", plane_cloud(), dtype="float64")
    cloud = as_points(str(path) if as_str else path, name="source")
    np.testing.assert_array_equal(cloud.points, plane_cloud())
    assert cloud.source_label == str(path)


def test_as_points_far_from_origin_plane_is_not_collinear():
    cloud = plane_cloud() * 10 + [500000.0, 4000000.0, 100.0]
    assert len(as_points(cloud).points) == 100


@pytest.mark.parametrize("obj, problem", [
    (np.zeros((50, 2)), "got shape (50, 2)"),
    (np.zeros(3), "got shape (3,)"),
    (np.zeros((50, 3, 1)), "got shape (50, 3, 1)"),
    (np.zeros((0, 3)), "empty"),
    ([], "empty"),
    (np.array([["a", "b", "c"]] * 40), "non-numeric values"),
    (np.array([[object(), 1, 2]] * 40, dtype=object), "non-numeric values"),
    (np.ones((40, 3), dtype=bool), "non-numeric dtype bool"),
    (np.ones((40, 3), dtype=complex), "non-numeric dtype complex128"),
    ([[1, 2, 3], [1, 2]], "cannot make an (N, 3) array"),
    (42, "unsupported input type int"),
    ({"points": 1}, "unsupported input type dict"),
], ids=["N2", "flat3", "N31", "empty", "empty_list", "str", "object", "bool", "complex", "ragged", "int", "dict"])
def test_as_points_rejects_bad_inputs(obj, problem):
    with pytest.raises(PointCloudError) as excinfo:
        as_points(obj, name="source")
    message = str(excinfo.value)
    assert message.startswith("source: ") and problem in message, message


def test_as_points_too_few_finite_points():
    array = plane_cloud(30)
    array[:10, 1] = np.nan
    with pytest.raises(PointCloudError) as excinfo:
        as_points(array, name="target", min_points=30)
    assert str(excinfo.value) == ("target: only 20 finite points remain (10 of 30 dropped with NaN/Inf coordinates); "
                                  "at least 30 are needed")
    assert len(as_points(array, min_points=20).points) == 20


def test_as_points_identical_points():
    with pytest.raises(PointCloudError, match=r"source: all 40 points are identical \(zero extent\)"):
        as_points(np.full((40, 3), 2.5), name="source")


def test_as_points_collinear_points_are_refused_but_a_plane_is_not():
    t = np.linspace(0, 1, 100)
    line = np.column_stack([t, 2 * t, -t]) + 1000.0
    with pytest.raises(PointCloudError, match="source: the points are collinear"):
        as_points(line, name="source")
    thin_strip = line + np.column_stack([np.zeros(100), np.zeros(100), np.tile([0.0, 1e-3], 50)])
    assert len(as_points(thin_strip).points) == 100


def test_as_points_path_errors_are_input_file_errors(tmp_path):
    with pytest.raises(InputFileError, match="missing.pcd"):
        as_points(tmp_path / "missing.pcd")
