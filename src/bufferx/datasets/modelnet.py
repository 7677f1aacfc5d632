"""ModelNet40 registration pairs: processed pair folders with a ``gt.log``, or BUFFER-X's object
layout ``<category>/<name>.ply`` with poses drawn as RPMNet / BUFFER-X draw them (``euler_pose``)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from ..errors import ConfigError, InputFileError
from ..geometry import invert_transform, make_transform
from . import CloudFile, ListDataset, Pair, as_list, register_dataset, require_dir
from .thresholds import THRESHOLDS
from .trajectories import read_log


_CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".xyz", ".txt", ".bin")


def _find_cloud(folder: Path, stem: str) -> Path:
    for suffix in _CLOUD_SUFFIXES:
        candidate = folder / f"{stem}{suffix}"
        if candidate.is_file():
            return candidate
    raise InputFileError(f"{folder}: no {stem}.* cloud ({', '.join(_CLOUD_SUFFIXES)})")


def euler_pose(rng: np.random.Generator, rot_mag_deg: float, trans_mag: float) -> np.ndarray:
    """Random pose as RPMNet / BUFFER-X generate ModelNet test transforms -> (4, 4).

    Angles about x, y, z uniform in [0, rot_mag_deg), R = Rx Ry Rz; translation
    uniform in [-trans_mag, trans_mag]^3.
    """
    ax, ay, az = np.radians(rng.uniform(size=3) * rot_mag_deg)
    cx, cy, cz = np.cos([ax, ay, az])
    sx, sy, sz = np.sin([ax, ay, az])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return make_transform(Rx @ Ry @ Rz, rng.uniform(-trans_mag, trans_mag, 3))


@register_dataset("modelnet40")
class ModelNet40(ListDataset):
    """ModelNet40 registration pairs, in one of two layouts (``layout="auto"`` picks by ``root/gt.log``).

    ``pairs``: processed pairs, one folder per pair holding ``source.*`` and
    ``target.*``, and ``root/gt.log`` in the Redwood format with one entry per
    pair folder in sorted order whose 4x4 is T_target_source (the header numbers
    are kept in meta).
    ``objects``: BUFFER-X's layout, ``root/<category>/<name>.ply`` (optionally only
    ``categories``); each object is registered to a copy of itself moved by a pose
    drawn as BUFFER-X does (``euler_pose``: 45 deg per axis, 0.5 translation) from
    a generator seeded with ``seed`` (the target is the moved copy; BUFFER-X's
    default "clean" mode, no noise, no crop).
    Thresholds 0.1 / 15 deg.
    """

    def __init__(self, root: str | os.PathLike, layout: str = "auto", seed: int = 0,
                 categories: Iterable[str] | str | None = None,
                 rot_mag_deg: float = 45.0, trans_mag: float = 0.5) -> None:
        self.root = require_dir(Path(root), "ModelNet40 root")
        if layout == "auto":
            layout = "pairs" if (self.root / "gt.log").is_file() else "objects"
        if layout not in ("pairs", "objects"):
            raise ConfigError(f"modelnet40 layout must be auto, pairs or objects, got {layout!r}")
        self.layout = layout
        if layout == "pairs":
            pairs = self._processed_pairs()
        else:
            pairs = self._object_pairs(np.random.default_rng(seed), as_list(categories), rot_mag_deg, trans_mag)
        super().__init__(pairs)

    def _processed_pairs(self) -> list[Pair]:
        folders = sorted(d for d in self.root.iterdir() if d.is_dir())
        entries = read_log(self.root / "gt.log", 4)
        if len(entries) != len(folders):
            raise InputFileError(f"{self.root / 'gt.log'}: {len(entries)} entries for {len(folders)} pair folders")
        return [Pair(case_id=folder.name, domain="modelnet40",
                     source=_find_cloud(folder, "source"), target=_find_cloud(folder, "target"),
                     T_target_source_gt=T, thresholds=THRESHOLDS["modelnet"], meta={"log_header": list(key)})
                for folder, (key, T) in zip(folders, entries)]

    def _object_pairs(self, rng, categories, rot_mag_deg, trans_mag) -> list[Pair]:
        files = sorted(p for p in self.root.glob("*/*.ply") if categories is None or p.parent.name in categories)
        if not files:
            raise InputFileError(f"{self.root}: no <category>/<name>.ply objects")
        pairs = []
        for path in files:
            T_target_source = invert_transform(euler_pose(rng, rot_mag_deg, trans_mag))
            pairs.append(Pair(case_id=f"{path.parent.name}/{path.stem}", domain="modelnet40",
                              source=path, target=CloudFile(path, transform=T_target_source),
                              T_target_source_gt=T_target_source, thresholds=THRESHOLDS["modelnet"],
                              meta={"category": path.parent.name}))
        return pairs

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root), "layout": self.layout}
