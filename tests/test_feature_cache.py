"""The per-cloud feature function, its cache, and registrations with and without one."""
from __future__ import annotations

import numpy as np
import pytest

from bufferx import BufferXConfig, ConfigError
from bufferx.feature_cache import (
    CloudFeatures,
    FeatureCache,
    FeatureKey,
    FeatureSettings,
    cloud_fingerprint,
    scale_features,
    stream_rng,
)

SETTINGS = FeatureSettings(mode="lrf", sensor_origin=(0.0, 0.0, 0.0), seed=0, num_keypoints=100,
                           per_scale_keypoints=False, points_per_patch=512)


def _key(**changes) -> FeatureKey:
    values = dict(cloud="abc", settings=SETTINGS, scale="middle", radius=1.0, encoder="e")
    values.update(changes)
    return FeatureKey(**values)


def test_lru_cache_counts_hits_and_evicts_the_oldest():
    cache = FeatureCache(max_entries=2)
    computed = []
    for key in (_key(radius=1.0), _key(radius=1.0), _key(radius=2.0), _key(radius=3.0), _key(radius=1.0)):
        cache.get_or_compute(key, lambda key=key: computed.append(key.radius) or key.radius)
    # 1.0 miss, 1.0 hit, 2.0 miss, 3.0 miss (evicts 1.0), 1.0 miss again
    assert computed == [1.0, 2.0, 3.0, 1.0]
    assert cache.stats() == {"hits": 1, "misses": 4, "entries": 2}
    assert _key(radius=3.0) in cache and _key(radius=2.0) not in cache
    with pytest.raises(ConfigError):
        FeatureCache(max_entries=0)


def test_fingerprint_follows_the_values_not_the_memory_layout():
    points = np.random.default_rng(0).normal(size=(500, 3))
    assert cloud_fingerprint(points) == cloud_fingerprint(np.asfortranarray(points))
    moved = points.copy()
    moved[7, 2] += 1e-9
    assert cloud_fingerprint(points) != cloud_fingerprint(moved)
    assert cloud_fingerprint(points) != cloud_fingerprint(points[:-1])


