"""``bufferx.tools.explain.plain_reason``: the verdict in plain words, and the CLI printing it."""
from __future__ import annotations

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest

import bufferx.api
from bufferx.result import EvidenceReport, RegistrationResult
from bufferx.tools.cli import main
from bufferx.tools.explain import plain_reason

GOOD = EvidenceReport(
    valid=True, num_inliers=120, inlier_ratio=120 / 900, num_correspondences=900, num_consensus=150,
    consensus_ratio=150 / 900, margin=0.3, num_scales=3, scale_agreement=1.0, scale_rotation_deg=(1.0, 1.0, 1.0),
    scale_shift_voxels=(0.5, 0.5, 0.5), overlap=0.55, rival_support=0.2, rival_overlap=0.1, verify_rotation_deg=0.4,
    verify_shift_voxels=None, constraint=0.02, mode="gravity", rival_distinct=None, rival_advantage=None)


def _failed(reason: str | None, scales=("global", "middle", "local"), **evidence) -> SimpleNamespace:
    return SimpleNamespace(success=False, confidence=0.31, failure_reason=reason,
                           evidence=dataclasses.replace(GOOD, **evidence), scales_used=scales)


def test_a_success_needs_no_reason():
    assert plain_reason(SimpleNamespace(success=True, evidence=None, failure_reason=None)) == ""


def test_low_overlap_says_so_in_percent_with_what_to_try():
    text = plain_reason(_failed("confidence 0.31 below 0.87: low overlap 0.08 of the aligned clouds",
                                scales=("middle",), overlap=0.08))
    assert text.startswith("The overlap between the aligned clouds is small (8 %")
    assert "same place" in text and "--preset default" in text and "0.08" not in text


def test_the_issue_16_reason_becomes_a_flat_surface_and_disagreeing_scales():
    reason = ("confidence 0.12 below 0.87: the overlapping surfaces barely pin the pose (constraint 1.0e-06: mostly "
              "one plane); the scales disagree: 0 of 3 per-scale best hypotheses agree with the pose")
    text = plain_reason(_failed(reason, constraint=1e-6, scale_agreement=0.0))
    flat, scales = text.index("mostly one flat surface"), text.index("0 of 3 agree")
    assert flat < scales  # in the order the model found them weakest
    for jargon in ("constraint", "hypotheses", "1.0e-06", "per-scale"):
        assert jargon not in text, text


def test_an_ambiguous_pose_names_symmetry_and_the_rival_share():
    text = plain_reason(_failed("confidence 0.5 below 0.87: ambiguous: a different pose has 93% of the winner's "
                                "consensus support", rival_support=0.93))
    assert "symmetric or repetitive" in text and "93 %" in text


def test_no_solution_points_at_the_inputs():
    text = plain_reason(_failed("the ransac solver found no valid solution on 2 consensus inliers", valid=False))
    assert text.startswith("No consistent point matches") and "same scale" in text and "also" not in text


def test_an_unknown_reason_falls_back_on_the_evidence_then_on_a_general_sentence():
    assert "local check" in plain_reason(_failed("something new", verify_rotation_deg=12.0))
    text = plain_reason(_failed(None))
    assert "weak overall (confidence 0.31)" in text and "--plot or --html" in text


def test_register_prints_the_plain_reason_and_keeps_the_technical_one(tmp_path, capsys, monkeypatch):
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(-1, 1, (500, 3)))
    reason = "confidence 0.20 below 0.87: low overlap 0.08 of the aligned clouds"

    def failed_register(source, target, **kwargs):
        return RegistrationResult(
            T_target_source=np.eye(4), success=False, num_inliers=9, inlier_ratio=0.01, num_correspondences=900,
            voxel_size=0.05, radii={}, mode="lrf", scales_used=("middle",), solver="ransac", timings={"total": 1.0},
            confidence=0.2, failure_reason=reason, evidence=dataclasses.replace(GOOD, overlap=0.08))

    monkeypatch.setattr(bufferx.api, "register", failed_register)
    assert main(["register", str(cloud), str(cloud)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "not successful" in out and "why: The overlap between the aligned clouds is small (8 %" in out
    assert reason in out  # the model's own words stay, as the evidence behind it
    assert main(["register", str(cloud), str(cloud), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["failure_reason"] == reason


@pytest.mark.parametrize("evidence", [{}, {"overlap": None, "num_scales": "3"}])
def test_missing_or_odd_evidence_never_raises(evidence):
    result = SimpleNamespace(success=False, confidence=None, failure_reason="low overlap",
                             evidence=SimpleNamespace(**evidence))
    assert "overlap" in plain_reason(result)


MM_WARNING = ("the clouds look like millimetres, not metres: median point spacing 6 units over a 4,462-unit extent, "
              "which as metres would be a 4.46 km scene sampled every 6 m; the voxel and radius rules assume metres. "
              "Pass units='mm' (CLI --units mm; config input.units), units='cm' for centimetres, or units='m' if "
              "they are metres (silences this)")


def test_a_units_warning_comes_first_not_symmetry():
    """A cloud in mm taken as metres (input.units None) fails on symmetry and disagreeing scales: the units
    are what to fix, so they are said first, with the option to pass."""
    failed = _failed("confidence 0.07 below 0.87: ambiguous: a different pose has 93% of the winner's consensus "
                     "support; the scales disagree: 0 of 3 per-scale best hypotheses agree", rival_support=0.93,
                     scale_agreement=0.0)
    assert plain_reason(failed).startswith("A quite different pose")  # no warning: as before
    failed.warnings = ("the target was capped at 2000000 points", MM_WARNING)
    text = plain_reason(failed)
    assert text.startswith("The clouds look like millimetres, not metres"), text
    assert "--units mm" in text and "1000x" in text
    assert text.index("millimetres") < text.index("symmetric")  # then the first of the evidence
    assert "agree with the answer" not in text  # two sentences at most
    failed.warnings = ("with units='mm' the clouds are a 4.46 mm scene sampled every 6 µm (median point spacing 0.006 "
                       "units over a 4.462-unit extent), smaller than any real scan: check input.units",)
    assert plain_reason(failed).startswith("With --units mm the clouds come out smaller than any real scan")
