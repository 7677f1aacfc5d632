"""Training samples: positive patch pairs with yaw labels, cut from scan pairs with known pose.

A sample is one keypoint correspondence: the source patch and the target patch,
binned exactly as inference bins them, and the yaw label (in azimuth bins) that
takes the source patch's local frame to the target's. Samples are cached as
float16 shards so training never re-simulates.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from scipy.spatial import cKDTree

from .. import patches
from ..patches import NUM_AZIMUTH, NUM_CELLS, SAMPLES_PER_CELL
from ..bootstrap import analyse_shape, choose_mode, run_bootstrap
from ..config import BootstrapConfig
from ..geometry import random_rotation, rotation_z
from ..io import atomic_write

SCALES = ("global", "middle", "local")


@dataclass(frozen=True)
class ScanPair:
    """Two overlapping clouds, each in its own sensor frame, and the exact pose between them."""

    source: np.ndarray  # (N, 3)
    target: np.ndarray  # (M, 3)
    T_target_source: np.ndarray  # (4, 4)
    name: str = ""


@dataclass(frozen=True)
class SampleConfig:
    keypoints_per_pair: int = 96  # positive pairs kept per scan pair (reference: up to 512)
    match_radius_voxels: float = 3.0  # a mapped source keypoint needs a target point this close (LiDAR rings are sparse)
    radius_jitter: tuple[float, float] = (2.0 / 3.0, 4.0 / 3.0)  # paper's patch-radius augmentation
    point_noise_voxels: float = 0.25  # uniform noise added to both clouds, in voxels
    points_per_patch: int = 512


def yaw_label(frame_source: np.ndarray, frame_target: np.ndarray, R_target_source: np.ndarray) -> np.ndarray:
    """Yaw index (K,) in [0, NUM_AZIMUTH) taking source local frames to target local frames.

    With x_local = A (x - keypoint) / r, the target patch is (A_q R A_p^T) times the
    source patch; when the local z axes agree this is Rz(theta), and theta is the
    counter-clockwise angle of the carried x axis, in azimuth bins (18 degrees).
    frame_*: (K, 3, 3); R_target_source: (3, 3).
    """
    M = frame_target @ R_target_source[None] @ np.transpose(frame_source, (0, 2, 1))
    theta = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    bins = float(NUM_AZIMUTH)
    return np.mod(theta / (2 * np.pi / bins), bins)


def _random_rotation_for_mode(mode: str, rng: np.random.Generator) -> np.ndarray:
    """Full SO(3) for LRF data, yaw only for gravity-aligned data (docs/ALGORITHM.md section 9)."""
    if mode == "lrf":
        return random_rotation(rng)
    return rotation_z(rng.uniform(0, 2 * np.pi))


def extract_samples(
    pair: ScanPair,
    rng: np.random.Generator,
    sample_cfg: SampleConfig = SampleConfig(),
    bootstrap_cfg: BootstrapConfig = BootstrapConfig(radius_queries=500),
) -> dict[str, torch.Tensor] | None:
    """Positive patch pairs of one scan pair, binned like inference. None if too few.

    Returns tensors: source/target (K, 3, 420, 10) float16, yaw (K,) float32,
    target_keypoints (K, 3) float32 (in metres of the working frame, for the
    safe-radius negative exclusion), voxel (K,), gravity (K,) bool.
    """
    # the pair's mode decides the augmentation: full SO(3) for LRF data, yaw only for gravity data
    mode = choose_mode(
        analyse_shape(pair.source, bootstrap_cfg.sample_ratio, rng, name="source"),
        analyse_shape(pair.target, bootstrap_cfg.sample_ratio, rng, name="target"),
        bootstrap_cfg,
    )
    R_aug = _random_rotation_for_mode(mode, rng)
    target = pair.target @ R_aug.T
    T = pair.T_target_source.copy()
    T[:3, :3], T[:3, 3] = R_aug @ T[:3, :3], R_aug @ T[:3, 3]

    offset = target.mean(axis=0)
    boot = run_bootstrap(pair.source - offset, target - offset, bootstrap_cfg, rng)
    noise = sample_cfg.point_noise_voxels * boot.voxel_size
    source = pair.source + rng.uniform(-noise, noise, pair.source.shape)
    target = target + rng.uniform(-noise, noise, target.shape)
    # noise after downsampling would be averaged away; before it, it changes the voxel centroids like real noise does
    from ..sampling import voxel_downsample

    src_down = voxel_downsample(source - offset, boot.voxel_size)
    tgt_down = voxel_downsample(target - offset, boot.voxel_size)
    origin = -offset
    # express GT in the working frame: x_t - o = R (x_s - o) + t + R o - o
    R = T[:3, :3]
    t_work = T[:3, 3] + R @ offset - offset

    # keypoints on the source, mapped by GT, matched to the nearest target point
    from ..sampling import farthest_point_sampling

    candidates = src_down[farthest_point_sampling(src_down, 4 * sample_cfg.keypoints_per_pair, rng)]
    mapped = candidates @ R.T + t_work
    dist, nearest = cKDTree(tgt_down).query(mapped, k=1)
    ok = dist < sample_cfg.match_radius_voxels * boot.voxel_size
    if ok.sum() < 8:
        return None
    chosen = rng.permutation(np.flatnonzero(ok))[: sample_cfg.keypoints_per_pair]
    kp_src, kp_tgt = candidates[chosen], tgt_down[nearest[chosen]]

    # one random scale per sample; one jittered radius per scale, the same for both sides
    scale_of_sample = rng.integers(0, len(SCALES), len(chosen))
    jitter = rng.uniform(*sample_cfg.radius_jitter, len(SCALES))
    P = sample_cfg.points_per_patch
    binned_src = torch.zeros((len(chosen), 3, NUM_CELLS, SAMPLES_PER_CELL))
    binned_tgt = torch.zeros((len(chosen), 3, NUM_CELLS, SAMPLES_PER_CELL))
    A_p, A_q = np.zeros((len(chosen), 3, 3)), np.zeros((len(chosen), 3, 3))
    for s, scale in enumerate(SCALES):
        sel = np.flatnonzero(scale_of_sample == s)
        if len(sel) == 0:
            continue
        radius = float(boot.radii[scale] * jitter[s])
        for kp, down, binned, frames in ((kp_src[sel], src_down, binned_src, A_p), (kp_tgt[sel], tgt_down, binned_tgt, A_q)):
            built = patches.build_patch_tensor(down, kp, radius, P, mode, origin, rng)
            binned[torch.from_numpy(sel)], frames[sel] = built.binned, built.frames
    return {
        "source": binned_src.half(),
        "target": binned_tgt.half(),
        "yaw": torch.from_numpy(yaw_label(A_p, A_q, R)).float(),
        "target_keypoints": torch.from_numpy(kp_tgt).float(),
        "voxel": torch.full((len(chosen),), float(boot.voxel_size)),
        "gravity": torch.full((len(chosen),), mode == "gravity", dtype=torch.bool),
    }


def build_cache(
    out_dir: Path,
    pair_at: "Callable[[int], ScanPair]",
    indices: Iterable[int],
    *,
    seed: int,
    shard_size: int = 2048,
    sample_cfg: SampleConfig = SampleConfig(),
    progress: "Callable[[int], None] | None" = None,
) -> list[Path]:
    """Write float16 shards ``shard_00000.pt`` of samples of the pairs ``pair_at(i)``.

    Resumable: ``pairs_done.txt`` records how many of ``indices`` are in complete
    shards; a shard is only written whole (temp file + rename), so an interrupted
    build loses at most the unfinished shard and resumes after the last one.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    indices = list(indices)
    shards = sorted(out_dir.glob("shard_*.pt"))
    state_file = out_dir / "pairs_done.txt"
    start = int(state_file.read_text()) if state_file.exists() else 0
    buffer: list[dict[str, torch.Tensor]] = []
    buffered = 0
    for position in range(start, len(indices)):
        index = indices[position]
        sample = extract_samples(pair_at(index), np.random.default_rng([seed, index]), sample_cfg)
        if progress is not None:
            progress(1)
        if sample is not None:
            buffer.append(sample)
            buffered += len(sample["yaw"])
        if buffer and (buffered >= shard_size or position == len(indices) - 1):
            shard = {k: torch.cat([b[k] for b in buffer]) for k in buffer[0]}
            path = out_dir / f"shard_{len(shards):05d}.pt"
            atomic_write(path, lambda handle: torch.save(shard, handle))
            atomic_write(state_file, str(position + 1))
            shards.append(path)
            buffer, buffered = [], 0
    return shards


def synthetic_pair(seed: int, index: int, kinds: tuple[str, ...] | None = None) -> ScanPair:
    """The ``index``-th simulated training pair of a seed; kinds cycle in order."""
    from ..synth.pairs import PAIR_KINDS, make_pair

    kinds = tuple(kinds) if kinds else tuple(PAIR_KINDS)
    pair = make_pair(seed * 100_003 + index, kind=kinds[index % len(kinds)])
    return ScanPair(pair.source, pair.target, pair.T_target_source, f"{pair.domain}-{index}")


class PatchPairDataset(torch.utils.data.Dataset):
    """Samples of cached shards, held in memory (float16)."""

    def __init__(self, shard_paths: Iterable[Path]):
        parts = [torch.load(p, weights_only=True) for p in shard_paths]
        if not parts:
            raise FileNotFoundError("no training shards given")
        self.data = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}

    def __len__(self) -> int:
        return len(self.data["yaw"])

    def __getitem__(self, index):
        return {k: v[index] for k, v in self.data.items()}
