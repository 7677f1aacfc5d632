"""Dataset loaders for the benchmark, each registered by name, reading the public layouts as published.

A dataset is anything with ``__len__`` and ``__getitem__ -> Pair``. Loaders list
the pairs when built (cheap: file names and ground-truth text only) and never
read a cloud: ``Pair.source`` / ``Pair.target`` are paths or ``CloudFile``
references that ``load_cloud`` reads in the worker that runs the pair.

Frame convention everywhere: ``T_target_source_gt`` (4, 4) maps source points
into the target frame.

Success thresholds (RTE metres, RRE degrees) live with the loaders, following the
protocol of ALGORITHM.md section 10: RGB-D 0.3 m / 15 deg, ModelNet 0.1 m / 15 deg,
LiDAR 2 m / 5 deg, ETH 0.3 m / 2 deg.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ..errors import ConfigError, InputFileError
from ..geometry import invert_transform, make_transform
from ..io import parse_transform_text

__all__ = [
    "CloudFile",
    "Pair",
    "THRESHOLDS",
    "dataset_names",
    "fcgf_pairs",
    "distance_range_pairs",
    "get_dataset",
    "load_cloud",
    "parse_kitti_calib",
    "read_kitti_poses",
    "read_log",
    "register_dataset",
]

# (RTE metres, RRE degrees) per protocol family.
THRESHOLDS: dict[str, tuple[float, float]] = {
    "rgbd": (0.3, 15.0),
    "modelnet": (0.1, 15.0),
    "lidar": (2.0, 5.0),
    "eth": (0.3, 2.0),
}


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
        if self.columns is not None and self.path.suffix.lower() == ".bin":
            points = _read_float32_bin(self.path, self.columns)
        else:
            from ..io import read_points

            points = read_points(self.path)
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
        from ..io import read_points

        return read_points(cloud)
    # a copy: arrays shipped to a worker may arrive read-only (Ray) and methods may write into theirs
    return np.array(np.asarray(cloud)[:, :3], dtype=np.float64, order="C", copy=True)


def _read_float32_bin(path: Path, columns: int) -> np.ndarray:
    if not path.is_file():
        raise InputFileError(f"{path}: no such point-cloud file")
    size = path.stat().st_size
    if size == 0 or size % (4 * columns):
        raise InputFileError(f"{path}: size {size} bytes is not a positive multiple of {4 * columns}; "
                             f"expected float32 records of {columns} values per point")
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)[:, :3].astype(np.float64)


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


class _ListDataset:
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


def _require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise InputFileError(f"{path}: {what} folder not found")
    return path


def _as_list(value: Any) -> list[Any] | None:
    """None, "a,b", or an iterable -> list (None kept)."""
    if value is None:
        return None
    if isinstance(value, (str, int)):
        return [v.strip() for v in str(value).split(",") if v.strip()]
    return list(value)


# --------------------------------------------------------------------------- #
# text formats: Redwood / 3DMatch trajectory logs, KITTI poses and calibration
# --------------------------------------------------------------------------- #
def read_log(path: Path, dim: int) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """Redwood trajectory file (3DMatch ``gt.log`` with dim 4, ``gt.info`` with dim 6).

    Each entry: a line "i j n" (fragment indices and the fragment count) and then
    ``dim`` lines of ``dim`` numbers. Returns [((i, j, n), (dim, dim) matrix)].
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such trajectory file")
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(lines) % (dim + 1):
        raise InputFileError(f"{path}: {len(lines)} non-empty lines is not a multiple of {dim + 1} "
                             f"(a header 'i j n' and {dim} rows of {dim} numbers per entry)")
    entries = []
    for start in range(0, len(lines), dim + 1):
        header, rows = lines[start], lines[start + 1: start + 1 + dim]
        try:
            key = tuple(int(v) for v in header[:3])
            matrix = np.array([[float(v) for v in row[:dim]] for row in rows], dtype=np.float64)
        except ValueError:
            raise InputFileError(f"{path}: entry at line {start + 1} is not numeric") from None
        if len(key) != 3 or matrix.shape != (dim, dim):
            raise InputFileError(f"{path}: entry at line {start + 1} is not 'i j n' + {dim}x{dim} numbers")
        entries.append((key, matrix))
    return entries


