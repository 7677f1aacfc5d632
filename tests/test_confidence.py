"""The calibrated success / confidence (bufferx.confidence, data/confidence.json) and its evidence (bufferx.evidence)."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bufferx import BufferXConfig, BufferXError
from bufferx.confidence import (
    FEATURES,
    MODEL_PATH,
    RIVAL_FITS_BETTER_CAP,
    ConfidenceModel,
    ConfidenceModelError,
    agreement_thresholds,
    evidence_to_dict,
    judge,
    load_model,
)
from bufferx.consensus import scale_agreement_evidence
from bufferx.evidence import RIVAL_ADVANTAGE_Z, Evidence, ScaleMatches
from bufferx.geometry import make_transform, rotation_z
from bufferx.result import EvidenceReport
from bufferx.verification import aligned_overlap


def _evidence(**changes) -> Evidence:
    base = Evidence(
        valid=True,
        num_inliers=40,
        num_correspondences=1000,
        num_consensus=60,
        margin=0.6,
        scale_rotation_deg=(2.0, 3.0, 90.0),
        scale_shift_voxels=(1.0, 2.0, 40.0),
        overlap=0.5,
    )
    return dataclasses.replace(base, **changes)


@pytest.fixture(scope="module")
def model() -> ConfidenceModel:
    return load_model()


# --------------------------------------------------------------------------- the shipped model
def test_shipped_model_is_well_formed(model):
    data = json.loads(MODEL_PATH.read_text())
    assert data["format"] == "bufferx-confidence-v1"
    assert set(model.features) <= set(FEATURES) and len(model.features) >= 3
    assert len(model.coef) == len(model.mean) == len(model.scale) == len(model.features)
    assert np.all(np.isfinite(model.coef)) and np.all(model.scale > 0)
    assert 0.5 <= model.threshold < 1.0
    # the fit's sign constraints hold, so the confidence is monotone in each feature
    for name, coef in zip(model.features, model.coef):
        sign = data["meta"]["signs"][name]
        assert sign == 0 or coef * sign >= 0, (name, coef, sign)
    calibration = data["meta"]["report"]["calibration"]["all presets"]["model"]
    assert calibration["precision"] >= 0.99
    # a round trip through the dict gives the same model
    again = ConfidenceModel.from_dict(model.to_dict())
    assert again.probability(_evidence()) == pytest.approx(model.probability(_evidence()))


def test_malformed_or_missing_model_files_are_errors(tmp_path):
    assert issubclass(ConfidenceModelError, BufferXError)
    with pytest.raises(ConfidenceModelError, match="absent.json is missing"):
        load_model(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "bufferx-confidence-v1", "features": ["overlap"]}))
    with pytest.raises(ConfidenceModelError, match="malformed"):
        load_model(bad)
    bad.write_text("{not json")
    with pytest.raises(ConfidenceModelError, match="malformed"):
        ConfidenceModel.load(bad)
    with pytest.raises(ConfidenceModelError, match="unknown feature"):
        ConfidenceModel(("no_such_thing",), np.zeros(1), np.ones(1), np.ones(1), 0.0, 0.9)
    with pytest.raises(ConfidenceModelError, match="threshold"):
        ConfidenceModel(("overlap",), np.zeros(1), np.ones(1), np.ones(1), 0.0, 1.5)


def test_confidence_is_a_probability_and_monotone_in_the_evidence(model):
    grid = np.linspace(0.0, 1.0, 21)
    by_overlap = [model.probability(_evidence(overlap=float(v))) for v in grid]
    assert all(0.0 <= p <= 1.0 for p in by_overlap)
    assert np.all(np.diff(by_overlap) >= -1e-12), by_overlap
    counts = [0, 3, 6, 10, 20, 40, 80, 160, 320]
    by_inliers = [model.probability(_evidence(num_inliers=n, num_consensus=max(n, 5))) for n in counts]
    assert all(0.0 <= p <= 1.0 for p in by_inliers)
    assert np.all(np.diff(by_inliers) >= -1e-12), by_inliers
    clearer = [model.probability(_evidence(margin=m)) for m in (1.0, 0.8, 0.5, 0.2, 0.0)]
    assert np.all(np.diff(clearer) >= -1e-12), clearer
    less_ambiguous = [model.probability(_evidence(rival_support=r)) for r in (1.0, 0.8, 0.5, 0.2, 0.0)]
    assert np.all(np.diff(less_ambiguous) >= -1e-12), less_ambiguous
    # strong evidence is a success, none at all is not
    strong = _evidence(num_inliers=300, num_consensus=350, margin=0.1, overlap=0.9, rival_support=0.2,
                       rival_overlap=0.1, scale_rotation_deg=(1.0, 1.0, 1.0), scale_shift_voxels=(0.5, 0.5, 0.5))
    assert model.judge(strong)[0]
    weak = _evidence(num_inliers=3, num_consensus=4, margin=1.0, overlap=0.02, rival_support=1.0, rival_overlap=0.3,
                     scale_rotation_deg=(1.0, 80.0, 120.0), scale_shift_voxels=(0.5, 30.0, 50.0))
    ok, confidence, reason = model.judge(weak)
    assert not ok and confidence < model.threshold
    assert reason.startswith(f"confidence {confidence:.2f} below {model.threshold:.2f}: "), reason
    assert any(word in reason for word in ("overlap", "inliers", "disagree", "margin", "ambiguous")), reason
    # an invalid solver result is never a success, whatever the rest says
    assert not model.judge(dataclasses.replace(strong, valid=False))[0]


def test_a_distinct_rival_that_fits_better_caps_the_confidence(model):
    """Strong sparse evidence, but a distinct rival pose overlaps the target significantly more (paired z above 3):
    a coin toss, no success. A rival the verification pulled onto the pose (rival_distinct False), or one whose
    advantage is within chance, changes nothing."""
    strong = _evidence(num_inliers=300, num_consensus=350, margin=0.1, overlap=0.3, rival_support=0.2,
                       rival_overlap=0.1, scale_rotation_deg=(1.0, 1.0, 1.0), scale_shift_voxels=(0.5, 0.5, 0.5),
                       rival_distinct=True)
    ok, confidence, reason = model.judge(strong)
    assert ok and confidence == model.probability(strong) > RIVAL_FITS_BETTER_CAP
    assert RIVAL_ADVANTAGE_Z == 3.0
    better = dataclasses.replace(strong, rival_overlap=0.35, rival_advantage=5.0)
    assert better.rival_fits_better and model.probability(better) >= model.threshold
    ok, confidence, reason = model.judge(better)
    assert not ok and confidence == RIVAL_FITS_BETTER_CAP
    assert reason == "ambiguous: a different pose fits better (it overlaps 0.35 of the aligned clouds, this one 0.30)"
    assert judge(better)[:2] == (False, RIVAL_FITS_BETTER_CAP)
    for same in (dataclasses.replace(better, rival_distinct=False), dataclasses.replace(better, rival_distinct=None),
                 dataclasses.replace(better, rival_advantage=2.9), dataclasses.replace(better, rival_advantage=None)):
        assert not same.rival_fits_better and model.judge(same) == (True, model.probability(same), None)
    # a weak pose keeps its own (lower) confidence under the cap
    weak = _evidence(num_inliers=3, num_consensus=4, margin=1.0, overlap=0.02, rival_support=1.0, rival_overlap=0.3,
                     scale_rotation_deg=(1.0, 80.0, 120.0), scale_shift_voxels=(0.5, 30.0, 50.0), rival_distinct=True,
                     rival_advantage=8.0)
    assert model.judge(weak)[1] == model.probability(weak) < RIVAL_FITS_BETTER_CAP


def test_evidence_round_trips_as_strict_json():
    e = _evidence(scale_rotation_deg=(2.0, None), scale_shift_voxels=(1.0, None))
    data = json.loads(json.dumps(evidence_to_dict(e), allow_nan=False))
    assert Evidence.from_dict(data) == e
    assert data["scale_agreement"] == 0.5 and data["inlier_ratio"] == pytest.approx(0.04)
    distinct = _evidence(rival_overlap=0.2, rival_distinct=True, rival_advantage=-4.5)
    assert Evidence.from_dict(json.loads(json.dumps(evidence_to_dict(distinct), allow_nan=False))) == distinct
    assert _evidence(scale_rotation_deg=(1.0,), scale_shift_voxels=(1.0,)).scale_agreement(10.0, 5.0) is None


def test_a_rival_the_verification_pulls_onto_the_pose_counts_as_no_rival():
    """distinct_rival_*: a rival the verification left distinct keeps its support and overlap; one pulled onto the
    pose (rival_distinct False) is another hypothesis for the same answer and counts as none; unknown keeps them."""
    support, overlap = FEATURES["distinct_rival_support"][0], FEATURES["distinct_rival_overlap"][0]
    kept = _evidence(rival_support=0.7, rival_overlap=0.6, rival_distinct=True)
    pulled = dataclasses.replace(kept, rival_distinct=False)
    unknown = dataclasses.replace(kept, rival_distinct=None)
    assert (support(kept, {}), overlap(kept, {})) == (0.7, 0.6)
    assert (support(pulled, {}), overlap(pulled, {})) == (0.0, 0.0)
    assert (support(unknown, {}), overlap(unknown, {})) == (0.7, 0.6)


# --------------------------------------------------------------------------- evidence functions
def test_aligned_overlap_counts_source_points_on_the_target():
    rng = np.random.default_rng(0)
    cloud = rng.uniform(0, 10, size=(20_000, 3))
    assert aligned_overlap(cloud, cloud, np.eye(4), voxel=0.1) == 1.0
    far = make_transform(np.eye(3), [100.0, 0.0, 0.0])
    assert aligned_overlap(cloud, cloud, far, voxel=0.1) == 0.0
    half = cloud[cloud[:, 0] < 5.0]
    assert aligned_overlap(cloud, half, np.eye(4), voxel=0.01) == pytest.approx(0.5, abs=0.05)
    assert aligned_overlap(cloud[:0], cloud, np.eye(4), voxel=0.1) == 0.0


def test_scale_agreement_evidence_finds_the_scales_that_agree():
    rng = np.random.default_rng(1)
    T = make_transform(rotation_z(0.3), [1.0, 2.0, 0.5])
    scales, eps = [], []
    for k in range(3):
        p = rng.uniform(-5, 5, size=(50, 3))
        q = p @ T[:3, :3].T + T[:3, 3]
        if k == 2:  # a scale of wrong matches
            q = rng.uniform(-5, 5, size=(50, 3))
        # every match proposes the true pose (scale 2: each its own random pose)
        R = np.repeat(T[:3, :3][None], 50, axis=0)
        t = q - np.einsum("lij,lj->li", R, p)
        scales.append(ScaleMatches(p, q, R, t))
        eps.append(np.full(50, 0.5))
    scales.append(ScaleMatches(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))))
    agreement = scale_agreement_evidence(scales, np.concatenate(eps), T, voxel=0.1)
    rotations, shifts = agreement.rotation_deg, agreement.shift_voxels
    assert rotations[0] < 1e-6 and shifts[0] < 1e-6 and rotations[1] < 1e-6 and shifts[1] < 1e-6
    assert shifts[2] > 5.0 and rotations[3] is None and shifts[3] is None
    assert agreement.consensus[:2] == (50, 50) and 1 <= agreement.consensus[2] < 50 and agreement.consensus[3] is None
    e = _evidence(scale_rotation_deg=rotations[:3], scale_shift_voxels=shifts[:3])
    assert e.scale_agreement(*agreement_thresholds(load_model().params)) == pytest.approx(2 / 3)
    pooled = ScaleMatches.pool(scales)
    assert len(pooled) == 150 and np.array_equal(pooled.q[50:100], scales[1].q)


def test_distinct_rival_is_the_best_supported_different_pose():
    from bufferx.consensus import distinct_rival

    rng = np.random.default_rng(2)
    T = make_transform(rotation_z(0.2), [0.5, 0.0, 0.0])
    T_other = make_transform(rotation_z(1.5), [0.0, 1.0, 0.0])
    p = rng.uniform(-5, 5, size=(60, 3))
    q = np.where(np.arange(60)[:, None] < 40, p @ T[:3, :3].T + T[:3, 3], p @ T_other[:3, :3].T + T_other[:3, 3])
    truth = [T if m < 40 else T_other for m in range(60)]
    R = np.stack([x[:3, :3] for x in truth])
    t = np.stack([x[:3, 3] for x in truth])
    eps = np.full(60, 0.1)
    counts = np.array([40] * 40 + [20] * 20)
    T_rival, support = distinct_rival(R, t, p, q, eps, counts, T, voxel=0.05)
    np.testing.assert_allclose(T_rival, T_other, atol=1e-9)
    assert support == pytest.approx(0.5)
    # every hypothesis near the final pose: no rival
    assert distinct_rival(R[:40], t[:40], p[:40], q[:40], eps[:40], counts[:40], T, voxel=0.05) == (None, 0.0)

    # 300 triple hypotheses fitted to inliers of T, different poses, better supported than the rival: they are
    # left out before the candidates are chosen, so the rival is still found (without ``triples`` they fill the list)
    T_copy = make_transform(rotation_z(0.2 + np.radians(20)), [0.5, 0.0, 0.0])
    R_all = np.concatenate([R, np.repeat(T_copy[None, :3, :3], 300, 0)])
    t_all = np.concatenate([t, np.repeat(T_copy[None, :3, 3], 300, 0)])
    counts_all = np.concatenate([counts, np.full(300, 39)])
    triples = rng.integers(0, 40, (300, 3))
    found, support = distinct_rival(R_all, t_all, p, q, eps, counts_all, T, voxel=0.05, candidates=256, triples=triples)
    np.testing.assert_allclose(found, T_other, atol=1e-9)
    assert support == pytest.approx(0.5)
    assert distinct_rival(R_all, t_all, p, q, eps, counts_all, T, voxel=0.05, candidates=256) == (None, 0.0)


def test_a_missing_shipped_model_is_a_broken_install_with_a_clear_error(monkeypatch, tmp_path):
    import bufferx.confidence as confidence

    monkeypatch.setattr(confidence, "MODEL_PATH", tmp_path / "confidence.json")
    with pytest.raises(ConfidenceModelError, match="reinstall bufferx"):
        judge(_evidence())
    with pytest.raises(BufferXError, match="is missing"):
        load_model()


def test_judge_takes_the_models_verdict_unless_the_solve_failed(model):
    strong = _evidence(num_inliers=300, num_consensus=350, margin=0.1, overlap=0.9, scale_rotation_deg=(1.0, 1.0, 1.0),
                       scale_shift_voxels=(0.5, 0.5, 0.5))
    assert judge(strong) == model.judge(strong)
    success, confidence, reason = judge(strong, "no mutual matches between the clouds")
    assert not success and confidence == model.probability(strong) and reason == "no mutual matches between the clouds"


# --------------------------------------------------------------------------- through the real API
def test_pair_without_overlap_is_flagged_unsuccessful(model):
    """Two different simulated objects: whatever pose comes out, it must not be called a success."""
    import bufferx
    from bufferx.synth.pairs import make_pair

    a, b = make_pair(5, "object"), make_pair(8, "object")
    result = bufferx.register(a.source, b.target, preset="lite")
    assert not result.success
    assert 0.0 <= result.confidence < model.threshold
    assert isinstance(result.failure_reason, str) and result.failure_reason
    assert isinstance(result.evidence, EvidenceReport)
    assert set(result.evidence.to_dict()) >= {"num_inliers", "num_consensus", "margin", "overlap", "scale_agreement",
                                              "rival_support", "rival_overlap"}
    json.dumps(result.to_dict(), allow_nan=False)
    assert result.to_dict()["evidence"] == result.evidence.to_dict()


def test_correct_oracle_registration_is_flagged_successful(model):
    from oracles import oracle_pipeline

    from bufferx.geometry import transform_errors
    from bufferx.synth.pairs import make_pair, success_thresholds

    pair = make_pair(3, kind="object")
    config = BufferXConfig().replace(keypoints={"num_keypoints": 300})
    result = oracle_pipeline(pair, config).register(pair.source, pair.target, seed=0)
    rte, rre = transform_errors(result.T_target_source, pair.T_target_source)
    tau_t, tau_r = success_thresholds(pair)
    assert rte < tau_t and rre < tau_r
    assert result.success, (result.confidence, result.failure_reason, result.evidence)
    assert result.confidence >= model.threshold and result.failure_reason is None
    assert result.evidence.overlap > 0.2
