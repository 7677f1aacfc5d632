"""The shard cache of a training run: samples of simulated pairs (cut by worker processes, resumable) or
of a dataset in a public layout (any ``bufferx benchmark`` loader). ``bufferx train`` and
``bufferx distill`` build their caches here; the shards themselves are written by data.build_cache."""
from __future__ import annotations

import functools
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def _build_part(part: int, parts: int, cache: str, seed: int, num_pairs: int, threads: int,
                kinds: tuple[str, ...] | None = None) -> int:
    """One cache-building process: pairs part, part + parts, ... into cache/part_<k>."""
    import torch

    torch.set_num_threads(threads)
    from .data import build_cache, synthetic_pair

    shards = build_cache(
        Path(cache) / f"part_{part}",
        functools.partial(synthetic_pair, seed, kinds=kinds),
        range(part, num_pairs, parts),
        seed=seed,
    )
    return len(shards)


def _dataset_pair(name: str, root: str, index: int):
    """The ``index``-th pair of a benchmark-registry dataset as a training ScanPair (needs its GT)."""
    from ..datasets import load_cloud
    from .data import ScanPair

    pair = _dataset(name, root)[index]
    if pair.T_target_source_gt is None:
        from ..errors import BufferXError

        raise BufferXError(f"{name} pair {pair.case_id} has no ground-truth pose; training needs one")
    return ScanPair(load_cloud(pair.source), load_cloud(pair.target), pair.T_target_source_gt, pair.case_id)


@functools.lru_cache(maxsize=4)
def _dataset(name: str, root: str):
    from ..datasets import get_dataset

    return get_dataset(name, root=root)


def build_dataset_cache(cache: Path, name: str, root: str, seed: int, log=print) -> list[Path]:
    """Cache samples of a dataset in a public layout (3dmatch, kitti, pairs CSV, ...; see ``bufferx.bench``)."""
    from .data import build_cache

    started = time.monotonic()
    count = len(_dataset(name, root))
    build_cache(Path(cache) / f"{name}", functools.partial(_dataset_pair, name, root), range(count), seed=seed)
    shards = sorted(Path(cache).glob(f"{name}/shard_*.pt"))
    log(f"cache: {len(shards)} shards of {count} {name} pairs in {cache} ({time.monotonic() - started:.0f} s this run)")
    return shards


def build_synthetic_cache(cache: Path, seed: int, num_pairs: int, workers: int, log=print,
                          kinds: tuple[str, ...] | None = None) -> list[Path]:
    """Cache the samples of ``num_pairs`` simulated pairs with ``workers`` processes (resumable); ``kinds``
    cycle in order (None: every simulator kind)."""
    started = time.monotonic()
    if workers <= 1:
        _build_part(0, 1, str(cache), seed, num_pairs, 1, kinds)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            list(pool.map(_build_part, range(workers), [workers] * workers, [str(cache)] * workers,
                          [seed] * workers, [num_pairs] * workers, [1] * workers, [kinds] * workers))
    shards = sorted(Path(cache).glob("part_*/shard_*.pt"))
    log(f"cache: {len(shards)} shards in {cache} ({time.monotonic() - started:.0f} s this run)")
    return shards