def test_generators_depend_on_the_seed_stream_and_index_only():
    a = stream_rng(3, "keypoints").integers(0, 1 << 30, 4)
    b = stream_rng(3, "keypoints").integers(0, 1 << 30, 4)
    c = stream_rng(3, "patches").integers(0, 1 << 30, 4)
    d = stream_rng(3, "patches", 1).integers(0, 1 << 30, 4)
    e = stream_rng(3, "solver", 1).integers(0, 1 << 30, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not np.array_equal(c, d)
    assert not np.array_equal(d, e)


def _oracle_setup(num_keypoints: int = 80):
    from oracles import GroundTruthOracle

    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    oracle = GroundTruthOracle(pair.T_target_source, pair.target.mean(axis=0))
    # the counts below are the first attempt's features; the overlap pass's: tests/test_overlap_pass.py
    config = BufferXConfig().replace(keypoints={"num_keypoints": num_keypoints}, overlap_pass={"enabled": False})
    return pair, oracle, config


def test_cloud_features_from_the_cache_equal_a_recomputation_and_keypoints_are_drawn_once():
    pair, oracle, _ = _oracle_setup()
    target_down = pair.target[::4] - pair.target.mean(axis=0)
    settings = FeatureSettings(mode="lrf", sensor_origin=tuple(-pair.target.mean(axis=0)), seed=5, num_keypoints=80,
                               per_scale_keypoints=False, points_per_patch=512)
    cache = FeatureCache()
    cached = CloudFeatures(target_down, "target", settings, oracle, cache)
    first = cached.at("middle", 0.05)
    calls = oracle.calls
    again = CloudFeatures(target_down, "target", settings, oracle, cache).at("middle", 0.05)  # another registration
    assert oracle.calls == calls and again is first and cache.stats()["hits"] == 1
    other = cached.at("global", 0.08)  # another scale: computed, on the same keypoints
    assert oracle.calls == calls + 1 and cache.stats()["misses"] == 2
    np.testing.assert_array_equal(other.keypoints, first.keypoints)
    # the same cloud in the other role is the same entry: roles are in neither the key nor the draws
    CloudFeatures(target_down, "source", settings, oracle, cache).at("middle", 0.05)
    assert cache.stats()["hits"] == 2

    fresh = scale_features(target_down, settings, "middle", 0.05, oracle, role="target")  # no cache, no memo
    for name in ("keypoints", "frames", "descriptors"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(first, name))
    assert len(first.keypoints) == 80
    per_scale = FeatureSettings(**{**settings.__dict__, "per_scale_keypoints": True})
    assert not np.array_equal(scale_features(target_down, per_scale, "local", 0.03, oracle, role="target").keypoints,
                              first.keypoints)


def test_a_feature_cache_does_not_change_the_pose():
    """The same pair with and without a FeatureCache, and with a cache already holding both clouds."""
    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX

    pair, oracle, config = _oracle_setup()
    plain = BufferX(config, encoder=oracle, yaw=CorrelationYaw()).register(pair.source, pair.target, seed=4)
    cache = FeatureCache()
    cached = BufferX(config, encoder=oracle, yaw=CorrelationYaw(), feature_cache=cache)
    first = cached.register(pair.source, pair.target, seed=4)
    assert cache.stats() == {"hits": 0, "misses": 6, "entries": 6}  # two clouds x three scales
    second = cached.register(pair.source, pair.target, seed=4)
    assert cache.stats()["hits"] == 6
    assert np.array_equal(plain.T_target_source, first.T_target_source)
    assert np.array_equal(plain.T_target_source, second.T_target_source)
    assert plain.evidence == first.evidence == second.evidence


def test_register_reuses_the_target_features_for_a_second_source():
    """Through BufferX.register: two sources against one (larger, hence reference) target; the second
    call takes every scale's target features from the cache, and a cached run equals a fresh one."""
    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX

    pair, oracle, config = _oracle_setup()
    sources = [pair.source[::3], pair.source[1::3]]  # both smaller than the target: same voxel and radii
    cache = FeatureCache()
    pipeline = BufferX(config, encoder=oracle, yaw=CorrelationYaw(), feature_cache=cache)
    first = pipeline.register(sources[0], pair.target, seed=2)
    assert cache.stats()["misses"] == 6
    second = pipeline.register(sources[1], pair.target, seed=2)
    assert cache.stats()["hits"] == 3 and cache.stats()["misses"] == 9  # the new source's three scales
    again = BufferX(config, encoder=oracle, yaw=CorrelationYaw()).register(sources[1], pair.target, seed=2)
    np.testing.assert_array_equal(again.T_target_source, second.T_target_source)
    assert first.voxel_size == second.voxel_size


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_stacked_maps_read_rows_as_the_joined_maps_would(kind):
    from bufferx.feature_cache import StackedMaps

    rng = np.random.default_rng(0)
    head, tail = rng.normal(size=(7, 2, 3)).astype(np.float32), rng.normal(size=(5, 2, 3)).astype(np.float32)
    if kind == "torch":
        torch = pytest.importorskip("torch")
        head, tail = torch.from_numpy(head), torch.from_numpy(tail)
    joined = np.concatenate([np.asarray(head), np.asarray(tail)])
    stacked = StackedMaps(head, tail)
    assert len(stacked) == 12
    for index in ([3, 0, 6], [11, 7, 8], [9, 2, 11, 0, 7, 6], np.zeros(0, dtype=np.int64)):
        rows = stacked[np.asarray(index, dtype=np.int64)]
        assert type(rows) is type(head)
        np.testing.assert_array_equal(np.asarray(rows), joined[np.asarray(index, dtype=np.int64)])
