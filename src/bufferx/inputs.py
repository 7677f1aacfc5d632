"""The input stage (ALGORITHM 0): whatever a user hands us -> validated clouds in one working frame.

``as_points`` turns a path, array, torch tensor, open3d cloud or nested list into a ``CloudInput``
((N, 3) float64, finite, not a point or a line) or raises ``PointCloudError`` naming the input.
``prepare_pair`` applies it to both clouds, caps their size and moves both by one common offset so
far-from-origin frames (UTM, ECEF) keep their precision. File formats live in ``bufferx.io``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import InputConfig
from .errors import PointCloudError
from .geometry import pca
from .io import read_points

__all__ = ["CloudInput", "PreparedPair", "as_points", "cap_points", "prepare_pair"]

# sqrt(l2 / l1) below this means the cloud is a line: no rotation about it is observable.
COLLINEAR_SPREAD_RATIO = 1e-6
# Largest |coordinate| accepted: UTM / ECEF frames (1e6-1e7 m, 1e10 in mm) fit with room to spare; beyond it
# float64 resolves less than 0.1 units and the squared distances the pipeline forms head for overflow.
MAX_ABS_COORDINATE = 1e15


# ---------------------------------------------------------------------------
# in-memory inputs
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CloudInput:
    """A validated cloud: ``points`` (N, 3) float64, all finite, N >= min_points, not a point or a line.

    ``warnings`` say what hygiene changed (e.g. dropped NaN rows); ``source_label``
    says where it came from (a path, or the kind of in-memory object).
    """

    points: np.ndarray
    warnings: tuple[str, ...]
    source_label: str


def _to_array(obj: Any, name: str) -> tuple[np.ndarray, str]:
    """Anything accepted -> (array of any dtype, label); the array may alias the caller's data."""
    if isinstance(obj, (str, os.PathLike)):
        return read_points(obj), str(obj)
    if isinstance(obj, np.ndarray):
        return obj, "numpy array"
    if hasattr(obj, "detach") and hasattr(obj, "cpu"):  # torch tensor, duck-typed
        tensor = obj.detach().cpu()
        try:
            return tensor.numpy(), "torch tensor"
        except TypeError:  # e.g. bfloat16 has no numpy dtype
            return tensor.double().numpy(), "torch tensor"
    if hasattr(obj, "points"):  # open3d PointCloud (or anything with a points attribute), duck-typed
        return np.asarray(obj.points), f"{type(obj).__name__}"
    if isinstance(obj, (list, tuple)) or hasattr(obj, "__array__"):
        try:
            return np.asarray(obj), f"{type(obj).__name__}"
        except ValueError as exc:  # ragged nested lists
            raise PointCloudError(f"{name}: cannot make an (N, 3) array from the {type(obj).__name__} ({exc})") from None
    raise PointCloudError(f"{name}: unsupported input type {type(obj).__name__}; pass a file path, an (N, >=3) "
                          "array, a torch tensor, an open3d PointCloud or a nested list")


def _xyz_float64(array: np.ndarray, name: str) -> np.ndarray:
    """(N, >=3) numeric array -> a new (N, 3) float64 array (never a view of the caller's data)."""
    if array.size == 0:
        raise PointCloudError(f"{name}: the cloud is empty (shape {array.shape})")
    if array.ndim != 2 or array.shape[1] < 3:
        raise PointCloudError(f"{name}: expected an (N, >=3) array of x, y, z rows, got shape {array.shape}")
    if array.dtype.kind in "iuf":
        return np.array(array[:, :3], dtype=np.float64, copy=True)
    if array.dtype.kind in "OSU":
        try:
            return np.array(array[:, :3], dtype=np.float64, copy=True)
        except (ValueError, TypeError):
            raise PointCloudError(f"{name}: non-numeric values (dtype {array.dtype}) that do not convert to float") from None
    raise PointCloudError(f"{name}: non-numeric dtype {array.dtype}; expected integer or floating-point coordinates")


def _drop_non_finite(points: np.ndarray, name: str, min_points: int) -> tuple[np.ndarray, list[str]]:
    finite = np.isfinite(points).all(axis=1)
    n_dropped = int(len(points) - finite.sum())
    warnings = []
    if n_dropped:
        warnings.append(f"{name}: dropped {n_dropped} of {len(points)} points with NaN/Inf coordinates")
        points = points[finite]
    if len(points) < min_points:
        raise PointCloudError(f"{name}: only {len(points)} finite points remain ({n_dropped} of "
                              f"{len(points) + n_dropped} dropped with NaN/Inf coordinates); "
                              f"at least {min_points} are needed")
    return points, warnings


