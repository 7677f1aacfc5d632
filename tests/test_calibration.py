"""``bufferx calibrate`` (training/calibration.py): resumable record collection, the fit, the model JSON."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bufferx.confidence import ConfidenceModel, evidence_to_dict
from bufferx.evidence import Evidence
from bufferx.synth.pairs import PAIR_KINDS
from bufferx.tools.cli import main
from bufferx.training import calibration


def _records(n: int, preset: str) -> list[dict]:
    """Calibration records whose pose is right when the (noisy) overlap and consensus are high."""
    rng = np.random.default_rng(0)
    config = calibration.config_hash(preset)
    records = []
    for i in range(n):
        overlap = float(rng.uniform(0.05, 0.9))
        consensus = int(rng.integers(5, 400))
        correct = overlap + 0.1 * rng.normal() > 0.45
        evidence = Evidence(valid=True, num_inliers=consensus, num_correspondences=1000, num_consensus=consensus,
                            margin=0.5, scale_rotation_deg=(0.5, 1.0), scale_shift_voxels=(0.5, 1.0), overlap=overlap,
                            rival_support=0.1, rival_overlap=0.1, verify_rotation_deg=0.3, verify_shift_voxels=0.2,
                            constraint=0.5, mode="lrf")
        records.append({"split": "calibration" if i % 4 else "heldout", "case_id": f"case_{i:03d}", "kind": "object",
                        "negative": None, "preset": preset, "config": config, "evidence": evidence_to_dict(evidence),
                        "correct": bool(correct), "seconds": 1.0})
    return records


def test_calibrate_fit_only_writes_a_loadable_model_and_the_report(tmp_path, capsys):
    calibration.append_records(tmp_path / "records.jsonl", _records(120, "lite"))
    model_path = tmp_path / "model.json"
    assert main(["calibrate", "--out", str(tmp_path), "--fit-only", "--presets", "lite", "--shared", "",
                 "--model-out", str(model_path), "--agreement-rotation-deg", "5", "--agreement-shift-voxels", "10"]) == 0
    model = ConfidenceModel.load(model_path)
    assert model.features == calibration.DEFAULT_FEATURES
    assert model.params == {"max_rotation_deg": 5.0, "max_shift_voxels": 10.0}
    assert 0.5 <= model.threshold < 1.0
    meta = json.loads(model_path.read_text())["meta"]
    assert meta["fitted_by"].startswith("bufferx calibrate") and meta["calibration"]["records"] == 90
    assert set(meta["report"]) == {"calibration", "heldout"}
    out = capsys.readouterr().out
    assert out.startswith("Threshold **") and "Held-out simulated split" in out
    assert (tmp_path / "report.md").read_text().strip() == out.strip()


def test_calibrate_refuses_unknown_features_and_too_few_records(tmp_path, capsys):
    assert main(["calibrate", "--out", str(tmp_path), "--fit-only", "--features", "overlap,teapot"]) == 2
    assert "unknown features ['teapot']" in capsys.readouterr().err
    calibration.append_records(tmp_path / "records.jsonl", _records(8, "lite"))
    assert main(["calibrate", "--out", str(tmp_path), "--fit-only", "--presets", "lite", "--no-write"]) == 2
    assert "usable calibration records" in capsys.readouterr().err


@pytest.mark.slow
def test_calibrate_collects_records_and_resumes(tmp_path, capsys):
    """One simulated case registered with the lite preset; a rerun finds it done and registers nothing."""
    args = ["calibrate", "--out", str(tmp_path), "--calibration-pairs", "1", "--heldout-pairs", "0",
            "--presets", "lite", "--shared", "", "--no-fit"]
    assert main(args) == 0
    records = calibration.read_records(tmp_path / "records.jsonl")
    assert len(records) == 1 and "error" not in records[0]
    record = records[0]
    assert record["case_id"] == f"calibration_0000_{PAIR_KINDS[0]}_overlap" and record["config"] == calibration.config_hash("lite")
    assert isinstance(record["correct"], bool) and record["rte"] is not None and "constraint" in record["evidence"]
    # lite's screen was judged on the way: its evidence and rightness are recorded for a model of the early exit
    screen = record["steps"][0]
    assert screen["cascade"] is True and isinstance(screen["correct"], bool) and screen["rre_deg"] is not None
    assert 0.0 <= screen["confidence"] <= 1.0 and screen["evidence"]["num_scales"] == 1
    if screen["exited"]:  # a kept screen is the result
        assert screen["evidence"] == record["evidence"] and screen["confidence"] == record["pipeline_confidence"]
    assert "1 cases to run (0 records done)" in capsys.readouterr().err
    assert main(args) == 0
    assert "0 cases to run (1 records done)" in capsys.readouterr().err
    assert len(calibration.read_records(tmp_path / "records.jsonl")) == 1
