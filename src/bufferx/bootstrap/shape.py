"""One cloud's shape (PCA) and the voxel size it gives (docs/ALGORITHM.md section 1.1).

The rules assume metres: v = coef * sqrt(extent) has the unit m^1/2 in its coefficients, and
``voxel_floor`` (1 mm) is a length in metres (the input stage scales other units to metres first).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..config import BootstrapConfig
from ..errors import ConfigError, PointCloudError
from ..geometry import bounds, pca
from ..patch_radii import check_cloud

Mode = Literal["lrf", "gravity"]
Role = Literal["source", "target"]


@dataclass(frozen=True, eq=False)
class CloudShape:
    """PCA shape of one cloud (docs/ALGORITHM.md section 1.1, steps 2-3).

    eigenvalues (3,) descending l1 >= l2 >= l3 of the sample's covariance; v3 (3,) the
    unit axis of l3; extent_v3 = max - min of ALL points projected on v3;
    bounding_box_diagonal of all points in the box along the sample's principal axes (for the voxel cap).
    """

    num_points: int
    eigenvalues: np.ndarray
    v3: np.ndarray
    sphericity: float  # l3 / l1
    extent_v3: float
    abs_cos_v3_z: float  # |v3 . e_z|: 1 when the smallest axis is vertical
    bounding_box_diagonal: float

    def is_disc_like(self, threshold: float) -> bool:
        """Sphericity below ``threshold`` (LiDAR-like scans)."""
        return self.sphericity < threshold

    def is_level(self, min_abs_cos: float) -> bool:
        """Smallest principal axis within arccos(min_abs_cos) of global z."""
        return self.abs_cos_v3_z > min_abs_cos


def analyse_shape(points: np.ndarray, sample_ratio: float, rng: np.random.Generator, name: str = "cloud") -> CloudShape:
    """PCA on a seeded random ceil(ratio * N) sample (at least 3 points), extent on all points.

    points (N, 3), N >= 3 -> CloudShape.
    """
    points = check_cloud(points, name)
    if not (0.0 < sample_ratio <= 1.0):
        raise ConfigError(f"bootstrap.sample_ratio must be in (0, 1], got {sample_ratio!r}")
    n = len(points)
    sample_size = min(n, max(3, math.ceil(sample_ratio * n)))
    sample = points if sample_size == n else points[rng.choice(n, size=sample_size, replace=False)]
    eigenvalues, eigenvectors = pca(sample)
    if not eigenvalues[0] > 0.0:
        raise PointCloudError(f"{name}: degenerate cloud, all sampled points coincide")
    v3 = eigenvectors[:, 2].copy()
    projection = points @ v3
    # the box along the principal axes: unlike the axis-aligned one, its diagonal does not change with the pose
    low, high = bounds(points @ eigenvectors)
    bbox = high - low
    eigenvalues = np.maximum(eigenvalues, 0.0)  # eigh can return -1e-19 for flat clouds
    eigenvalues.flags.writeable = False
    v3.flags.writeable = False
    return CloudShape(
        num_points=n,
        eigenvalues=eigenvalues,
        v3=v3,
        sphericity=float(eigenvalues[2] / eigenvalues[0]),
        extent_v3=float(projection.max() - projection.min()),
        abs_cos_v3_z=float(abs(v3[2])),
        bounding_box_diagonal=float(np.linalg.norm(bbox)),
    )


def voxel_size_from_shape(shape: CloudShape, cfg: BootstrapConfig) -> float:
    """v = coef * sqrt(extent along v3), coef_disc if sphericity < threshold else coef_spheric; floored at
    ``voxel_floor``, then capped at ``voxel_max_diagonal_fraction`` of the bounding-box diagonal."""
    coef = cfg.voxel_coef_disc if shape.is_disc_like(cfg.sphericity_threshold) else cfg.voxel_coef_spheric
    voxel = max(coef * math.sqrt(shape.extent_v3), cfg.voxel_floor)
    cap = cfg.voxel_max_diagonal_fraction * shape.bounding_box_diagonal
    return min(voxel, cap) if cap > 0 else voxel



def reference_role(num_source: int, num_target: int) -> Role:
    """The cloud with more points; ties go to the target."""
    return "source" if num_source > num_target else "target"


def positive_finite(value: float, where: str) -> float:
    """``value`` as a float, or a ConfigError naming ``where`` unless it is a positive finite number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{where} must be a positive finite number, got {value!r}")
    return float(value)
