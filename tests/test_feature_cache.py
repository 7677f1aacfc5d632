"""The target-feature cache and the pipeline hook that consults it."""
from __future__ import annotations

import numpy as np
import pytest

from bufferx import BufferXConfig, ConfigError
from bufferx.feature_cache import FeatureCache, FeatureKey, cloud_fingerprint, target_rng


def _key(**changes) -> FeatureKey:
    values = dict(cloud="abc", sensor_origin=(0.0, 0.0, 0.0), voxel_size=0.05, radius=1.0, mode="lrf", scale="middle",
                  keypoint_seed=0, num_keypoints=100, per_scale_keypoints=False, points_per_patch=512, encoder="e")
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


def test_target_generators_depend_on_the_seed_and_stream_only():
    a = target_rng(3, "keypoints").integers(0, 1 << 30, 4)
    b = target_rng(3, "keypoints").integers(0, 1 << 30, 4)
    c = target_rng(3, "patches").integers(0, 1 << 30, 4)
    d = target_rng(3, "patches", scale_index=1).integers(0, 1 << 30, 4)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not np.array_equal(c, d)


def test_pipeline_hook_returns_cached_target_features_identical_to_a_recomputation():
    from test_pipeline import GroundTruthOracle

    from bufferx.pipeline import BufferX, CorrelationYaw, _Timer
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    oracle = GroundTruthOracle(pair.T_target_source, pair.target.mean(axis=0))
    config = BufferXConfig().replace(keypoints={"num_keypoints": 80})
    target_down = pair.target[::4] - pair.target.mean(axis=0)
    origin = -pair.target.mean(axis=0)
    args = dict(target_down=target_down, scale="middle", scale_index=0, radius=0.05, mode="lrf", voxel=0.004,
                sensor_origin=origin, seed=5, encoder=oracle, timer=_Timer())

    cache = FeatureCache()
    cached = BufferX(config, encoder=oracle, yaw=CorrelationYaw(), feature_cache=cache)
    first = cached._target_scale_features(**args)
    calls = oracle.calls
    second = cached._target_scale_features(**args)
    assert oracle.calls == calls and second is first and cache.stats()["hits"] == 1
    cached._target_scale_features(**{**args, "radius": 0.08})  # another scale: computed
    assert oracle.calls == calls + 1 and cache.stats()["misses"] == 2

    fresh = BufferX(config, encoder=oracle, yaw=CorrelationYaw())._target_scale_features(**args)  # no cache
    np.testing.assert_array_equal(fresh.keypoints, first.keypoints)
    np.testing.assert_array_equal(fresh.descriptors, first.descriptors)
    assert len(first.keypoints) == 80


def test_register_reuses_the_target_features_for_a_second_source():
    """Through BufferX.register: two sources against one (larger, hence reference) target; the second
    call takes every scale's target features from the cache, and a cached run equals a fresh one."""
    from test_pipeline import GroundTruthOracle

    from bufferx.pipeline import BufferX, CorrelationYaw
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    oracle = GroundTruthOracle(pair.T_target_source, pair.target.mean(axis=0))
    config = BufferXConfig().replace(keypoints={"num_keypoints": 80})
    sources = [pair.source[::3], pair.source[1::3]]  # both smaller than the target: same voxel and radii
    cache = FeatureCache()
    pipeline = BufferX(config, encoder=oracle, yaw=CorrelationYaw(), feature_cache=cache)
    first = pipeline.register(sources[0], pair.target, seed=2)
    misses = cache.stats()["misses"]
    second = pipeline.register(sources[1], pair.target, seed=2)
    assert misses == 3 and cache.stats()["hits"] == 3 and cache.stats()["misses"] == misses
    again = BufferX(config, encoder=oracle, yaw=CorrelationYaw(), feature_cache=FeatureCache()).register(
        sources[1], pair.target, seed=2)
    np.testing.assert_array_equal(again.T_target_source, second.T_target_source)
    assert first.voxel_size == second.voxel_size
