"""`bufferx demo` (the shipped real pair, its licence) and `bufferx synth` through the real entry point."""
from __future__ import annotations

import csv

from bufferx.tools.cli import main
from bufferx.tools.demo import demo_pair


def test_demo_pair_is_the_real_fast_gicp_pair_with_its_licence():
    from importlib import resources

    from bufferx.tools.demo import ATTRIBUTION, demo_licence_text

    source, target, T, meta = demo_pair()
    assert source.shape[1] == 3 and len(source) > 30_000 and len(target) > 30_000
    assert T.shape == (4, 4) and "fastgicp" in meta["case_id"] and meta["domain"] == "outdoor_lidar"
    assert len(resources.files("bufferx").joinpath("data/demo_pair.npz").read_bytes()) < 1_000_000
    notice = demo_licence_text()
    assert "BSD 3-Clause License" in notice and "Copyright (c) 2020, SMRT-AIST" in notice
    assert "fast_gicp" in ATTRIBUTION and "BSD-3-Clause" in ATTRIBUTION


def test_demo_writes_a_png(tmp_path, capsys):
    png = tmp_path / "demo.png"
    assert main(["demo", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = " ".join(capsys.readouterr().out.split())  # rich wraps long lines at 80 columns off a terminal
    assert "RTE" in out and "consensus inliers" in out and "within the 2 m / 5 deg" in out
    assert "confidence" in out  # the terminal line carries the calibrated confidence
    assert "fast_gicp" in out and "BSD-3-Clause" in out  # the one attribution line


def test_synth_command_writes_the_shared_csv_format(tmp_path):
    assert main(["synth", "--out", str(tmp_path), "--n", "2", "--seed", "3", "--kinds", "object"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "pairs.csv")))
    assert len(rows) == 2
    for row in rows:
        assert len(row["T_target_source"].split()) == 16
        assert (tmp_path / row["source"]).exists() and (tmp_path / row["target"]).exists()


def test_demo_refuses_a_bad_picture_path_before_registering(tmp_path, capsys):
    assert main(["demo", "--plot", str(tmp_path / "demo.jpg")]) == 2
    err = capsys.readouterr().err
    assert "--plot" in err and "must end in .png" in err
    assert main(["demo", "--preset", "fast"]) == 2
    assert "'fast' is not one of 'default', 'lite'" in capsys.readouterr().err
