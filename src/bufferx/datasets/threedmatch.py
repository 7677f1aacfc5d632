"""3DMatch / 3DLoMatch as published: ``<scene>/cloud_bin_<k>.ply`` fragments with the ``gt.log``
(and ``gt.info``) of the official benchmark or of Predator's low-overlap split."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

from ..errors import InputFileError
from . import ListDataset, Pair, as_list, register_dataset, require_dir
from .thresholds import THRESHOLDS
from .trajectories import read_log


@register_dataset("3dmatch")
class ThreeDMatch(ListDataset):
    """3DMatch geometric registration benchmark: ``<scene>/cloud_bin_<k>.ply`` + ``gt.log`` (+ ``gt.info``).

    A gt.log entry "i j n" + 4x4 maps fragment j into fragment i's frame, so
    source = cloud_bin_j, target = cloud_bin_i. Fragments are looked up in
    ``root/<scene>`` or ``root/fragments/<scene>`` (the BUFFER / Predator test
    folder); the ground truth in ``gt_root/<scene>`` when given, else
    ``root/<scene>-evaluation`` (the official download), ``root/<scene>``,
    ``root/gt_result/<scene>``. ``gt.info`` (6x6 information matrices, same
    headers) enables the official RMSE recall; its entries go into ``meta["info"]``.
    """

    DOMAIN = "3dmatch"
    GT_FOLDERS = ("{scene}-evaluation", "{scene}", "gt_result/{scene}")

    def __init__(self, root: str | os.PathLike, gt_root: str | os.PathLike | None = None,
                 scenes: Iterable[str] | str | None = None) -> None:
        self.root = require_dir(Path(root), f"{self.DOMAIN} root")
        self.gt_root = None if gt_root is None else require_dir(Path(gt_root), f"{self.DOMAIN} ground-truth")
        wanted = as_list(scenes) or self._discover_scenes()
        if not wanted:
            raise InputFileError(f"{self.root}: no scene folder holding cloud_bin_*.ply fragments")
        pairs: list[Pair] = []
        for scene in wanted:
            pairs.extend(self._scene_pairs(scene))
        super().__init__(pairs)

    def _discover_scenes(self) -> list[str]:
        found = set()
        for base in (self.root, self.root / "fragments"):
            if base.is_dir():
                found.update(d.name for d in base.iterdir()
                             if d.is_dir() and not d.name.endswith("-evaluation") and any(d.glob("cloud_bin_*.ply")))
        return sorted(found)

    def _fragment_dir(self, scene: str) -> Path:
        for candidate in (self.root / scene, self.root / "fragments" / scene):
            if any(candidate.glob("cloud_bin_*.ply")):
                return candidate
        raise InputFileError(f"{self.root}: no fragments cloud_bin_*.ply for scene {scene!r}")

    def _gt_dir(self, scene: str) -> Path:
        candidates = [self.gt_root / scene] if self.gt_root is not None else []
        candidates += [self.root / pattern.format(scene=scene) for pattern in self.GT_FOLDERS]
        for candidate in candidates:
            if (candidate / "gt.log").is_file():
                return candidate
        raise InputFileError(f"{self.root}: no gt.log for scene {scene!r}; looked in "
                             f"{', '.join(str(c) for c in candidates)}")

    def _scene_pairs(self, scene: str) -> list[Pair]:
        fragments, gt_dir = self._fragment_dir(scene), self._gt_dir(scene)
        info_path = gt_dir / "gt.info"
        info = {key[:2]: m for key, m in read_log(info_path, 6)} if info_path.is_file() else {}
        pairs = []
        for (i, j, n), T in read_log(gt_dir / "gt.log", 4):
            pairs.append(Pair(
                case_id=f"{scene}/{j}_{i}",
                domain=self.DOMAIN,
                source=fragments / f"cloud_bin_{j}.ply",
                target=fragments / f"cloud_bin_{i}.ply",
                T_target_source_gt=T,
                thresholds=THRESHOLDS["rgbd"],
                meta={"scene": scene, "i": i, "j": j, "num_fragments": n, "info": info.get((i, j))},
            ))
        return pairs

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root),
                "gt_root": None if self.gt_root is None else str(self.gt_root)}


@register_dataset("3dlomatch")
class ThreeDLoMatch(ThreeDMatch):
    """3DLoMatch: the 3DMatch fragments with the low-overlap gt.log / gt.info (Predator's benchmark files).

    Same layout; its own ground truth is looked up in ``gt_root/<scene>``, else
    ``root/3DLoMatch/<scene>`` (the BUFFER / Predator test folder), else as 3DMatch.
    """

    DOMAIN = "3dlomatch"
    GT_FOLDERS = ("3DLoMatch/{scene}", "{scene}-evaluation", "{scene}")
