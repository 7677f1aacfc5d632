"""KITTI odometry as published: ``sequences/XX/velodyne/NNNNNN.bin``, ``poses/XX.txt`` and
``sequences/XX/calib.txt``; test pairs chosen as FCGF / BUFFER-X choose them."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import InputFileError
from ..geometry import invert_transform
from . import CloudFile, ListDataset, Pair, as_list, register_dataset, require_dir
from .thresholds import THRESHOLDS
from .trajectories import fcgf_pairs, parse_kitti_calib, read_kitti_poses


# FCGF drops this test pair because its ground truth is wrong ("pair (8, 15, 58) is wrong").
_KITTI_BAD_PAIRS = {(8, 15, 58)}


@register_dataset("kitti")
class Kitti(ListDataset):
    """KITTI odometry: ``sequences/XX/velodyne/NNNNNN.bin`` + ``poses/XX.txt`` + ``sequences/XX/calib.txt``.

    ``root`` is the folder holding ``sequences/`` and ``poses/`` (``pose/`` is also
    accepted, as BUFFER-X's README writes it). Pairs: sequences 8-10, about
    ``min_distance`` = 10 m apart, chosen as FCGF / Predator / BUFFER-X do
    (``fcgf_pairs``), without the pair (8, 15, 58) FCGF removes. Poses are in the
    camera-0 frame; the ground truth is converted to the Velodyne frame:
    T_target_source = inv(Tr) inv(P_target) P_source Tr with Tr = cam0_T_velo.
    (FCGF and Predator further refine this ground truth with ICP; not done here.)
    """

    def __init__(self, root: str | os.PathLike, sequences: Iterable[int] | str = (8, 9, 10),
                 min_distance: float = 10.0) -> None:
        self.root = require_dir(Path(root), "KITTI odometry root")
        self.sequences = [int(s) for s in as_list(sequences)]
        self.min_distance = float(min_distance)
        pairs: list[Pair] = []
        for seq in self.sequences:
            pairs.extend(self._sequence_pairs(seq))
        super().__init__(pairs)

    def _poses_path(self, seq: int) -> Path:
        for folder in ("poses", "pose"):
            path = self.root / folder / f"{seq:02d}.txt"
            if path.is_file():
                return path
        raise InputFileError(f"{self.root}: no poses/{seq:02d}.txt for sequence {seq:02d}")

    def _sequence_pairs(self, seq: int) -> list[Pair]:
        seq_dir = require_dir(self.root / "sequences" / f"{seq:02d}", f"KITTI sequence {seq:02d}")
        velodyne = require_dir(seq_dir / "velodyne", f"KITTI sequence {seq:02d} velodyne")
        frames = sorted(int(p.stem) for p in velodyne.glob("*.bin"))
        poses = read_kitti_poses(self._poses_path(seq))
        if frames and frames[-1] >= len(poses):
            raise InputFileError(f"{self._poses_path(seq)}: {len(poses)} poses but scans up to frame {frames[-1]}")
        Tr = parse_kitti_calib(seq_dir / "calib.txt")
        Tr_inv = invert_transform(Tr)
        pairs = []
        for s, t in fcgf_pairs(poses[:, :3, 3], frames, self.min_distance):
            if (seq, s, t) in _KITTI_BAD_PAIRS:
                continue
            T = Tr_inv @ invert_transform(poses[t]) @ poses[s] @ Tr
            pairs.append(Pair(
                case_id=f"{seq:02d}/{s:06d}_{t:06d}",
                domain="kitti",
                source=CloudFile(velodyne / f"{s:06d}.bin", columns=4),
                target=CloudFile(velodyne / f"{t:06d}.bin", columns=4),
                T_target_source_gt=T,
                thresholds=THRESHOLDS["lidar"],
                meta={"sequence": seq, "source_frame": s, "target_frame": t,
                      "distance": float(np.linalg.norm(poses[t, :3, 3] - poses[s, :3, 3]))},
            ))
        return pairs

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root), "sequences": self.sequences,
                "min_distance": self.min_distance}