def read_kitti_poses(path: Path) -> np.ndarray:
    """KITTI-style pose file: 12 numbers per line (row-major 3x4) -> (F, 4, 4) world_T_frame."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such pose file")
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputFileError(f"{path}: not a table of numbers: {exc}") from None
    if values.shape[1] != 12:
        raise InputFileError(f"{path}: {values.shape[1]} numbers per line; a KITTI pose line holds 12 (3x4)")
    poses = np.repeat(np.eye(4)[None], len(values), axis=0)
    poses[:, :3, :4] = values.reshape(-1, 3, 4)
    return poses


def parse_kitti_calib(path: Path) -> np.ndarray:
    """The ``Tr:`` line of a KITTI odometry ``calib.txt`` -> (4, 4) cam0_T_velodyne."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such calibration file")
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            numbers = rest.split()
            if len(numbers) != 12:
                raise InputFileError(f"{path}: the Tr line holds {len(numbers)} numbers, expected 12")
            T = np.eye(4)
            T[:3, :4] = np.array([float(v) for v in numbers]).reshape(3, 4)
            return T
    raise InputFileError(f"{path}: no 'Tr:' line (velodyne-to-camera calibration)")


# --------------------------------------------------------------------------- #
# pair selection along a trajectory
# --------------------------------------------------------------------------- #
def fcgf_pairs(positions: np.ndarray, frames: Sequence[int], min_distance: float, window: int = 100) -> list[tuple[int, int]]:
    """KITTI test pairs as FCGF / D3Feat / Predator / BUFFER-X choose them.

    Follows FCGF ``lib/data_loaders.py`` (KITTINMPairDataset), itself after
    3DFeatNet ``process_kitti_data.m``: from frame ``curr``, look at the next
    ``window`` frames for the first one farther than ``min_distance``; the pair is
    (curr, that frame - 1), i.e. the last frame still within ``min_distance``; then
    continue from the frame after the pair, so no frame is used twice. Frames whose
    window holds no far frame are skipped.

    positions: (F, 3) sensor positions indexed by frame number; frames: the frame
    numbers that have a scan. Returns [(source frame, target frame)].
    """
    available = set(int(f) for f in frames)
    pairs: list[tuple[int, int]] = []
    if not available:
        return pairs
    curr = min(available)
    while curr in available:
        distances = np.linalg.norm(positions[curr: curr + window] - positions[curr], axis=1)
        far = np.flatnonzero(distances > min_distance)
        if len(far) == 0:
            curr += 1
            continue
        nxt = curr + int(far[0]) - 1
        if nxt > curr and nxt in available:
            pairs.append((curr, nxt))
            curr = nxt + 1
        else:
            # FCGF would pair a frame with itself (nxt == curr) or loop forever on a
            # missing partner; neither happens on KITTI, and here the frame is skipped.
            curr += 1
    return pairs


def distance_range_pairs(
    positions: np.ndarray, frames: Sequence[int], min_distance: float, max_distance: float, window: int = 100
) -> list[tuple[int, int]]:
    """Pairs whose sensor positions lie between ``min_distance`` and ``max_distance`` apart.

    From frame ``curr``: the first later frame (within ``window`` frames) whose
    distance is in [min_distance, max_distance] is its partner; continue after the
    partner (no frame reused). positions: (F, 3) indexed by frame number.
    """
    ordered = sorted(int(f) for f in frames)
    pairs: list[tuple[int, int]] = []
    k = 0
    while k < len(ordered):
        curr = ordered[k]
        partner_index = None
        for m in range(k + 1, len(ordered)):
            if ordered[m] - curr > window:
                break
            d = float(np.linalg.norm(positions[ordered[m]] - positions[curr]))
            if min_distance <= d <= max_distance:
                partner_index = m
                break
        if partner_index is None:
            k += 1
            continue
        pairs.append((curr, ordered[partner_index]))
        k = partner_index + 1
    return pairs


