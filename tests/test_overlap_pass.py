"""The overlap pass (overlap_pass.py, docs/ALGORITHM.md section 1.8): after a pose not judged a success, the first
scale again with every keypoint in the overlap that pose and its distinct rival imply; the more confident kept."""
from __future__ import annotations

import numpy as np
import pytest

import bufferx.pipeline as pipeline_module
from bufferx import BufferXConfig, ConfigError
from bufferx.config import OverlapPassConfig
from bufferx.feature_cache import CandidateMask, FeatureCache, FeatureKey, FeatureSettings, select_keypoints
from bufferx.nn.encoders import CorrelationYaw
from bufferx.overlap_pass import (MIN_OVERLAP_POINTS, Attempt, implied_overlap, more_confident, overlap_regions,
                                 second_look)
from bufferx.pipeline import BufferX
from bufferx.result import RegistrationResult
from oracles import GroundTruthOracle

SETTINGS = FeatureSettings(mode="lrf", sensor_origin=(0.0, 0.0, 0.0), seed=0, num_keypoints=50,
                           per_scale_keypoints=False, points_per_patch=512)


def _plane(x0: float, x1: float, step: float = 0.1) -> np.ndarray:
    x, y = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(0.0, 1.0 + 1e-9, step))
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def _shift(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


# ---- the implied overlap and the regions --------------------------------------------------------------------------
def test_implied_overlap_marks_the_points_near_the_other_cloud_under_the_pose():
    source, target = _plane(0.0, 2.0), _plane(1.0, 3.0)
    in_source, in_target = implied_overlap(source, target, np.eye(4), radius=0.25)
    np.testing.assert_array_equal(in_source, source[:, 0] >= 0.75 - 1e-9)
    np.testing.assert_array_equal(in_target, target[:, 0] <= 2.25 + 1e-9)
    # the pose moves the source: shifted by +1 it lies on [1, 3], all of it on the target, and all the target under it
    in_source, in_target = implied_overlap(source, target, _shift(1.0), radius=0.05)
    assert in_source.all() and in_target.all()
    in_source, in_target = implied_overlap(source, target, _shift(-5.0), radius=0.25)
    assert not in_source.any() and not in_target.any()


class _Boot:
    """The two fields of a BootstrapEstimate that overlap_regions reads."""

    def __init__(self, source_down, target_down, voxel_size):
        self.source_down, self.target_down, self.voxel_size = source_down, target_down, voxel_size


def test_overlap_regions_are_the_union_over_the_poses_at_radius_voxels():
    source, target = _plane(0.0, 2.0), _plane(1.0, 3.0)
    boot = _Boot(source, target, voxel_size=0.05)
    cfg = OverlapPassConfig(radius_voxels=3.0)  # 0.15 m
    regions = overlap_regions(boot, (np.eye(4), _shift(0.5)), cfg)
    one, one_t = implied_overlap(source, target, np.eye(4), 0.15)
    two, two_t = implied_overlap(source, target, _shift(0.5), 0.15)
    np.testing.assert_array_equal(regions["source"].mask, one | two)
    np.testing.assert_array_equal(regions["target"].mask, one_t | two_t)
    assert regions["source"].count > one.sum()  # the second pose marks more
    assert overlap_regions(boot, (), cfg) is None
    assert overlap_regions(boot, (_shift(-5.0),), cfg) is None  # nothing overlaps: no pass
    corner = _Boot(source, np.array([[2.0, 0.0, 0.0], [2.0, 0.1, 0.0], [5.0, 5.0, 5.0]]), 0.05)
    assert overlap_regions(corner, (np.eye(4),), cfg) is None  # only 2 target points marked
    assert MIN_OVERLAP_POINTS == 3


def _result(confidence: float, success: bool = False) -> RegistrationResult:
    return RegistrationResult(np.eye(4), success, 0, 0.0, 0, 0.05, {}, "lrf", (), "ransac", {}, confidence=confidence)


def test_second_look_needs_a_distinct_rival_and_keeps_only_a_success():
    boot = _Boot(_plane(0.0, 2.0), _plane(1.0, 3.0), voxel_size=0.05)
    calls = []

    def solve(regions, confidence=0.6, success=False):
        calls.append(regions)
        return Attempt(_result(confidence, success), boot, (np.eye(4),))

    alone = Attempt(_result(0.2), boot, (np.eye(4),))
    assert second_look(alone, OverlapPassConfig(), solve) is alone and calls == []  # no rival: no pass
    first = Attempt(_result(0.2), boot, (np.eye(4), _shift(0.5)))
    kept = second_look(first, OverlapPassConfig(), solve)  # more confident, but no success: the first stays
    assert len(calls) == 1 and set(calls[0]) == {"source", "target"}
    assert kept.result is first.result and "(confidence 0.60): kept the first" in kept.final().notes[-1]
    flagged = second_look(first, OverlapPassConfig(), lambda regions: solve(regions, 0.95, True))
    assert flagged.result.success and "kept the second, judged a success" in flagged.final().notes[-1]
    assert more_confident(first, solve(None), "the pose", "again").result.confidence == 0.6  # the retry's rule


# ---- the candidate mask of the keypoints ---------------------------------------------------------------------------
def test_keypoints_are_drawn_inside_a_candidate_mask_only():
    points = np.random.default_rng(0).uniform(-1, 1, size=(2000, 3))
    mask = points[:, 0] > 0.5
    keypoints = select_keypoints(points, SETTINGS, "global", CandidateMask(mask))
    assert len(keypoints) == 50
    assert (keypoints[:, 0] > 0.5).all()
    chosen = {tuple(k) for k in keypoints}
    assert chosen <= {tuple(p) for p in points[mask]}
    # an empty mask falls back to all points, as an empty ball does
    np.testing.assert_array_equal(select_keypoints(points, SETTINGS, "global", CandidateMask(np.zeros(2000, bool))),
                                  select_keypoints(points, SETTINGS, "global"))
    with pytest.raises(ValueError, match="2000 points"):
        select_keypoints(points, SETTINGS, "global", CandidateMask(mask[:-1]))
    with pytest.raises(ValueError, match="one flag per point"):
        CandidateMask(np.ones((3, 2), bool))


def test_a_candidate_mask_is_a_cache_key_by_its_content():
    mask = np.array([True, False, True, True])
    same, other = CandidateMask(mask.copy()), CandidateMask(~mask)
    assert CandidateMask(mask) == same and hash(CandidateMask(mask)) == hash(same) and CandidateMask(mask) != other
    key = lambda region: FeatureKey("abc", SETTINGS, "global", 1.0, "e", region)  # noqa: E731
    store = {key(CandidateMask(mask)): 1, key(other): 2, key(None): 3, key((0.0, 0.0, 0.0, 1.0)): 4}
    assert store[key(same)] == 1 and len(store) == 4


# ---- in the pipeline ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pair():
    from bufferx.synth.pairs import make_pair

    return make_pair(3, kind="object")


CONFIG = BufferXConfig().replace(keypoints={"num_keypoints": 300}, early_exit={"enabled": False})


class _Recorder(GroundTruthOracle):
    """The ground-truth oracle, keeping each batch's role and keypoints."""

    def __init__(self, pair):
        super().__init__(pair.T_target_source, pair.target.mean(axis=0))
        self.batches: list[tuple[str, np.ndarray]] = []

    def encode(self, batch):
        self.batches.append((batch.role, batch.keypoints.copy()))
        return super().encode(batch)


def _register(pair, config=CONFIG, cache=None, encoder=None):
    encoder = _Recorder(pair) if encoder is None else encoder
    result = BufferX(config, encoder=encoder, yaw=CorrelationYaw(), feature_cache=cache).register(
        pair.source, pair.target, seed=0)
    return result, encoder


def _judge_until_the_pass_as(monkeypatch, before, during):
    """Every judgement before the overlap pass returns ``before``, the pass's ``during`` (None: the real one); the
    regions the pass drew from (and the attempt's poses and bootstrap) are recorded."""
    seen = {}
    real_judge, real_regions = pipeline_module.judge, pipeline_module.overlap_pass.overlap_regions

    def judge(evidence, reason):
        verdict = during if "regions" in seen else before
        return real_judge(evidence, reason) if verdict is None else verdict

    def regions(boot, poses, cfg):
        seen.update(boot=boot, poses=poses, regions=real_regions(boot, poses, cfg))
        return seen["regions"]

    monkeypatch.setattr(pipeline_module, "judge", judge)
    monkeypatch.setattr(pipeline_module.overlap_pass, "overlap_regions", regions)
    return seen


def test_a_pose_judged_a_success_is_left_as_it_is(pair, monkeypatch):
    seen = _judge_until_the_pass_as(monkeypatch, None, None)
    result, encoder = _register(pair)
    assert result.success and "regions" not in seen and "overlap pass" not in result.timings
    assert len(encoder.batches) == 6  # two clouds x three scales, nothing more
    without, _ = _register(pair, CONFIG.replace(overlap_pass={"enabled": False}))
    np.testing.assert_array_equal(result.T_target_source, without.T_target_source)
    assert result.confidence == without.confidence and result.notes == without.notes


def test_after_a_pose_not_judged_a_success_the_keypoints_lie_in_the_overlap_it_implies(pair, monkeypatch):
    seen = _judge_until_the_pass_as(monkeypatch, (False, 0.3, "test: not flagged"), None)
    result, encoder = _register(pair)
    assert "regions" in seen and "overlap pass" in result.timings
    boot, poses, regions = seen["boot"], seen["poses"], seen["regions"]
    assert len(poses) == 2  # the returned pose and its distinct rival
    radius = CONFIG.overlap_pass.radius_voxels * boot.voxel_size
    marks = [implied_overlap(boot.source_down, boot.target_down, T, radius) for T in poses]
    expected = {"source": np.any([m[0] for m in marks], axis=0), "target": np.any([m[1] for m in marks], axis=0)}
    assert len(encoder.batches) == 8  # three scales, then the pass's first scale
    for (role, keypoints), points in zip(encoder.batches[6:], (boot.source_down, boot.target_down)):
        np.testing.assert_array_equal(regions[role].mask, expected[role])
        assert 0 < expected[role].sum() < len(points)  # a part of the cloud, not all of it
        inside = {tuple(p) for p in points[expected[role]]}
        assert len(keypoints) == min(CONFIG.keypoints.num_keypoints, expected[role].sum())
        assert all(tuple(k) in inside for k in keypoints), role
    # the real judge on the pass's pose (the oracle's matches are right): kept, the note says what was tried
    assert result.success and result.scales_used == ("global",)
    (note,) = [n for n in result.notes if "overlap it implies" in n]
    assert "confidence 0.30" in note and "kept the second" in note


def test_the_pass_is_kept_only_when_judged_a_success(pair, monkeypatch):
    _judge_until_the_pass_as(monkeypatch, (False, 0.6, "test: not flagged"), (False, 0.7, "test: still weak"))
    kept_first, _ = _register(pair)
    monkeypatch.undo()
    _judge_until_the_pass_as(monkeypatch, (False, 0.6, "test: not flagged"), None)
    without, _ = _register(pair, CONFIG.replace(overlap_pass={"enabled": False}))
    # more confident but no success: the first pose, confidence and reason as without the pass, and a note
    np.testing.assert_array_equal(kept_first.T_target_source, without.T_target_source)
    assert kept_first.confidence == 0.6 and not kept_first.success and kept_first.scales_used == without.scales_used
    assert kept_first.failure_reason == without.failure_reason == "test: not flagged"
    assert any("(confidence 0.60); solved again on the overlap it implies" in n and "(confidence 0.70): kept the first"
               in n for n in kept_first.notes)
    monkeypatch.undo()
    # the judge accepts the pass's pose: it is the result, with its own judgement
    _judge_until_the_pass_as(monkeypatch, (False, 0.6, "test: not flagged"), (True, 0.9, None))
    kept_second, _ = _register(pair)
    assert kept_second.success and kept_second.confidence == 0.9 and kept_second.scales_used == ("global",)
    assert kept_second.failure_reason is None


def test_the_pass_features_are_cached_under_their_mask_and_a_cached_run_is_a_fresh_one(pair, monkeypatch):
    seen = _judge_until_the_pass_as(monkeypatch, (False, 0.3, "test: not flagged"), None)
    fresh, _ = _register(pair)
    cache, encoder = FeatureCache(max_entries=16), _Recorder(pair)  # one encoder: the cache keys name it
    seen.clear()  # each registration is judged "not a success" until its own pass
    first, _ = _register(pair, cache=cache, encoder=encoder)
    assert cache.stats() == {"hits": 0, "misses": 8, "entries": 8}  # two clouds x (three scales + the pass)
    masked = [key for key in cache._entries if isinstance(key.region, CandidateMask)]
    assert len(masked) == 2 and {key.scale for key in masked} == {"global"}
    seen.clear()
    again, _ = _register(pair, cache=cache, encoder=encoder)
    assert cache.stats()["hits"] == 8
    for result in (first, again):
        np.testing.assert_array_equal(result.T_target_source, fresh.T_target_source)
        assert result.confidence == fresh.confidence


@pytest.mark.parametrize("changes, message", [
    ({"radius_voxels": 0.0}, "radius_voxels must be > 0"),
    ({"radius_voxels": -1.0}, "radius_voxels must be > 0"),
    ({"enabled": "yes"}, "true/false"),
    ({"radius_voxels": "3"}, "expected a number"),
    ({"rival": True}, "unknown key"),
])
def test_config_errors(changes, message):
    with pytest.raises(ConfigError, match=message):
        BufferXConfig().replace(overlap_pass=changes)


def test_the_pass_runs_the_configured_networks_not_the_screens(pair, monkeypatch):
    """The cascade's compact network screens the first attempt; the pass encodes with the configured networks."""
    from bufferx.nn.encoders import Models

    _judge_until_the_pass_as(monkeypatch, (False, 0.3, "test: not flagged"), None)
    screen = _Recorder(pair)
    monkeypatch.setattr(BufferX, "_screen_models", lambda self: Models(screen, CorrelationYaw()))
    result, configured = _register(pair)
    assert [role for role, _ in screen.batches] == ["source", "target"]  # the screening's first scale only
    assert len(configured.batches) == 8 and "overlap pass" in result.timings  # three scales, then the pass


def test_the_default_runs_the_pass_and_lite_does_not():
    from bufferx.config import PRESETS

    assert PRESETS["default"].overlap_pass == OverlapPassConfig() and OverlapPassConfig().enabled
    assert PRESETS["lite"].overlap_pass.enabled is False
    assert BufferXConfig.from_dict(PRESETS["lite"].to_dict()).overlap_pass == PRESETS["lite"].overlap_pass
