"""Generic LiDAR sequences (``<seq>/scans/*`` or ``velodyne/*`` + ``poses_kitti.txt`` or
``poses.txt``) and the BUFFER-X test sets in that layout: TIERS, KAIST, MIT, Oxford, WOD."""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputFileError
from ..geometry import invert_transform
from . import CloudFile, ListDataset, Pair, register_dataset, require_dir
from .thresholds import THRESHOLDS
from .trajectories import distance_range_pairs, fcgf_pairs, read_kitti_poses


_SCAN_FOLDERS = ("scans", "velodyne")
_POSE_FILES = ("poses_kitti.txt", "poses.txt")
_SCAN_SUFFIXES = (".pcd", ".bin", ".ply")


@register_dataset("lidar")
class LidarSequence(ListDataset):
    """LiDAR sequences: ``<seq>/scans/*.pcd|bin`` (or ``velodyne/``) + ``<seq>/poses_kitti.txt`` (or ``poses.txt``).

    One pose line per scan (12 numbers, world_T_scan; line k is scan k when the
    scans are named by number, else the k-th scan in name order). ``root`` is one
    sequence or any folder above several (TIERS ``<seq>/<sensor>/``, WOD
    ``test/sequences/<seq>/``). Ground truth T_target_source = inv(P_target) P_source.

    Pair selection: ``selection="range"`` takes, from each scan, the first later
    scan (within ``window`` scans) between ``min_distance`` and ``max_distance``
    away, then continues after it; ``selection="fcgf"`` is the FCGF/BUFFER-X rule
    (``fcgf_pairs``, ``min_distance`` as its distance). ``.bin`` scans hold float32
    x, y, z (``scans/``, the processed WOD layout) or x, y, z, intensity
    (``velodyne/``, KAIST) unless ``bin_columns`` says otherwise.
    """

    DOMAIN = "lidar"
    DEFAULTS: dict[str, Any] = {"selection": "range", "min_distance": 10.0}

    def __init__(self, root: str | os.PathLike, min_distance: float | None = None,
                 max_distance: float = math.inf, selection: str | None = None, window: int = 100,
                 bin_columns: int | None = None) -> None:
        self.root = require_dir(Path(root), f"{self.DOMAIN} root")
        self.selection = selection or self.DEFAULTS["selection"]
        if self.selection not in ("range", "fcgf"):
            raise ConfigError(f"{self.DOMAIN}: selection must be 'range' or 'fcgf', got {self.selection!r}")
        self.min_distance = float(self.DEFAULTS["min_distance"] if min_distance is None else min_distance)
        self.max_distance = float(max_distance)
        self.window = int(window)
        self.bin_columns = bin_columns
        sequences = self._discover()
        if not sequences:
            raise InputFileError(f"{self.root}: no sequence folder with scans/ (or velodyne/) and "
                                 f"{' or '.join(_POSE_FILES)}")
        pairs: list[Pair] = []
        for seq_dir, scan_dir, pose_file in sequences:
            pairs.extend(self._sequence_pairs(seq_dir, scan_dir, pose_file))
        super().__init__(pairs)

    def _discover(self) -> list[tuple[Path, Path, Path]]:
        found = []
        for pose_name in _POSE_FILES:
            for pose_file in sorted(self.root.rglob(pose_name)):
                seq_dir = pose_file.parent
                if any(f[0] == seq_dir for f in found):
                    continue  # poses_kitti.txt wins over poses.txt in the same folder
                for scan_name in _SCAN_FOLDERS:
                    if (seq_dir / scan_name).is_dir():
                        found.append((seq_dir, seq_dir / scan_name, pose_file))
                        break
        return sorted(found)

    def _sequence_pairs(self, seq_dir: Path, scan_dir: Path, pose_file: Path) -> list[Pair]:
        scans = sorted(p for p in scan_dir.iterdir() if p.suffix.lower() in _SCAN_SUFFIXES)
        poses = read_kitti_poses(pose_file)
        if all(p.stem.isdigit() for p in scans):
            by_frame = {int(p.stem): p for p in scans}
        else:
            by_frame = dict(enumerate(scans))
        if by_frame and max(by_frame) >= len(poses):
            raise InputFileError(f"{pose_file}: {len(poses)} poses for scans up to number {max(by_frame)}")
        positions = poses[:, :3, 3]
        if self.selection == "fcgf":
            chosen = fcgf_pairs(positions, list(by_frame), self.min_distance, self.window)
        else:
            chosen = distance_range_pairs(positions, list(by_frame), self.min_distance, self.max_distance, self.window)
        columns = self.bin_columns or (4 if scan_dir.name == "velodyne" else 3)
        name = seq_dir.relative_to(self.root).as_posix() if seq_dir != self.root else seq_dir.name
        pairs = []
        for s, t in chosen:
            pairs.append(Pair(
                case_id=f"{name}/{s:06d}_{t:06d}",
                domain=self.DOMAIN,
                source=CloudFile(by_frame[s], columns=columns),
                target=CloudFile(by_frame[t], columns=columns),
                T_target_source_gt=invert_transform(poses[t]) @ poses[s],
                thresholds=THRESHOLDS["lidar"],
                meta={"sequence": name, "source_frame": s, "target_frame": t,
                      "distance": float(np.linalg.norm(positions[t] - positions[s]))},
            ))
        return pairs

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root), "selection": self.selection,
                "min_distance": self.min_distance, "max_distance": self.max_distance, "window": self.window}


# BUFFER-X's test pair distances ("pdist") per dataset, with its FCGF-style selection:
# config/tiers_config.py 2 m, kaist_config.py 10 m, oxford_config.py 5 m, wod 10 m
# (dataset/wod.py); MIT sets none in mit_config.py, 10 m is assumed here.
BUFFERX_PAIR_DISTANCES = {"tiers": 2.0, "kaist": 10.0, "mit": 10.0, "oxford": 5.0, "wod": 10.0}


def _bufferx_sequences(domain: str, class_name: str) -> type[LidarSequence]:
    """The ``LidarSequence`` loader registered as ``domain``: BUFFER-X's FCGF-style pairs at its distance."""
    defaults = {"selection": "fcgf", "min_distance": BUFFERX_PAIR_DISTANCES[domain]}
    doc = (f"{domain.upper()} sequences in the ``LidarSequence`` layout; pairs as BUFFER-X chooses them "
           f"(``fcgf_pairs``, {defaults['min_distance']:g} m).")
    return register_dataset(domain)(type(class_name, (LidarSequence,), {"DOMAIN": domain, "DEFAULTS": defaults,
                                                                       "__doc__": doc, "__module__": __name__}))


Tiers = _bufferx_sequences("tiers", "Tiers")
Kaist = _bufferx_sequences("kaist", "Kaist")
Mit = _bufferx_sequences("mit", "Mit")
Oxford = _bufferx_sequences("oxford", "Oxford")
Wod = _bufferx_sequences("wod", "Wod")