# --------------------------------------------------------------------------- #
# generic CSV of pairs (../shared/data/pairs.csv)
# --------------------------------------------------------------------------- #
PAIRS_COLUMNS = ("case_id", "domain", "source", "target", "T_target_source",
                 "gt_kind", "success_rte", "success_rre_deg", "note")


def _domain_thresholds(domain: str) -> tuple[float, float] | None:
    """Protocol thresholds guessed from a domain name; None when it names no known family."""
    d = domain.lower()
    for keys, family in ((("modelnet",), "modelnet"), (("eth",), "eth"),
                         (("lidar", "kitti", "wod", "kaist", "mit", "oxford", "tiers"), "lidar"),
                         (("rgbd", "3dmatch", "3dlomatch", "scannet"), "rgbd")):
        if any(k in d for k in keys):
            return THRESHOLDS[family]
    return None


@register_dataset("pairs")
class PairsCsv(_ListDataset):
    """A CSV of file pairs: ``case_id,domain,source,target,T_target_source,gt_kind,success_rte,success_rre_deg,note``.

    ``T_target_source``: 16 numbers, row-major (empty = no ground truth); paths
    relative to the CSV's folder or absolute; thresholds per row (empty = the
    protocol value for the domain).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_file():
            raise InputFileError(f"{self.root}: pairs CSV not found")
        with self.root.open(newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in ("case_id", "domain", "source", "target", "T_target_source")
                       if c not in (reader.fieldnames or [])]
            if missing:
                raise InputFileError(f"{self.root}: missing columns {missing}; expected {', '.join(PAIRS_COLUMNS)}")
            rows = list(reader)
        super().__init__([self._pair(row, line) for line, row in enumerate(rows, start=2)])

    def _pair(self, row: dict[str, str], line: int) -> Pair:
        where = f"{self.root}: line {line} ({row.get('case_id', '')!r})"
        base = self.root.parent
        source, target = (Path(row[k]) if Path(row[k]).is_absolute() else base / row[k] for k in ("source", "target"))
        return Pair(
            case_id=row["case_id"],
            domain=row["domain"],
            source=source,
            target=target,
            T_target_source_gt=parse_transform_text(row["T_target_source"], where),
            thresholds=_row_thresholds(row, where),
            meta={"gt_kind": row.get("gt_kind", ""), "note": row.get("note", ""), "line": line},
        )

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "root": str(self.root)}


def explicit_thresholds(row: dict[str, str], where: str) -> tuple[float, float] | None:
    """A pairs.csv row's own (success_rte, success_rre_deg), or None when either cell is empty."""
    rte, rre = (row.get("success_rte") or "").strip(), (row.get("success_rre_deg") or "").strip()
    if not (rte and rre):
        return None
    try:
        return float(rte), float(rre)
    except ValueError:
        raise InputFileError(f"{where}: success thresholds {rte!r}, {rre!r} are not numbers") from None


def _row_thresholds(row: dict[str, str], where: str) -> tuple[float, float]:
    explicit = explicit_thresholds(row, where)
    if explicit is not None:
        return explicit
    guess = _domain_thresholds(row["domain"])
    if guess is None:
        raise InputFileError(f"{where}: no success_rte / success_rre_deg and domain {row['domain']!r} "
                             "names no known protocol (rgbd, lidar, modelnet, eth)")
    return guess


# --------------------------------------------------------------------------- #
# 3DMatch / 3DLoMatch
# --------------------------------------------------------------------------- #
@register_dataset("3dmatch")
class ThreeDMatch(_ListDataset):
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
        self.root = _require_dir(Path(root), f"{self.DOMAIN} root")
        self.gt_root = None if gt_root is None else _require_dir(Path(gt_root), f"{self.DOMAIN} ground-truth")
        wanted = _as_list(scenes) or self._discover_scenes()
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


