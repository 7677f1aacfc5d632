"""One cloud's per-scale features (docs/ALGORITHM.md sections 2-4) and a cache of them shared across registrations.

``scale_features(points_down, settings, scale, radius, encoder, role=)`` is the one function that
computes a cloud's keypoints, local frames, descriptors and equivariant maps at one scale, for the
source and the target alike. Its random draws (FPS start, patch neighbours) come from generators
derived only from the seed, the stream and the scale (``stream_rng``), never from a generator
another stage used before, so the features are a function of the cloud and its arguments alone.

``FeatureCache`` is a pure memo around it: keyed by ``FeatureKey`` (the cloud's fingerprint, the
settings, the scale and radius, the encoder), a hit returns exactly what a recomputation would,
so a registration gives the same pose with and without a cache. The cloud's role (source or
target) is in neither the key nor the draws: a cloud's features are computed once whichever side
of a pair it is on (many sources against one target in ``bufferx register-many``, every scan of
``bufferx align`` in its pairs). ``CloudFeatures`` is what the pipeline holds per cloud during one
registration: the keypoints drawn once (shared by the scales unless ``keypoints.per_scale``) and
each scale's features through the cache when there is one.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from . import patches, sampling
from .config import SCALE_NAMES
from .errors import ConfigError
from .geometry import in_ball

if TYPE_CHECKING:
    import torch

    from .nn.encoders import PatchEncoder

__all__ = [
    "CandidateMask",
    "CloudFeatures",
    "FeatureCache",
    "FeatureKey",
    "FeatureSettings",
    "Region",
    "STREAMS",
    "ScaleFeatures",
    "cloud_fingerprint",
    "scale_features",
    "scale_patches",
    "select_keypoints",
    "stream_rng",
]

# the random streams of one registration after the input and bootstrap stages (any fixed, distinct numbers)
STREAMS = {"keypoints": 1, "patches": 2, "solver": 3, "triples": 4, "similarity": 5}

StageTimer = Callable[[str], AbstractContextManager]


def stream_rng(seed: int, stream: str, index: int = 0) -> np.random.Generator:
    """The generator of ``stream`` (a ``STREAMS`` name) number ``index``: a function of these three only."""
    return np.random.default_rng([int(seed), STREAMS[stream], int(index)])


def _untimed(stage: str) -> AbstractContextManager:
    return nullcontext()


@dataclass(frozen=True)
class ScaleFeatures:
    """Keypoint features of one cloud at one scale. M keypoints.

    ``equivariant`` is whatever the encoder returns: a torch tensor (the torch encoders) or a
    numpy array (the ONNX Runtime encoders, nn/onnx_runtime.py); this module never converts it. Features
    encoded in two parts (a first look, then the rest) hold ``StackedMaps``; read any of them by rows
    (``equivariant[index]``).
    """

    keypoints: np.ndarray  # (M, 3) working frame
    frames: np.ndarray  # (M, 3, 3) local frames (patches.framed_patches)
    descriptors: np.ndarray  # (M, D)
    equivariant: "torch.Tensor | np.ndarray | StackedMaps"  # (M, 32, 7, 20)


class StackedMaps:
    """The equivariant maps (M, 32, 7, 20) of keypoints encoded in parts, read by rows without joining them:
    only the matched keypoints' maps are ever read, and joining 1,000 keypoints' maps (18 MB) took 29 ms."""

    def __init__(self, head: Any, tail: Any):
        self.parts = (head, tail)
        self.split = len(head)

    def __len__(self) -> int:
        return self.split + len(self.parts[1])

    def __getitem__(self, index: np.ndarray) -> Any:
        """index (L,) int rows -> their maps (L, 32, 7, 20), of the parts' own type, in the order asked."""
        index = np.asarray(index, dtype=np.int64)
        in_head = index < self.split
        if in_head.all():
            return _rows(self.parts[0], index)
        if not in_head.any():
            return _rows(self.parts[1], index - self.split)
        head_at, tail_at = np.flatnonzero(in_head), np.flatnonzero(~in_head)
        joined = _concatenate(_rows(self.parts[0], index[head_at]), _rows(self.parts[1], index[tail_at] - self.split))
        return _rows(joined, np.argsort(np.concatenate([head_at, tail_at]), kind="stable"))