def _check_coordinate_range(points: np.ndarray, name: str) -> None:
    largest = float(np.abs(points).max())
    if largest > MAX_ABS_COORDINATE:
        raise PointCloudError(f"{name}: coordinates reach {largest:.3g}, beyond the {MAX_ABS_COORDINATE:g} bufferx "
                              "accepts (float64 keeps under 0.1 units of resolution there); check the units, "
                              "or whether the file holds garbage")


def _check_not_degenerate(points: np.ndarray, name: str) -> None:
    extent = float(np.ptp(points, axis=0).max())
    if extent == 0:
        raise PointCloudError(f"{name}: all {len(points)} points are identical (zero extent)")
    # PCA of the cloud scaled to unit extent: the ratio below is scale-free, and neither
    # huge nor subnormal coordinates can overflow or underflow the covariance
    # an evenly strided 100k points tell a line from a surface as well as all of them, faster
    sample = points[:: max(1, len(points) // 100_000)]
    eigenvalues, _ = pca((sample - points[0]) / extent)
    l1, l2 = max(eigenvalues[0], 0.0), max(eigenvalues[1], 0.0)
    ratio = np.sqrt(l2 / l1)
    if ratio < COLLINEAR_SPREAD_RATIO:
        raise PointCloudError(f"{name}: the points are collinear (spread across the line / along it = {ratio:.1e} "
                              f"< {COLLINEAR_SPREAD_RATIO:g}); registration needs a surface or a volume")


def as_points(obj: Any, *, name: str = "cloud", min_points: int = 30) -> CloudInput:
    """Validate any accepted cloud -> ``CloudInput`` with (N, 3) float64 finite points.

    Accepts a path (see ``read_points``), a numeric (N, >=3) array (extra columns
    ignored), a torch tensor, an open3d PointCloud or a nested list. Rows with
    NaN/Inf are dropped with a warning. Never modifies ``obj``. Raises
    ``PointCloudError`` naming ``name`` for a wrong shape or dtype, an empty
    cloud, fewer than ``min_points`` finite points, coordinates beyond
    ``MAX_ABS_COORDINATE``, or all-identical / collinear points.
    """
    array, label = _to_array(obj, name)
    if isinstance(obj, (str, os.PathLike)):
        name = f"{name} {label}"  # messages about a file's content name the file
    with np.errstate(all="ignore"):  # casting signalling NaNs warns; they are dropped just below
        points = _xyz_float64(array, name)
    points, warnings = _drop_non_finite(points, name, min_points)
    _check_coordinate_range(points, name)
    _check_not_degenerate(points, name)
    return CloudInput(points=points, warnings=tuple(warnings), source_label=label)


@dataclass(frozen=True)
class PreparedPair:
    """Validated clouds in the working frame: the original frame minus ``offset`` (3,).

    source (N, 3), target (M, 3); num_points: finite points of each before any cap.
    """

    source: np.ndarray
    target: np.ndarray
    offset: np.ndarray
    num_points: tuple[int, int]
    warnings: tuple[str, ...]

    @property
    def sensor_origin(self) -> np.ndarray:
        """Both sensors sit at their own frame's origin, i.e. at -offset in the working frame."""
        return -self.offset


def prepare_pair(
    source: Any, target: Any, cfg: InputConfig, rng: np.random.Generator, *, target_is_source: bool = False
) -> PreparedPair:
    """ALGORITHM 0: finite rows, point caps, a common offset for far-from-origin frames.

    ``target_is_source``: the source stands in for both sides (``bufferx inspect`` of one
    cloud); ``target`` is then ignored and the file is read once.
    """
    src_in = as_points(source, name="source", min_points=cfg.min_points)
    tgt_in = src_in if target_is_source else as_points(target, name="target", min_points=cfg.min_points)
    warnings = [*src_in.warnings, *([] if target_is_source else tgt_in.warnings)]
    src = cap_points(src_in.points, cfg.max_points, "source", rng, warnings)
    tgt = src if target_is_source else cap_points(tgt_in.points, cfg.max_points, "target", rng, warnings)
    offset = tgt.mean(axis=0) if cfg.subtract_offset else np.zeros(3)
    return PreparedPair(src - offset, tgt - offset, offset, (len(src_in.points), len(tgt_in.points)), tuple(warnings))


def cap_points(points: np.ndarray, cap: int, name: str, rng: np.random.Generator, warnings: list[str]) -> np.ndarray:
    if len(points) <= cap:
        return points
    keep = np.sort(rng.choice(len(points), size=cap, replace=False))
    warnings.append(f"{name}: randomly kept {cap:,} of {len(points):,} points (input.max_points cap)")
    return points[keep]
