"""ETH laser scans as the 3DSmoothNet (Perfect Match) test set publishes them:
``<scene>/Hokuyo_<k>.ply`` + ``<scene>/gt.log``."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from ..errors import InputFileError
from . import ListDataset, Pair, as_list, register_dataset, require_dir
from .thresholds import THRESHOLDS
from .trajectories import read_log


@register_dataset("eth")
class Eth(ListDataset):
    """ETH laser scans as the 3DSmoothNet (Perfect Match) test set publishes them.

    ``root/<scene>/Hokuyo_<k>.ply`` + ``root/<scene>/gt.log`` for the scenes
    gazebo_summer, gazebo_winter, wood_autmn (sic), wood_summer (any folder with a
    gt.log is taken). gt.log follows 3DMatch: entry "i j n" maps scan j into scan
    i's frame, so source = Hokuyo_j, target = Hokuyo_i. Thresholds 0.3 m / 2 deg.
    """

    def __init__(self, root: str | os.PathLike, scenes: Iterable[str] | str | None = None) -> None:
        self.root = require_dir(Path(root), "ETH root")
        wanted = as_list(scenes) or sorted(d.name for d in self.root.iterdir() if (d / "gt.log").is_file())
        if not wanted:
            raise InputFileError(f"{self.root}: no scene folder with a gt.log")
        pairs = []
        for scene in wanted:
            scene_dir = require_dir(self.root / scene, "ETH scene")
            for (i, j, n), T in read_log(scene_dir / "gt.log", 4):
                pairs.append(Pair(
                    case_id=f"{scene}/{j}_{i}",
                    domain="eth",
                    source=scene_dir / f"Hokuyo_{j}.ply",
                    target=scene_dir / f"Hokuyo_{i}.ply",
                    T_target_source_gt=T,
                    thresholds=THRESHOLDS["eth"],
                    meta={"scene": scene, "i": i, "j": j, "num_fragments": n},
                ))
        super().__init__(pairs)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root)}