def _rows(maps: Any, index: np.ndarray) -> Any:
    """maps[index] for a numpy array or a torch tensor (indexed with a tensor: numpy index arrays are copied)."""
    if isinstance(maps, np.ndarray):
        return maps[index]
    import torch

    return maps[torch.from_numpy(index)]


@dataclass(frozen=True)
class FeatureSettings:
    """What a cloud's features depend on besides the cloud, the scale and the encoder.

    sensor_origin: the (3,) view point in the working frame, as a tuple (it orients the local frames).
    """

    mode: str  # "lrf" or "gravity"
    sensor_origin: tuple[float, float, float]
    seed: int
    num_keypoints: int
    per_scale_keypoints: bool
    points_per_patch: int

    def keypoint_draw(self, scale: str) -> int:
        """The keypoint stream a scale uses: its own (its SCALE_NAMES position) with per-scale keypoints, else 0."""
        return SCALE_NAMES.index(scale) if self.per_scale_keypoints else 0


@dataclass(frozen=True)
class FeatureKey:
    """A ``FeatureCache`` entry: the cloud's fingerprint (downsampled, working frame: it moves with the
    frame's offset, so two offsets never share an entry), every argument of ``scale_features`` but the
    role, and the encoder's identity."""

    cloud: str
    settings: FeatureSettings
    scale: str
    radius: float
    encoder: str
    region: Region | None = None


