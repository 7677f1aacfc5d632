"""The default preset's cascade (early_exit.cascade): the compact network screens the first scale, its pose is
kept when the calibrated flag accepts it, and otherwise the configured networks give the pose they give
without the screening."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import bufferx.pipeline as pipeline_module
from bufferx import BufferXConfig
from bufferx.bench.metrics import is_success, registration_errors
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.pipeline import BufferX

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
CASE = "rgbd_3dm_redkitchen_4_to_0"


@pytest.fixture(scope="module")
def pair():
    if not (DATA / "pairs.csv").exists():
        pytest.skip("shared data not found")
    dataset = PairsCsv(DATA / "pairs.csv")
    found = next(dataset[i] for i in range(len(dataset)) if dataset[i].case_id == CASE)
    return found, load_cloud(found.source), load_cloud(found.target)


def _judge_the_screen_as(monkeypatch, verdict):
    """The pipeline's first judgement (the screening's comes first) returns ``verdict``; the others are real."""
    calls = []
    real_judge = pipeline_module.judge

    def judge(evidence, reason):
        calls.append(evidence)
        return verdict if len(calls) == 1 else real_judge(evidence, reason)

    monkeypatch.setattr(pipeline_module, "judge", judge)


@pytest.mark.slow
def test_an_accepted_screen_is_the_result_and_says_so(pair):
    case, source, target = pair
    result = BufferX(BufferXConfig()).register(source, target, seed=0)
    (step,) = result.trace
    assert step.cascade is True and step.exited is True and step.scale == "global"
    assert result.scales_used == ("global",) and result.success
    assert is_success(*registration_errors(result.T_target_source, case.T_target_source_gt), case.thresholds)
    assert result.to_dict()["trace"][0]["cascade"] is True
    # the kept screen's judgement is the result's
    assert step.confidence == result.confidence and step.evidence == result.evidence
    assert result.to_dict()["trace"][0]["evidence"] == result.to_dict()["evidence"]


@pytest.mark.slow
def test_a_rejected_screen_leaves_the_full_networks_pose_bit_for_bit(pair, monkeypatch):
    case, source, target = pair
    without = BufferX(BufferXConfig().replace(early_exit={"cascade": False})).register(source, target, seed=0)
    _judge_the_screen_as(monkeypatch, (False, 0.1, "rejected by the test"))
    result = BufferX(BufferXConfig()).register(source, target, seed=0)
    np.testing.assert_array_equal(result.T_target_source, without.T_target_source)
    assert result.confidence == without.confidence and result.scales_used == without.scales_used
    screen, *rest = result.trace
    assert screen.cascade is True and screen.exited is False
    assert [s.cascade for s in rest] == [False] * len(without.trace)
    assert [s.num_matches for s in rest] == [s.num_matches for s in without.trace]
    # the full networks' first scale was judged for the early exit; the scales pooled after it were not
    first, *later = rest
    assert first.confidence is not None and first.evidence is not None and first.evidence.num_scales == 1
    assert first.exited == (not later) and all(s.confidence is None and s.evidence is None for s in later)


@pytest.mark.slow
def test_a_screen_accepted_below_the_cascade_bar_is_not_kept(pair, monkeypatch):
    """early_exit.cascade_min_confidence, when set: a screen the flag accepts with less confidence goes to the full
    networks; unset (the default), the flag's acceptance keeps it."""
    case, source, target = pair
    without = BufferX(BufferXConfig().replace(early_exit={"cascade": False})).register(source, target, seed=0)
    _judge_the_screen_as(monkeypatch, (True, 0.9, None))  # the flag says yes, but under a bar of 0.95
    result = BufferX(BufferXConfig().replace(early_exit={"cascade_min_confidence": 0.95})).register(source, target,
                                                                                                     seed=0)
    screen, *rest = result.trace
    assert screen.cascade is True and screen.exited is False and rest
    assert screen.confidence == 0.9 and screen.evidence is not None  # what the flag said, and read
    assert result.to_dict()["trace"][0]["confidence"] == 0.9
    np.testing.assert_array_equal(result.T_target_source, without.T_target_source)
    _judge_the_screen_as(monkeypatch, (True, 0.9, None))
    kept = BufferX(BufferXConfig()).register(source, target, seed=0)
    (step,) = kept.trace
    assert step.cascade is True and step.exited is True and kept.success and kept.confidence == 0.9


def test_the_cascade_bar_is_checked():
    from bufferx.errors import ConfigError

    assert BufferXConfig().early_exit.cascade_min_confidence is None
    for bad in (1.5, -0.1, "high"):
        with pytest.raises(ConfigError, match="cascade_min_confidence"):
            BufferXConfig().replace(early_exit={"cascade_min_confidence": bad})


@pytest.mark.slow
def test_lites_screen_sees_the_first_keypoints_and_a_rejected_one_leaves_the_pose_bit_for_bit(pair, monkeypatch):
    """Lite screens with its own compact network on the first screen_keypoints keypoints; not kept, lite runs
    as without the screen (its descriptors of those keypoints reused) and gives the same pose."""
    from bufferx.config import get_preset

    case, source, target = pair
    lite = get_preset("lite")
    assert lite.early_exit.screen_keypoints == 500
    without = BufferX(lite.replace(early_exit={"screen_keypoints": None})).register(source, target, seed=0)
    _judge_the_screen_as(monkeypatch, (False, 0.1, "rejected by the test"))
    result = BufferX(lite).register(source, target, seed=0)
    screen, *rest = result.trace
    assert screen.cascade is True and screen.exited is False
    assert screen.source_keypoints == screen.target_keypoints == 500
    assert [s.source_keypoints for s in rest] == [s.source_keypoints for s in without.trace]
    np.testing.assert_array_equal(result.T_target_source, without.T_target_source)
    assert result.confidence == without.confidence


def test_the_cascade_stays_off_for_injected_networks_and_when_switched_off():
    from bufferx.config import get_preset

    assert BufferXConfig().early_exit.cascade is True
    assert BufferX(get_preset("lite"))._screen_models() is not None  # its own networks, on fewer keypoints
    compact_everywhere = get_preset("lite").replace(early_exit={"screen_keypoints": None})
    assert BufferX(compact_everywhere)._screen_models() is None  # the screen would be the run itself
    assert BufferX(BufferXConfig().replace(early_exit={"cascade": False}))._screen_models() is None
    assert BufferX(BufferXConfig().replace(early_exit={"enabled": False}))._screen_models() is None

    class Encoder:
        def encode(self, batch):  # pragma: no cover - never called here
            raise AssertionError

    assert BufferX(BufferXConfig(), encoder=Encoder())._screen_models() is None
