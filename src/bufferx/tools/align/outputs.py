"""Files of ``bufferx align``, each written atomically (``bufferx.io.atomic_write``).

* ``poses.csv``: ``scan,T_world_scan`` (16 numbers row-major; maps the scan's points into the world,
  the reference scan's frame). Only aligned scans have a row.
* ``edges.csv``: one row per registered pair: ``source,target,T_target_source`` (16 numbers, maps the
  source scan's points into the target scan's frame), ``confidence,used,reason`` and the bookkeeping
  a rerun needs (``status,success,num_inliers,seconds,origin,error``); ``T_alternative``: a distinct pose
  the registration found to fit alike (``RegistrationResult.alternatives``; empty when none), which
  ``--sequence`` may pick instead (``sequence.py``).
* ``map.ply``: every aligned scan in the world, voxel-downsampled, with a ``scan`` (int32) property
  holding the scan's index (its row in the summary's ``scans``).
* ``align.html``: one self-contained page, one colour and one toggle per scan: the registration viewer's
  page for N clouds (``bufferx.tools.viewer.write_clouds_viewer``), at most ``HTML_POINTS_PER_SCAN`` a scan.
* KITTI (``T_world_scan``'s top 3 rows, 12 numbers a line) and TUM (``t tx ty tz qx qy qz qw``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ...datasets.results_csv import ResultsCsv
from ...io import atomic_write, parse_transform_text
from ...io.common import check_readable_file
from .graph import Edge

__all__ = ["EDGE_COLUMNS", "read_edges_csv", "write_edges_csv", "write_poses_csv", "read_poses_csv", "write_kitti",
           "write_tum", "write_map_ply", "read_map_ply", "format_matrix", "HTML_POINTS_PER_SCAN"]

HTML_POINTS_PER_SCAN = 50_000  # align.html: each scan thinned to this many points (the page says so)
# align.html: at most this many points in all, so a long survey's page (and the memory that builds it) does not
# grow with the number of scans: each scan gets min(HTML_POINTS_PER_SCAN, HTML_POINTS_TOTAL / scans)
HTML_POINTS_TOTAL = 3_000_000
MAP_BATCH_POINTS = 4_000_000  # map.ply: scans merged into the map in batches of about this many points

EDGE_COLUMNS = ("source", "target", "T_target_source", "confidence", "used", "reason",
                "status", "success", "num_inliers", "seconds", "origin", "error", "T_alternative")


def format_matrix(T: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(T, dtype=np.float64).ravel())


# Both files are results CSVs (bufferx.datasets.results_csv): one reader / writer for every such file.
EDGES_CSV = ResultsCsv("bufferx align edges file", EDGE_COLUMNS, key=("source", "target"),
                       required=("source", "target", "T_target_source", "status"))
POSES_CSV = ResultsCsv("bufferx align poses file", ("scan", "T_world_scan"), key=("scan",))


# --------------------------------------------------------------------------- #
# edges and poses
# --------------------------------------------------------------------------- #
def edge_row(edge: Edge, names: Sequence[str], extra: dict[str, str] | None = None) -> dict[str, str]:
    row = {"source": names[edge.source], "target": names[edge.target],
           "T_target_source": format_matrix(edge.T_target_source) if edge.T_target_source is not None else "",
           "confidence": f"{edge.confidence:.6f}", "used": "1" if edge.used else "0", "reason": edge.reason,
           "success": "1" if edge.success else "0", "origin": edge.origin}
    row.update(extra or {})
    return row


def write_edges_csv(path: Path, rows: Sequence[dict[str, str]]) -> None:
    EDGES_CSV.write(path, rows)


def read_edges_csv(path: Path) -> list[dict[str, str]]:
    """Rows of an existing edges.csv ([] when there is none); refuses a file that is not one."""
    return EDGES_CSV.read(path)


def write_poses_csv(path: Path, names: Sequence[str], poses: dict[int, np.ndarray]) -> None:
    POSES_CSV.write(path, [{"scan": names[i], "T_world_scan": format_matrix(poses[i])} for i in sorted(poses)])


def read_poses_csv(path: str | Path) -> dict[str, np.ndarray]:
    """{scan name: T_world_scan (4, 4)} of a poses.csv (align's output, or a scan set's ground truth)."""
    path = Path(path)
    check_readable_file(path, "poses file")  # a missing ground truth is an error, not an empty set
    return {row["scan"]: parse_transform_text(row["T_world_scan"], f"{path}: scan {row['scan']}")
            for row in POSES_CSV.read(path)}


def write_kitti(path: Path, poses: dict[int, np.ndarray]) -> None:
    atomic_write(path, "".join(" ".join(f"{v:.9e}" for v in poses[i][:3].ravel()) + "\n" for i in sorted(poses)))


def write_tum(path: Path, poses: dict[int, np.ndarray], stamps: dict[int, float]) -> None:
    from scipy.spatial.transform import Rotation

    lines = []
    for i in sorted(poses):
        x, y, z, w = Rotation.from_matrix(poses[i][:3, :3]).as_quat()
        t = poses[i][:3, 3]
        lines.append(f"{stamps.get(i, float(i)):.9f} {t[0]:.9g} {t[1]:.9g} {t[2]:.9g} {x:.9g} {y:.9g} {z:.9g} {w:.9g}\n")
    atomic_write(path, "".join(lines))


# --------------------------------------------------------------------------- #
# the merged map
# --------------------------------------------------------------------------- #
def voxel_first(points: np.ndarray, labels: np.ndarray, voxel: float,
                origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel (the first one, in order) and its label; the grid starts at ``origin`` (3,)
    (None: the points' minimum)."""
    if len(points) == 0:
        return points, labels
    keys = np.floor((points - (points.min(axis=0) if origin is None else origin)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    first.sort()
    return points[first], labels[first]


class VoxelMap:
    """Many scans' world points merged into one point per voxel (the earliest scan's), on a fixed grid, merged in
    batches of ``batch_points``: memory is the map's plus one batch, whatever the number of scans."""

    def __init__(self, voxel: float, batch_points: int = MAP_BATCH_POINTS) -> None:
        self.voxel, self.batch_points = float(voxel), int(batch_points)
        self.points, self.labels = np.zeros((0, 3)), np.zeros(0, dtype=np.int32)
        self._batch: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending = 0

    def add(self, points: np.ndarray, label: int) -> None:
        """(N, 3) world points of scan ``label``."""
        self._batch.append((points, np.full(len(points), label, dtype=np.int32)))
        self._pending += len(points)
        if self._pending >= self.batch_points:
            self._merge()

    def _merge(self) -> None:
        if self._batch:
            points = np.concatenate([self.points, *(p for p, _ in self._batch)])
            labels = np.concatenate([self.labels, *(lab for _, lab in self._batch)])
            self.points, self.labels = voxel_first(points, labels, self.voxel, origin=np.zeros(3))
            self._batch, self._pending = [], 0

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) map points and their scan labels (M,)."""
        self._merge()
        return self.points, self.labels


def write_map_ply(path: Path, points: np.ndarray, scan_index: np.ndarray) -> None:
    """Binary little-endian PLY: float x, y, z and int scan per vertex."""
    records = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("scan", "<i4")])
    for k, axis in enumerate("xyz"):
        records[axis] = points[:, k]
    records["scan"] = scan_index
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by bufferx align: scan = index of the scan\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property int scan\nend_header\n")
    atomic_write(path, header.encode("ascii") + records.tobytes())


def read_map_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """map.ply -> (points (N, 3) float64, scan index (N,) int)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int(next(line.split()[2] for line in data[:end].decode("ascii").splitlines()
                     if line.startswith("element vertex")))
    records = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("scan", "<i4")],
                            count=count)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], 1), records["scan"].astype(int)
