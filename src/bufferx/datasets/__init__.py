"""Datasets: the pairs a benchmark, a batch run or a training run reads, shared by all three.

A dataset is anything with ``__len__`` and ``__getitem__ -> Pair``. Loaders list the pairs when
built (cheap: file names and ground-truth text only) and never read a cloud: ``Pair.source`` /
``Pair.target`` are paths or ``CloudFile`` references that ``load_cloud`` reads in the worker
that runs the pair. Each loader is registered by name (``get_dataset(name, root=...)``), so
plug-ins add their own with ``register_dataset``.

Frame convention everywhere: ``T_target_source_gt`` (4, 4) maps source points into the target frame.

This module: ``Pair``, ``CloudFile``, ``load_cloud``, the registry and the loaders' base
``ListDataset``. The rest, one room per job:

- ``pairs_csv``: the one reader of the shared pairs.csv format (and of the minimal ``source,target``
  CSVs ``bufferx register-many`` accepts); the ``pairs`` loader.
- ``results_csv``: the one reader / writer of resumable results CSVs (register-many, benchmark).
- ``thresholds``: the success thresholds per protocol family (docs/ALGORITHM.md section 10).
- ``trajectories``: Redwood / 3DMatch logs, KITTI poses and calibration, pair selection along a trajectory.
- the public layouts as published: ``threedmatch`` (3dmatch, 3dlomatch), ``kitti``, ``eth``,
  ``modelnet`` (modelnet40), ``lidar`` (lidar, tiers, kaist, mit, oxford, wod).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import ConfigError, InputFileError
from ..io import read_points
from .results_csv import ResultsCsv, ResultsJournal
from .thresholds import THRESHOLDS, domain_thresholds, explicit_thresholds, pair_thresholds
from .trajectories import distance_range_pairs, fcgf_pairs, parse_kitti_calib, read_kitti_poses, read_log

__all__ = [
    "PAIRS_COLUMNS",
    "THRESHOLDS",
    "CloudFile",
    "ListDataset",
    "Pair",
    "PairRow",
    "PairsCsv",
    "ResultsCsv",
    "ResultsJournal",
    "dataset_names",
    "distance_range_pairs",
    "domain_thresholds",
    "euler_pose",
    "explicit_thresholds",
    "fcgf_pairs",
    "get_dataset",
    "load_cloud",
    "pair_thresholds",
    "parse_kitti_calib",
    "read_kitti_poses",
    "read_log",
    "read_pairs_csv",
    "register_dataset",
    # the loaders, registered as named in their modules
    "Eth",
    "Kaist",
    "Kitti",
    "LidarSequence",
    "Mit",
    "ModelNet40",
    "Oxford",
    "ThreeDLoMatch",
    "ThreeDMatch",
    "Tiers",
    "Wod",
]


# --------------------------------------------------------------------------- #
# pairs and lazy clouds
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class CloudFile:
    """A cloud on disk, read only when needed.

    ``columns``: for ``.bin`` files, float32 values per point (4 = KITTI x, y, z,
    reflectance; 3 = x, y, z as in the processed WOD layout); None = the reader's
    default. ``transform`` (4, 4): applied after reading (ModelNet object layout,
    where the target is the source moved by a generated transform).
    """

    path: Path
    columns: int | None = None
    transform: np.ndarray | None = None

    def load(self) -> np.ndarray:
        """-> (N, 3) float64."""
        points = read_points(self.path) if self.columns is None else read_points(self.path, bin_columns=self.columns)
        if self.transform is not None:
            points = points @ self.transform[:3, :3].T + self.transform[:3, 3]
        return points


@dataclass(frozen=True)
class Pair:
    """One registration case: map ``source`` into ``target``'s frame.

    ``source`` / ``target``: (N, 3) array, path or ``CloudFile``.
    ``T_target_source_gt``: (4, 4) or None when no ground truth is known.
    ``thresholds``: (RTE metres, RRE degrees) for success.
    """

    case_id: str
    domain: str
    source: Any
    target: Any
    T_target_source_gt: np.ndarray | None
    thresholds: tuple[float, float]
    meta: dict[str, Any] = field(default_factory=dict)


def load_cloud(cloud: Any) -> np.ndarray:
    """Array, path or ``CloudFile`` -> (N, 3) float64 points."""
    if isinstance(cloud, CloudFile):
        return cloud.load()
    if isinstance(cloud, (str, os.PathLike)):
        return read_points(cloud)
    # a copy: arrays shipped to a worker may arrive read-only (Ray) and methods may write into theirs
    return np.array(np.asarray(cloud)[:, :3], dtype=np.float64, order="C", copy=True)


# --------------------------------------------------------------------------- #
# registry
# --------------------------------------------------------------------------- #
_DATASETS: dict[str, Callable[..., Any]] = {}


def register_dataset(name: str) -> Callable:
    """Class decorator: make a loader available as ``get_dataset(name, ...)``."""

    def decorate(cls):
        _DATASETS[name] = cls
        cls.registered_name = name
        return cls

    return decorate


def get_dataset(name: str, **kwargs: Any):
    """Build the loader registered as ``name`` with its keyword arguments (``root=...`` first of all)."""
    try:
        cls = _DATASETS[name]
    except KeyError:
        raise ConfigError(f"unknown dataset {name!r}; choose from {', '.join(dataset_names())}") from None
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"dataset {name!r}: bad parameters {sorted(kwargs)}: {exc}") from None


def dataset_names() -> list[str]:
    return sorted(_DATASETS)


class ListDataset:
    """Common body: a list of ``Pair`` built by ``__init__``."""

    registered_name = ""

    def __init__(self, pairs: list[Pair]) -> None:
        ids = [p.case_id for p in pairs]
        if len(set(ids)) != len(ids):
            repeated = sorted({i for i in ids if ids.count(i) > 1})[:5]
            raise InputFileError(f"{self.registered_name}: case ids are not unique: {repeated}")
        self._pairs = pairs

    def __len__(self) -> int:
        return len(self._pairs)

    def __getitem__(self, index: int) -> Pair:
        return self._pairs[index]

    def describe(self) -> dict[str, Any]:
        """What the results folder's config records about this dataset."""
        return {"name": self.registered_name, "pairs": len(self)}


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise InputFileError(f"{path}: {what} folder not found")
    return path


def as_list(value: Any) -> list[Any] | None:
    """None, "a,b", or an iterable -> list (None kept)."""
    if value is None:
        return None
    if isinstance(value, (str, int)):
        return [v.strip() for v in str(value).split(",") if v.strip()]
    return list(value)


# The loaders register themselves when imported, and they import the names above: hence last.
from .pairs_csv import PAIRS_COLUMNS, PairRow, PairsCsv, read_pairs_csv  # noqa: E402
from .eth import Eth  # noqa: E402
from .kitti import Kitti  # noqa: E402
from .lidar import Kaist, LidarSequence, Mit, Oxford, Tiers, Wod  # noqa: E402
from .modelnet import ModelNet40, euler_pose  # noqa: E402
from .threedmatch import ThreeDLoMatch, ThreeDMatch  # noqa: E402