def cloud_fingerprint(points: np.ndarray) -> str:
    """A content hash of an (N, 3) cloud: same values (as float64, in order) -> same 32 hex digits."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    digest = hashlib.blake2b(digest_size=16)
    digest.update(str(xyz.shape).encode())
    digest.update(xyz.tobytes())
    return digest.hexdigest()


def _encoder_identity(encoder: Any) -> str:
    return f"{type(encoder).__name__}@{id(encoder):x}"


Ball = tuple[float, float, float, float]  # (x, y, z, radius) in the working frame


@dataclass(frozen=True)
class CandidateMask:
    """Where a cloud's keypoints may lie, as a boolean mask (K,) over its downsampled points (the overlap pass,
    docs/ALGORITHM.md section 1.8). Compared and hashed by a digest of its values, so a ``FeatureKey`` holding
    one is a cache key like any other."""

    mask: np.ndarray = field(compare=False, repr=False)
    digest: str = field(init=False)

    def __post_init__(self) -> None:
        mask = np.ascontiguousarray(self.mask, dtype=bool)
        if mask.ndim != 1:
            raise ValueError(f"a candidate mask is one flag per point, (K,); got shape {mask.shape}")
        digest = hashlib.blake2b(str(mask.shape).encode(), digest_size=16)
        digest.update(np.packbits(mask).tobytes())
        object.__setattr__(self, "mask", mask)
        object.__setattr__(self, "digest", digest.hexdigest())

    @property
    def count(self) -> int:
        return int(self.mask.sum())


Region = Ball | CandidateMask  # where the keypoints may lie: a ball (the bootstrap's overlap region) or a mask


def in_region(points_down: np.ndarray, region: Region) -> np.ndarray:
    """(K, 3) -> (K,) bool: the points of ``region`` (within the ball, or flagged by the mask, which must have
    one flag per point)."""
    if isinstance(region, CandidateMask):
        if len(region.mask) != len(points_down):
            raise ValueError(f"candidate mask of {len(region.mask)} flags for {len(points_down)} points")
        return region.mask
    return in_ball(points_down, region)


def select_keypoints(points_down: np.ndarray, settings: FeatureSettings, scale: str, region: Region | None = None
                     ) -> np.ndarray:
    """(K, 3) -> (min(num_keypoints, K'), 3) farthest-point keypoints from the scale's keypoint stream.

    region: only the K' points of the region are candidates (``in_region``: the bootstrap's overlap ball, the
    overlap pass's mask); None: all K. An empty region falls back to all points.
    """
    rng = stream_rng(settings.seed, "keypoints", settings.keypoint_draw(scale))
    candidates = points_down
    if region is not None:
        inside = points_down[in_region(points_down, region)]
        candidates = inside if len(inside) else points_down
    return candidates[sampling.farthest_point_sampling(candidates, settings.num_keypoints, rng)]


def scale_patches(
    points_down: np.ndarray,
    settings: FeatureSettings,
    scale: str,
    radius: float,
    *,
    keypoints: np.ndarray | None = None,
    region: Region | None = None,
    timer: StageTimer = _untimed,
    skip: int = 0,
) -> tuple[np.ndarray, patches.FramedPatches]:
    """One cloud's keypoints and framed patches at one scale: what its features are computed from, with any
    encoder. -> (keypoints (M, 3), ``patches.FramedPatches``); arguments as in ``scale_features``; skip: the
    keypoints given are the scale's keypoints after the first ``skip`` (``patches.gather_patches_with_counts``)."""
    if keypoints is None:
        with timer("keypoints"):
            keypoints = select_keypoints(points_down, settings, scale, region)
    with timer("patches"):
        framed = patches.framed_patches(points_down, keypoints, radius, settings.points_per_patch, settings.mode,
                                        np.asarray(settings.sensor_origin),
                                        stream_rng(settings.seed, "patches", SCALE_NAMES.index(scale)), skip)
    return keypoints, framed


def scale_features(
    points_down: np.ndarray,
    settings: FeatureSettings,
    scale: str,
    radius: float,
    encoder: "PatchEncoder",
    *,
    role: str,
    keypoints: np.ndarray | None = None,
    region: Region | None = None,
    timer: StageTimer = _untimed,
    framed: tuple[np.ndarray, patches.FramedPatches] | None = None,
) -> ScaleFeatures:
    """One cloud's features at one scale: keypoints -> framed patches -> descriptors, equivariant maps.

    points_down (K, 3): the downsampled cloud in the working frame; scale: a SCALE_NAMES name (its
    position numbers the patch stream); radius: the patch radius. role ("source" / "target") only
    reaches the encoder (``PatchBatch.role``). keypoints (M, 3): ``select_keypoints(points_down,
    settings, scale, region)`` when already drawn (scales share them), else drawn here (region: where they
    may lie, ``select_keypoints``; patches take their points from the whole cloud). framed: this scale's
    ``scale_patches`` when already built (another encoder used them). ``timer(stage)``: a context manager
    timing "keypoints", "patches" and "descriptor".
    """
    from .nn.encoders import PatchBatch

    if framed is None:
        framed = scale_patches(points_down, settings, scale, radius, keypoints=keypoints, region=region, timer=timer)
    keypoints, patch_set = framed
    with timer("descriptor"):
        descriptors, equivariant = encoder.encode(PatchBatch(patch_set.offsets, keypoints, patch_set.frames, role))
    return ScaleFeatures(keypoints, patch_set.frames, descriptors, equivariant)


class FeatureCache:
    """Least-recently-used store of per-scale features, keyed by ``FeatureKey``.

    ``max_entries``: one entry is one cloud at one scale (1,500 keypoints: about 27 MB of
    equivariant maps), so the default holds one pair's two clouds at three scales; the least
    recently used entry goes first, so a target shared by consecutive pairs stays.
    """

    def __init__(self, max_entries: int = 6) -> None:
        if max_entries < 1:
            raise ConfigError(f"FeatureCache max_entries must be at least 1, got {max_entries}")
        self.max_entries = max_entries
        self._entries: OrderedDict[Any, Any] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, key: Any) -> bool:
        return key in self._entries

    def get_or_compute(self, key: Any, compute: Callable[[], Any]) -> Any:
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


class CloudFeatures:
    """One cloud's ``scale_features`` during one registration, scale by scale (``at``): its keypoints
    are drawn once per keypoint stream, a scale's patches can be kept for a second encoder (the default
    preset's compact screening, then the full network: ``early_exit.cascade``), and each scale's features
    come from ``cache`` when given."""

    def __init__(self, points_down: np.ndarray, role: str, settings: FeatureSettings, encoder: "PatchEncoder",
                 cache: FeatureCache | None = None, timer: StageTimer = _untimed, region: Region | None = None) -> None:
        self.points_down, self.role, self.settings, self.region = points_down, role, settings, region
        self.encoder, self.cache, self.timer = encoder, cache, timer
        self._keypoints: dict[int, np.ndarray] = {}
        self._patches: dict[tuple[str, float], tuple[np.ndarray, patches.FramedPatches]] = {}
        self._heads: dict[tuple[str, float, str], ScaleFeatures] = {}  # first looks, by scale, radius, encoder
        self._fingerprint: str | None = None

    def at(self, scale: str, radius: float, encoder: "PatchEncoder | None" = None, *, keep_patches: bool = False,
           first: int | None = None) -> ScaleFeatures:
        """The features at ``scale`` with ``encoder`` (None: the one given at construction). keep_patches: hold
        this scale's patches for the next call at it (with another encoder), which takes them. first: only the
        first ``first`` keypoints' features (a first look, never cached; with keep_patches a later call at this
        scale with the same encoder encodes only the other keypoints: farthest-point keypoints and per-patch
        draws are prefixes, so the features are those of one call on all of them)."""
        encoder = self.encoder if encoder is None else encoder
        if first is not None:
            return self._first_look(scale, radius, encoder, first, keep_patches)
        if self.cache is None:
            return self._compute(scale, radius, encoder, keep_patches)
        if self._fingerprint is None:
            self._fingerprint = cloud_fingerprint(self.points_down)
        key = FeatureKey(self._fingerprint, self.settings, scale, float(radius), _encoder_identity(encoder),
                         self.region)
        return self.cache.get_or_compute(key, lambda: self._compute(scale, radius, encoder, keep_patches))

    def _framed(self, scale: str, radius: float, keep_patches: bool, first: int | None = None
                ) -> tuple[np.ndarray, patches.FramedPatches]:
        """This scale's keypoints and framed patches, of the first ``first`` keypoints (None: all): from what is
        held (taken unless kept again), the missing ones computed; a first look computes only its own."""
        draw = self.settings.keypoint_draw(scale)
        keypoints = self._keypoints.get(draw)
        if keypoints is None:
            with self.timer("keypoints"):
                keypoints = select_keypoints(self.points_down, self.settings, scale, self.region)
            self._keypoints[draw] = keypoints
        wanted = len(keypoints) if first is None else min(first, len(keypoints))
        held = self._patches.pop((scale, float(radius)), None)
        done = 0 if held is None else len(held[1].offsets)
        if done < wanted:
            _, more = scale_patches(self.points_down, self.settings, scale, radius, keypoints=keypoints[done:wanted],
                                    timer=self.timer, skip=done)
            held = (keypoints, more if held is None else patches.FramedPatches(
                *(np.concatenate([a, b]) for a, b in zip(held[1], more))))
        if keep_patches:
            self._patches[(scale, float(radius))] = held
        return keypoints[:wanted], patches.FramedPatches(*(field[:wanted] for field in held[1]))

    def _first_look(self, scale: str, radius: float, encoder: "PatchEncoder", first: int, keep_patches: bool
                    ) -> ScaleFeatures:
        keypoints, patch_set = self._framed(scale, radius, keep_patches, first)
        head = scale_features(self.points_down, self.settings, scale, radius, encoder, role=self.role,
                              timer=self.timer, framed=(keypoints, patch_set))
        if keep_patches:
            self._heads[(scale, float(radius), _encoder_identity(encoder))] = head
        return head

    def _compute(self, scale: str, radius: float, encoder: "PatchEncoder", keep_patches: bool) -> ScaleFeatures:
        keypoints, patch_set = self._framed(scale, radius, keep_patches)
        head = self._heads.pop((scale, float(radius), _encoder_identity(encoder)), None)
        if head is None:
            return scale_features(self.points_down, self.settings, scale, radius, encoder, role=self.role,
                                  timer=self.timer, framed=(keypoints, patch_set))
        done = len(head.keypoints)  # the first look's keypoints: encode only the others
        if done >= len(keypoints):
            return head
        rest = patches.FramedPatches(*(field[done:] for field in patch_set))
        tail = scale_features(self.points_down, self.settings, scale, radius, encoder, role=self.role,
                              timer=self.timer, framed=(keypoints[done:], rest))
        return ScaleFeatures(keypoints, patch_set.frames, np.concatenate([head.descriptors, tail.descriptors]),
                             StackedMaps(head.equivariant, tail.equivariant))


def _concatenate(head: Any, tail: Any) -> Any:
    """Two encoders' outputs in keypoint order: numpy arrays (ONNX Runtime) or torch tensors (torch encoders)."""
    if isinstance(head, np.ndarray):
        return np.concatenate([head, tail])
    import torch

    return torch.cat([head, tail])
