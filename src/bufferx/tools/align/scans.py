"""The scans of an alignment: names, where each one comes from, loading on demand.

A scan is a file path (any format ``bufferx.io.read_points`` reads), an in-memory cloud (array,
tensor, open3d cloud) or a message of a ROS bag (``BAG:TOPIC@INDEX``). Every scan is validated once
(``bufferx.inputs.as_points``) into an (N, 3) float64 read-only array; the registrations get that
array, so the feature cache's fingerprint of a scan is the same in every pair it is in.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ...errors import InputFileError

__all__ = ["ScanRef", "ScanStore", "scan_refs"]


@dataclass(frozen=True)
class ScanRef:
    """Where one scan comes from: ``path`` (a file), ``array`` (in memory) or ``bag`` (path, topic, index)."""

    name: str
    path: str | None = None
    array: Any = None
    bag: tuple[str, str, int] | None = None
    stamp: float | None = None  # seconds (bag messages: the bag's receive time)


def scan_refs(scans: Sequence[Any], *, topic: str | None = None, every: int = 1,
              names: Sequence[str] | None = None) -> list[ScanRef]:
    """Scans as given (paths, arrays, ...; a bag path with ``topic`` expands to its messages) -> ScanRefs."""
    from ...io.rosbag import bag_scans, is_bag, scan_name

    refs: list[ScanRef] = []
    for k, scan in enumerate(scans):
        if isinstance(scan, ScanRef):
            refs.append(scan)
        elif isinstance(scan, (str, os.PathLike)) and is_bag(scan):
            if not topic:
                raise InputFileError(f"{scan}: a ROS bag needs --topic (the PointCloud2 topic to read)")
            for index, stamp in bag_scans(scan, topic, every=every):
                refs.append(ScanRef(scan_name(scan, topic, index), bag=(str(scan), topic, index), stamp=stamp * 1e-9))
        elif isinstance(scan, (str, os.PathLike)):
            refs.append(ScanRef(str(scan), path=str(scan)))
        else:
            refs.append(ScanRef(f"scan_{k:03d}", array=scan))
    if names is not None:
        if len(names) != len(refs):
            raise InputFileError(f"align: {len(names)} names for {len(refs)} scans")
        refs = [ScanRef(str(n), r.path, r.array, r.bag, r.stamp) for n, r in zip(names, refs)]
    seen: dict[str, int] = {}
    for k, ref in enumerate(refs):
        if ref.name in seen:
            raise InputFileError(f"align: scan {ref.name!r} is given twice (scans {seen[ref.name]} and {k})")
        seen[ref.name] = k
    if len(refs) < 2:
        raise InputFileError(f"align needs at least 2 scans, got {len(refs)}")
    return refs


class ScanStore:
    """Validated scans, loaded on demand and kept in a least-recently-used cache of ``max_loaded``.

    In-memory scans are validated once and always kept (they are in memory anyway).
    """

    def __init__(self, refs: Sequence[ScanRef], max_loaded: int = 8) -> None:
        self.refs = list(refs)
        self.max_loaded = max(1, int(max_loaded))
        self._loaded: OrderedDict[int, np.ndarray] = OrderedDict()
        self._pinned: dict[int, np.ndarray] = {}
        self.loads = 0

    def __len__(self) -> int:
        return len(self.refs)

    def load(self, i: int) -> np.ndarray:
        if i in self._pinned:
            return self._pinned[i]
        if i in self._loaded:
            self._loaded.move_to_end(i)
            return self._loaded[i]
        points = self._read(self.refs[i])
        self.loads += 1
        if self.refs[i].array is not None:
            self._pinned[i] = points
        else:
            self._loaded[i] = points
            while len(self._loaded) > self.max_loaded:
                self._loaded.popitem(last=False)
        return points

    def preload_bag(self, indices: Sequence[int]) -> None:
        """Read the bag messages of ``indices`` in one pass per bag (decoding one message at a time is a pass each)."""
        from ...io.rosbag import read_bag_scans

        by_bag: dict[tuple[str, str], list[int]] = {}
        for i in indices:
            ref = self.refs[i]
            if ref.bag is not None and i not in self._pinned:
                by_bag.setdefault(ref.bag[:2], []).append(i)
        for (path, topic), ids in by_bag.items():
            clouds = read_bag_scans(path, topic, [self.refs[i].bag[2] for i in ids])
            for i in ids:
                self._pinned[i] = _validated(clouds[self.refs[i].bag[2]], self.refs[i].name)
                self.loads += 1

    @staticmethod
    def _read(ref: ScanRef) -> np.ndarray:
        if ref.path is not None:
            return _validated(Path(ref.path), ref.name)
        if ref.bag is not None:
            from ...io.rosbag import read_bag_scan

            return _validated(read_bag_scan(*ref.bag), ref.name)
        return _validated(ref.array, ref.name)


def _validated(obj: Any, name: str) -> np.ndarray:
    from ...inputs import as_points

    points = np.ascontiguousarray(as_points(obj, name=f"scan {name}").points)
    points.setflags(write=False)
    return points
