"""Open3D interop: ``to_open3d`` / ``from_open3d`` convert explicitly (``bufferx.inputs.as_points``
accepts Open3D clouds directly). Open3D is imported only when ``to_open3d`` is called."""
from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import PointCloudError, require


def from_open3d(cloud: Any) -> np.ndarray:
    """``open3d.geometry.PointCloud`` (or anything with a ``points`` attribute) -> (N, 3) float64 copy.

    A plain conversion: no NaN dropping or degeneracy checks (that is ``as_points``);
    an empty cloud gives a (0, 3) array. Raises ``PointCloudError`` for anything else.
    """
    if not hasattr(cloud, "points"):
        raise PointCloudError(f"from_open3d: expected an open3d PointCloud, got {type(cloud).__name__}")
    points = np.array(cloud.points, dtype=np.float64)  # np.array copies out of open3d's Vector3dVector
    if points.size == 0:
        return np.zeros((0, 3))
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"from_open3d: the cloud's points have shape {points.shape}, expected (N, 3)")
    return points


def to_open3d(points: Any) -> Any:
    """(N, >=3) numeric array (first three columns) -> a new ``open3d.geometry.PointCloud``.

    Needs Open3D (``pip install 'bufferx[open3d]'``); bufferx itself never imports it otherwise.
    """
    o3d = require("open3d", "open3d", "Converting to an Open3D point cloud")
    array = np.asarray(points)
    if array.size == 0:
        array = np.zeros((0, 3))
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "iuf":
        raise PointCloudError(f"to_open3d: expected a numeric (N, >=3) array, got shape {array.shape} "
                              f"and dtype {array.dtype}")
    xyz = np.ascontiguousarray(array[:, :3], dtype=np.float64)  # Vector3dVector wants contiguous float64
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
