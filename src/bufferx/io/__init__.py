"""Point-cloud files in and out: ``read_points`` / ``write_points`` pick the format by extension.

Readers return (N, 3) float64 xyz (extra columns ignored) and raise ``InputFileError`` naming the
file and the problem (``bufferx.inputs.as_points`` then validates what a user hands us). Writers
are atomic: every file bufferx writes goes through ``atomic_write``.

One module per format: ``ply`` (ascii / binary little / big endian), ``pcd`` (ascii / binary /
binary_compressed, with ``lzf_decompress``), ``text`` (.xyz .txt .csv .pts, header-aware),
``arrays`` (.npy / .npz), ``kitti`` (float32 .bin: x, y, z, reflectance), and the optional
``las`` (.las / .laz, laspy) and ``e57`` (pye57); ``rosbag`` reads the PointCloud2 messages of a
ROS 1 / ROS 2 bag (many clouds, so not a ``read_points`` extension). Besides: ``transforms`` (4 x 4 transforms as
text), ``atomic`` (the one atomic writer), ``interop`` (``to_open3d`` / ``from_open3d``) and
``common`` (what the readers share).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, InputFileError, PointCloudError
from .arrays import npy_payload, read_npy, read_npz
from .atomic import atomic_write
from .common import check_readable_file
from .e57 import read_e57
from .interop import from_open3d, to_open3d
from .kitti import KITTI_BIN_COLUMNS, read_kitti_bin
from .las import read_las
from .pcd import lzf_decompress, pcd_payload, read_pcd
from .ply import ply_payload, read_ply
from .text import TEXT_EXTENSIONS, read_text, text_payload
from .transforms import TRANSFORM_HEADER, checked_rigid_transform, parse_transform_text, read_transform, write_transform

__all__ = [
    "READ_EXTENSIONS",
    "TRANSFORM_HEADER",
    "WRITE_EXTENSIONS",
    "atomic_write",
    "checked_rigid_transform",
    "from_open3d",
    "lzf_decompress",
    "parse_transform_text",
    "read_kitti_bin",
    "read_points",
    "read_transform",
    "to_open3d",
    "write_points",
    "write_transform",
]

_READERS: dict[str, Callable[[Path], np.ndarray]] = {
    ".ply": read_ply,
    ".pcd": read_pcd,
    **{ext: read_text for ext in TEXT_EXTENSIONS},
    ".npy": read_npy,
    ".npz": read_npz,
    ".bin": read_kitti_bin,
    ".las": read_las,
    ".laz": read_las,
    ".e57": read_e57,
}
# (N, 3) points and a float dtype -> the bytes of the file, or a function writing them to a handle
_WRITERS: dict[str, Callable[[np.ndarray, np.dtype], Any]] = {
    ".npy": npy_payload,
    ".pcd": pcd_payload,
    ".ply": ply_payload,
    ".txt": text_payload,
    ".xyz": text_payload,
}
READ_EXTENSIONS: tuple[str, ...] = tuple(sorted(_READERS))
WRITE_EXTENSIONS: tuple[str, ...] = tuple(sorted(_WRITERS))


def read_points(path: str | os.PathLike, *, bin_columns: int = KITTI_BIN_COLUMNS) -> np.ndarray:
    """Read a point-cloud file -> (N, 3) float64 xyz, N >= 1 (non-finite rows kept; ``as_points`` drops them).

    The format follows the extension, case-insensitively: see ``READ_EXTENSIONS``.
    ``bin_columns``: float32 values per point of a .bin file (4: KITTI x, y, z, reflectance;
    3: x, y, z). ``BAG:TOPIC@INDEX`` reads message INDEX (from 0) of a PointCloud2 topic of a ROS bag
    (``bufferx[ros]``, see ``io/rosbag.py``). Raises ``InputFileError`` naming the file and the problem.
    """
    from .rosbag import parse_scan_name, read_bag_scan  # rosbags itself is imported only to read a bag

    bag_message = parse_scan_name(str(path))
    if bag_message is not None:
        return np.ascontiguousarray(read_bag_scan(*bag_message), dtype=np.float64)
    path = Path(path)
    check_readable_file(path, "point-cloud file")
    suffix = path.suffix.lower()
    reader = _READERS.get(suffix)
    if reader is None:
        raise InputFileError(f"{path}: unknown point-cloud extension '{path.suffix}'; "
                             f"supported: {', '.join(READ_EXTENSIONS)}")
    try:
        with np.errstate(all="ignore"):  # garbage bytes may hold signalling NaNs; as_points drops non-finite rows
            points = read_kitti_bin(path, bin_columns) if suffix == ".bin" else reader(path)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the file: {exc}") from None
    if len(points) == 0:
        raise InputFileError(f"{path}: the file holds no points")
    return np.ascontiguousarray(points, dtype=np.float64)


def _points_to_write(points: Any) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "iuf":
        raise PointCloudError(f"points to write: expected a numeric (N, >=3) array, got shape {array.shape} "
                              f"and dtype {array.dtype}")
    return np.asarray(array[:, :3], dtype=np.float64)


def write_points(path: str | os.PathLike, points: Any, *, dtype: Any = None) -> Path:
    """Write (N, >=3) points (first three columns) atomically; the format follows the extension.

    .ply (binary little endian), .pcd (binary), .npy, .xyz / .txt (space-separated).
    ``dtype`` is float32 or float64; by default float32 for .ply / .pcd and float64
    for .npy and text (text keeps enough digits to round-trip the dtype). Returns the path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_EXTENSIONS:
        raise InputFileError(f"{path}: cannot write extension '{path.suffix}'; supported: {', '.join(WRITE_EXTENSIONS)}")
    if dtype is None:
        dtype = np.float32 if suffix in (".ply", ".pcd") else np.float64
    try:
        dtype = np.dtype(dtype)
    except TypeError:
        dtype = None
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ConfigError(f"write_points dtype must be float32 or float64 (writing {path})")
    atomic_write(path, _WRITERS[suffix](_points_to_write(points), dtype))
    return path
