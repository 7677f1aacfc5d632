"""A cache of one cloud's per-scale network features, shared across registrations.

When many sources are registered against one target (``bufferx register-many``,
``bufferx localize``), the target's keypoints, local frames, descriptors and
equivariant maps at a scale depend only on the target and on a few settings, so
they can be computed once. ``FeatureKey`` names those settings; ``FeatureCache``
holds the values (least recently used first out).

The cached features are only valid when the target's random draws (FPS keypoints,
patch neighbours) come from a generator of the target's own (``target_rng``), not
from the generator the source used before it: then a cache hit returns exactly
what a recomputation would. The pipeline consults the cache through
``BufferX(feature_cache=...)``.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .errors import ConfigError

__all__ = ["FeatureCache", "FeatureKey", "cloud_fingerprint", "target_rng"]

# stream labels of the target's own generators (any fixed, distinct numbers)
_KEYPOINT_STREAM = 1
_PATCH_STREAM = 2


@dataclass(frozen=True)
class FeatureKey:
    """What one cloud's features at one scale depend on.

    cloud: ``cloud_fingerprint`` of the downsampled cloud in the working frame (it moves with the
    frame's offset, so two offsets never share an entry); sensor_origin: the (3,) view point as a tuple.
    """

    cloud: str
    sensor_origin: tuple[float, float, float]
    voxel_size: float
    radius: float
    mode: str  # "lrf" or "gravity"
    scale: str
    keypoint_seed: int
    num_keypoints: int
    per_scale_keypoints: bool
    points_per_patch: int
    encoder: str  # identity of the encoder that made the descriptors


def cloud_fingerprint(points: np.ndarray) -> str:
    """A content hash of an (N, 3) cloud: same values (as float64, in order) -> same 32 hex digits."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    digest = hashlib.blake2b(digest_size=16)
    digest.update(str(xyz.shape).encode())
    digest.update(xyz.tobytes())
    return digest.hexdigest()


def target_rng(seed: int, stream: str, scale_index: int = 0) -> np.random.Generator:
    """The target's own generator for ``stream`` ("keypoints" or "patches") at a scale: a function of the seed only."""
    label = {"keypoints": _KEYPOINT_STREAM, "patches": _PATCH_STREAM}[stream]
    return np.random.default_rng([int(seed), label, int(scale_index)])


class FeatureCache:
    """Least-recently-used store of per-scale features, keyed by ``FeatureKey``.

    ``max_entries``: one entry is one cloud at one scale (1,500 keypoints: about 27 MB of
    equivariant maps), so the default holds two targets at three scales.
    """

    def __init__(self, max_entries: int = 6) -> None:
        if max_entries < 1:
            raise ConfigError(f"FeatureCache max_entries must be at least 1, got {max_entries}")
        self.max_entries = max_entries
        self._entries: OrderedDict[FeatureKey, Any] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: FeatureKey) -> bool:
        return key in self._entries

    def get_or_compute(self, key: FeatureKey, compute: Callable[[], Any]) -> Any:
        """The cached value for ``key``, or ``compute()`` stored under it (evicting the oldest entry)."""
        if key in self._entries:
            self.hits += 1
            self._entries.move_to_end(key)
            return self._entries[key]
        self.misses += 1
        value = compute()
        self._entries[key] = value
        while len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        self._entries.clear()

    def stats(self) -> dict[str, int]:
        return {"hits": self.hits, "misses": self.misses, "entries": len(self._entries)}
