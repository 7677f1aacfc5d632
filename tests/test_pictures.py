"""`bufferx register --plot/--html` and the PNG writer, with a precomputed transform (no registration).

The CLI tests replace the pipeline's `register` by one returning the demo pair's ground truth, so they
exercise the command's file handling in a second; the real registration is covered elsewhere.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import bufferx.pipeline
from bufferx.tools.cli import main
from bufferx.tools.demo import demo_pair
from bufferx.io import read_transform, write_points
from bufferx.result import RegistrationResult
from bufferx.tools.viz import plot_registration, registration_title

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path) -> tuple[int, int]:
    """(width, height) from the PNG's IHDR chunk."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _ground_truth_result(T_target_source: np.ndarray) -> RegistrationResult:
    return RegistrationResult(
        T_target_source=T_target_source, success=True, num_inliers=321, inlier_ratio=0.25, num_correspondences=1284,
        voxel_size=0.0171, radii={"global": 1.0, "middle": 0.5, "local": 0.25}, mode="lrf",
        scales_used=("global", "middle", "local"), solver="ransac", timings={"total": 0.0})


@pytest.fixture()
def demo_files(tmp_path, monkeypatch):
    """(source.ply, target.pcd, T_target_source) on disk; `register` returns the ground truth instantly."""
    source, target, T_target_source, _ = demo_pair()
    source_path = write_points(tmp_path / "source.ply", source)
    target_path = write_points(tmp_path / "target.pcd", target)
    calls = []

    def fake_register(src, tgt, **kwargs):
        calls.append((src, tgt))
        return _ground_truth_result(T_target_source)

    monkeypatch.setattr(bufferx.pipeline, "register", fake_register)
    return source_path, target_path, T_target_source, calls


def test_plot_registration_writes_a_png_atomically(tmp_path):
    source, target, T_target_source, _ = demo_pair()
    path = tmp_path / "pictures" / "pair.png"  # the folder does not exist yet
    assert plot_registration(path, source, target, T_target_source, title="demo") == path
    assert _png_size(path) == (1210, 990)  # 11 x 9 inches at 110 dpi
    assert [p.name for p in path.parent.iterdir()] == ["pair.png"]  # no temporary file left behind


def test_registration_title_names_inliers_and_voxel():
    title = registration_title(_ground_truth_result(np.eye(4)), "a.ply", "b.pcd")
    assert "a.ply -> b.pcd" in title and "321 inliers" in title and "voxel 0.0171" in title and "success" in title


def test_register_writes_plot_and_html(tmp_path, demo_files, capsys):
    source_path, target_path, T_target_source, calls = demo_files
    png, page, matrix = tmp_path / "out" / "pair.png", tmp_path / "out" / "pair.html", tmp_path / "out" / "T.txt"
    code = main(["register", str(source_path), str(target_path), "--json", "--plot", str(png), "--html", str(page),
                 "-o", str(matrix)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert len(calls) == 1
    assert json.loads(captured.out)["num_inliers"] == 321  # stdout stays exactly one JSON object
    assert f"wrote {png}" in captured.err and f"wrote {page}" in captured.err
    assert _png_size(png) == (1210, 990)
    html = page.read_text(encoding="utf-8")
    assert "321 inliers" in html and "voxel 0.0171" in html and "source.ply -&gt; target.pcd" in html
    np.testing.assert_array_equal(read_transform(matrix), T_target_source)
    assert sorted(p.name for p in png.parent.iterdir()) == ["T.txt", "pair.html", "pair.png"]


@pytest.mark.parametrize("option, name, message", [
    ("--plot", "pair.jpg", "must end in .png"),
    ("--html", "pair.txt", "must end in .html or .htm"),
    ("-o", "source.ply", "refusing to overwrite an input cloud"),
])
def test_bad_output_paths_exit_2_before_registering(tmp_path, demo_files, capsys, option, name, message):
    source_path, target_path, _, calls = demo_files
    before = source_path.read_bytes()
    code = main(["register", str(source_path), str(target_path), option, str(tmp_path / name)])
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("bufferx: error:") and message in lines[0], lines
    assert calls == []  # refused before the slow part
    assert source_path.read_bytes() == before


def test_two_outputs_into_one_file_exit_2(tmp_path, demo_files, capsys):
    source_path, target_path, _, calls = demo_files
    same = tmp_path / "pair.png"
    code = main(["register", str(source_path), str(target_path), "-o", str(same), "--plot", str(same)])
    assert code == 2 and "already the -o/--output output" in capsys.readouterr().err
    assert calls == [] and not same.exists()