# --------------------------------------------------------------------------- #
# KITTI odometry
# --------------------------------------------------------------------------- #
# FCGF drops this test pair because its ground truth is wrong ("pair (8, 15, 58) is wrong").
_KITTI_BAD_PAIRS = {(8, 15, 58)}


@register_dataset("kitti")
class Kitti(_ListDataset):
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
        self.root = _require_dir(Path(root), "KITTI odometry root")
        self.sequences = [int(s) for s in _as_list(sequences)]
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
        seq_dir = _require_dir(self.root / "sequences" / f"{seq:02d}", f"KITTI sequence {seq:02d}")
        velodyne = _require_dir(seq_dir / "velodyne", f"KITTI sequence {seq:02d} velodyne")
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


# --------------------------------------------------------------------------- #
# ETH (the 3DSmoothNet / Perfect Match test set)
# --------------------------------------------------------------------------- #
@register_dataset("eth")
class Eth(_ListDataset):
    """ETH laser scans as the 3DSmoothNet (Perfect Match) test set publishes them.

    ``root/<scene>/Hokuyo_<k>.ply`` + ``root/<scene>/gt.log`` for the scenes
    gazebo_summer, gazebo_winter, wood_autmn (sic), wood_summer (any folder with a
    gt.log is taken). gt.log follows 3DMatch: entry "i j n" maps scan j into scan
    i's frame, so source = Hokuyo_j, target = Hokuyo_i. Thresholds 0.3 m / 2 deg.
    """

    def __init__(self, root: str | os.PathLike, scenes: Iterable[str] | str | None = None) -> None:
        self.root = _require_dir(Path(root), "ETH root")
        wanted = _as_list(scenes) or sorted(d.name for d in self.root.iterdir() if (d / "gt.log").is_file())
        if not wanted:
            raise InputFileError(f"{self.root}: no scene folder with a gt.log")
        pairs = []
        for scene in wanted:
            scene_dir = _require_dir(self.root / scene, "ETH scene")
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


# --------------------------------------------------------------------------- #
# ModelNet40
# --------------------------------------------------------------------------- #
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
class ModelNet40(_ListDataset):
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
        self.root = _require_dir(Path(root), "ModelNet40 root")
        if layout == "auto":
            layout = "pairs" if (self.root / "gt.log").is_file() else "objects"
        if layout not in ("pairs", "objects"):
            raise ConfigError(f"modelnet40 layout must be auto, pairs or objects, got {layout!r}")
        self.layout = layout
        if layout == "pairs":
            pairs = self._processed_pairs()
        else:
            pairs = self._object_pairs(np.random.default_rng(seed), _as_list(categories), rot_mag_deg, trans_mag)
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


# --------------------------------------------------------------------------- #
# generic LiDAR sequences (TIERS, KAIST, MIT, Oxford, WOD as BUFFER-X publishes them)
# --------------------------------------------------------------------------- #
_SCAN_FOLDERS = ("scans", "velodyne")
_POSE_FILES = ("poses_kitti.txt", "poses.txt")
_SCAN_SUFFIXES = (".pcd", ".bin", ".ply")


@register_dataset("lidar")
class LidarSequence(_ListDataset):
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
        self.root = _require_dir(Path(root), f"{self.DOMAIN} root")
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
@register_dataset("tiers")
class Tiers(LidarSequence):
    DOMAIN = "tiers"
    DEFAULTS = {"selection": "fcgf", "min_distance": 2.0}


@register_dataset("kaist")
class Kaist(LidarSequence):
    DOMAIN = "kaist"
    DEFAULTS = {"selection": "fcgf", "min_distance": 10.0}


@register_dataset("mit")
class Mit(LidarSequence):
    DOMAIN = "mit"
    DEFAULTS = {"selection": "fcgf", "min_distance": 10.0}


@register_dataset("oxford")
class Oxford(LidarSequence):
    DOMAIN = "oxford"
    DEFAULTS = {"selection": "fcgf", "min_distance": 5.0}


@register_dataset("wod")
class Wod(LidarSequence):
    DOMAIN = "wod"
    DEFAULTS = {"selection": "fcgf", "min_distance": 10.0}
