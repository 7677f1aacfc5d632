"""`bufferx register --plot/--html` and the PNG writer, with a precomputed transform (no registration).

The CLI tests replace the pipeline's `register` by one returning the demo pair's ground truth, so they
exercise the command's file handling in a second; the real registration is covered elsewhere.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import bufferx.api
from bufferx.tools.cli import main
from bufferx.tools.demo import demo_pair
from bufferx.io import read_transform, write_points
from bufferx.result import RegistrationResult
from bufferx.tools.viz import distances_to, plot_registration, principal_axes, registration_title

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
        scales_used=("global", "middle", "local"), solver="ransac", timings={"total": 0.0}, confidence=0.93)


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

    monkeypatch.setattr(bufferx.api, "register", fake_register)
    return source_path, target_path, T_target_source, calls


def test_plot_registration_writes_a_png_atomically(tmp_path):
    source, target, T_target_source, _ = demo_pair()
    path = tmp_path / "pictures" / "pair.png"  # the folder does not exist yet
    assert plot_registration(path, source, target, T_target_source, title="demo") == path
    assert _png_size(path) == (1210, 990)  # 11 x 9 inches at 110 dpi
    assert [p.name for p in path.parent.iterdir()] == ["pair.png"]  # no temporary file left behind


def _rgb(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"), dtype=np.int16)


def _kinds(rgb: np.ndarray) -> dict[str, int]:
    """Pixel counts: the source's reds and greens, the target's greys, and black (text, frames)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return {"red": int(((r > 140) & (g < 60) & (b < 70)).sum()),
            "green": int(((g > 80) & (r < 60) & (g - b > 40)).sum()),
            "grey": int(((np.ptp(rgb, axis=2) < 8) & (r > 120) & (r < 235)).sum()),
            "black": int((rgb.max(axis=2) < 60).sum())}


def test_the_picture_shows_both_clouds_before_red_and_after_green(tmp_path):
    # the source given 15 m off the target (10 m long), T_target_source puts it back: before (left half) the
    # source is red beside the grey target, after (right half) it lies on it, green; text and frames in both
    rng = np.random.default_rng(1)
    target = np.column_stack([rng.uniform(0, 10, 20_000), rng.uniform(0, 6, 20_000), rng.normal(0, 0.02, 20_000)])
    target[:5000, 2] = rng.uniform(0, 3, 5000)  # a wall at x = 0, so the side view has something to show
    target[:5000, 0] = 0.0
    T_target_source = np.eye(4)
    T_target_source[:3, 3] = [-15.0, 0.0, 0.0]
    source = target[rng.permutation(len(target))[:15_000]] + [15.0, 0.0, 0.0]
    path = plot_registration(tmp_path / "pair.png", source, target, T_target_source, title="synthetic", unit="m")
    rgb = _rgb(path)
    assert rgb.shape == (990, 1210, 3)
    panels = rgb[:860]  # above the colour bar, which runs green to red across both halves
    before, after = _kinds(panels[:, :605]), _kinds(panels[:, 605:])
    for half in (before, after):
        assert half["grey"] > 2000 and half["black"] > 2000, half  # the target and the text in both columns
    assert before["red"] > 10 * max(before["green"], 1) and before["red"] > 5000, before
    assert after["green"] > 10 * max(after["red"], 1) and after["green"] > 5000, after
    # the same inputs give the same bytes (fixed-seed subsets)
    again = plot_registration(tmp_path / "again.png", source, target, T_target_source, title="synthetic", unit="m")
    assert again.read_bytes() == path.read_bytes()


def test_the_distance_colours_are_matplotlibs_rdylgn_r():
    matplotlib = pytest.importorskip("matplotlib")
    from bufferx.tools.raster import colour_map

    values = np.linspace(0.0, 1.0, 1001)
    expected = np.round(matplotlib.colormaps["RdYlGn_r"](values)[:, :3] * 255)
    np.testing.assert_allclose(colour_map("RdYlGn_r", values), expected, atol=1)


def test_tick_values_are_round_and_inside_the_limits():
    from bufferx.tools.raster import nice_ticks, tick_label

    ticks, decimals = nice_ticks(-2.2, 1.6, 6)
    assert [tick_label(t, decimals) for t in ticks] == ["\u22122", "\u22121", "0", "1"]
    ticks, decimals = nice_ticks(-0.44, 0.52, 5)
    assert [tick_label(t, decimals) for t in ticks] == ["\u22120.4", "\u22120.2", "0.0", "0.2", "0.4"]
    ticks, decimals = nice_ticks(-0.08, 0.11, 8)
    assert len(ticks) <= 8 and ticks[0] >= -0.08 and ticks[-1] <= 0.11 and decimals == 3  # steps of 0.025


def test_the_png_needs_no_matplotlib_import(tmp_path):
    # importing matplotlib took 0.3-0.5 s of the picture's time; only its font file is used
    import subprocess
    import sys

    code = ("import sys, numpy as np; from bufferx.tools.viz import plot_registration; "
            "c = np.random.default_rng(0).uniform(-1, 1, (500, 3)); "
            f"plot_registration({str(tmp_path / 'p.png')!r}, c, c, np.eye(4)); print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
    assert _png_size(tmp_path / "p.png") == (1210, 990)


def test_without_matplotlib_the_picture_names_the_viz_extra(tmp_path, monkeypatch, demo_files, capsys):
    import sys

    from bufferx.errors import MissingDependencyError
    from bufferx.tools.viz import require_plotting

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    with pytest.raises(MissingDependencyError, match=r"Plotting needs the Python package 'matplotlib'.*"
                                                      r"pip install 'bufferx\[viz\]'"):
        require_plotting()
    with pytest.raises(MissingDependencyError, match=r"pip install 'bufferx\[viz\]'"):
        plot_registration(tmp_path / "p.png", np.ones((3, 3)), np.ones((3, 3)), np.eye(4))
    assert not (tmp_path / "p.png").exists()
    source_path, target_path, _, calls = demo_files
    code = main(["register", str(source_path), str(target_path), "--plot", str(tmp_path / "pair.png")])
    assert code != 0 and calls == []  # refused before the registration
    assert "bufferx[viz]" in capsys.readouterr().err


def test_registration_title_names_inliers_and_voxel():
    title = registration_title(_ground_truth_result(np.eye(4)), "a.ply", "b.pcd")
    assert "a.ply -> b.pcd" in title and "321 inliers" in title and "voxel 0.0171" in title and "success" in title
    assert "confidence 0.93" in title


def test_views_come_from_the_targets_shape():
    # an RGB-D fragment in the camera frame: a wall 3 m x 2 m facing the camera, thin along z (the depth)
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1.5, 1.5, 4000), rng.uniform(-1, 1, 4000), rng.normal(2.0, 0.01, 4000)])
    axes = principal_axes(wall)
    assert abs(axes[2] @ [0, 0, 1]) > 0.99  # the first view looks along the depth, at the wall
    assert abs(axes[0] @ [1, 0, 0]) > 0.99  # its horizontal axis is the wall's long side
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)  # right-handed: no view is a mirror image
    np.testing.assert_array_equal(principal_axes(wall[:, [2, 0, 1]])[2].round(), [1, 0, 0])  # any frame


def test_source_colour_is_its_distance_to_the_target():
    target = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(distances_to(np.array([[0.0, 0.3, 0.0], [1.0, 0.0, 0.4]]), target), [0.3, 0.4])
    assert np.isinf(distances_to(np.ones((2, 3)), np.zeros((0, 3)))).all()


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


@pytest.mark.parametrize("where, message", [("under_a_file", "a_file is not a folder"), ("a_folder", "is a folder")])
def test_an_output_that_cannot_be_a_file_is_refused_before_registering(tmp_path, demo_files, capsys, where, message):
    source_path, target_path, _, calls = demo_files
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "a_folder.html").mkdir()
    page = tmp_path / "a_file" / "pair.html" if where == "under_a_file" else tmp_path / "a_folder.html"
    matrix = tmp_path / "T.txt"
    code = main(["register", str(source_path), str(target_path), "-o", str(matrix), "--html", str(page)])
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "--html" in lines[0] and message in lines[0], lines
    assert calls == [] and not matrix.exists()


def test_an_output_under_proc_is_refused_before_registering(tmp_path, demo_files, capsys):
    source_path, target_path, _, calls = demo_files
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc")
    code = main(["register", str(source_path), str(target_path), "-o", str(tmp_path / "T.txt"),
                 "--html", "/proc/x/pair.html"])
    err = capsys.readouterr().err
    assert code == 2 and "--html /proc/x/pair.html" in err and "cannot write" in err, err
    assert calls == [] and not (tmp_path / "T.txt").exists()


def test_a_failing_late_output_leaves_no_output_behind(tmp_path, demo_files, capsys, monkeypatch):
    import bufferx.tools.viewer

    source_path, target_path, _, calls = demo_files
    matrix, png, page = tmp_path / "T.txt", tmp_path / "pictures" / "pair.png", tmp_path / "pages" / "pair.html"
    matrix.write_text("old matrix")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))

    def failing_viewer(path, *args, **kwargs):
        Path(path).write_text("half a page")  # a half-written file, then the failure
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(bufferx.tools.viewer, "write_registration_viewer", failing_viewer)
    code = main(["register", str(source_path), str(target_path), "-o", str(matrix), "--plot", str(png),
                 "--html", str(page)])
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert code == 2 and len(calls) == 1
    assert len(lines) == 1 and lines[0].startswith("bufferx: error: --html"), lines
    assert "No space left on device" in lines[0] and "no output file was written" in lines[0]
    assert "-o/--output" in lines[0] and "--plot" in lines[0]  # the others named as not written either
    assert captured.out == ""
    assert matrix.read_text() == "old matrix"  # the old file is left as it was
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before  # no file, no folder, no temp


def _lite_result(T_target_source: np.ndarray) -> RegistrationResult:
    """A KISS (lite) result as the pipeline makes it: KISS's own bound counts 0 inliers, the consensus 55."""
    from bufferx.result import EvidenceReport

    evidence = EvidenceReport(
        valid=True, num_inliers=0, inlier_ratio=0.0, num_correspondences=763, num_consensus=55,
        consensus_ratio=55 / 763, margin=0.3, num_scales=1, scale_agreement=None, scale_rotation_deg=(0.5,),
        scale_shift_voxels=(0.4,), overlap=0.6, rival_support=0.1, rival_overlap=0.1, verify_rotation_deg=0.2,
        verify_shift_voxels=0.3, constraint=0.05, mode="gravity", rival_distinct=None, rival_advantage=None)
    return RegistrationResult(
        T_target_source=T_target_source, success=True, num_inliers=0, inlier_ratio=0.0, num_correspondences=763,
        voxel_size=0.0158, radii={"middle": 0.5}, mode="gravity", scales_used=("middle",), solver="kiss",
        timings={"total": 0.0}, confidence=0.995, evidence=evidence)


def test_register_prints_the_consensus_inliers_the_judgement_used(tmp_path, demo_files, capsys, monkeypatch):
    # the lite preset printed "inliers 0/763" (KISS's own count) beside success 0.995
    source_path, target_path, T_target_source, _ = demo_files
    monkeypatch.setattr(bufferx.api, "register", lambda src, tgt, **kwargs: _lite_result(T_target_source))
    assert main(["register", str(source_path), str(target_path)]) == 0
    out = " ".join(capsys.readouterr().out.split())  # rich wraps long lines at 80 columns off a terminal
    assert "success" in out and "confidence 0.995" in out
    assert "consensus inliers 55 of 763 matches" in out, out
    assert "inliers 0/763" not in out and "solver inliers" not in out  # KISS's count: not what was judged
    assert main(["register", str(source_path), str(target_path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)  # --json unchanged: both counts, as before
    assert report["num_inliers"] == 0 and report["evidence"]["num_consensus"] == 55
    assert report["num_correspondences"] == 763


def test_the_title_names_the_consensus_and_the_ransac_count():
    from dataclasses import replace

    lite = _lite_result(np.eye(4))
    assert "consensus inliers 55 of 763 matches" in registration_title(lite)
    ransac = replace(lite, solver="ransac", num_inliers=48)
    assert "consensus inliers 55 of 763 matches (solver inliers 48)" in registration_title(ransac)


def test_register_writes_the_aligned_source_with_the_other_outputs(tmp_path, demo_files, capsys):
    from bufferx.geometry import transform_points
    from bufferx.io import read_points

    source_path, target_path, T_target_source, calls = demo_files
    aligned, matrix = tmp_path / "out" / "aligned.ply", tmp_path / "out" / "T.txt"
    code = main(["register", str(source_path), str(target_path), "--aligned", str(aligned), "-o", str(matrix)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"wrote {aligned}" in captured.err
    source = read_points(source_path)
    written = read_points(aligned)
    assert written.shape == source.shape  # all its points, not the registration's downsampled copy
    np.testing.assert_allclose(written, transform_points(T_target_source, source), atol=1e-4)  # float32 .ply
    assert sorted(p.name for p in aligned.parent.iterdir()) == ["T.txt", "aligned.ply"]


@pytest.mark.parametrize("name, message", [("aligned.png", "must end in"), ("source.ply", "refusing to overwrite")])
def test_a_bad_aligned_path_exits_2_before_registering(tmp_path, demo_files, capsys, name, message):
    source_path, target_path, _, calls = demo_files
    before = source_path.read_bytes()
    code = main(["register", str(source_path), str(target_path), "--aligned", str(tmp_path / name)])
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "--aligned" in lines[0] and message in lines[0], lines
    assert calls == [] and source_path.read_bytes() == before


def test_the_pictures_figure_is_higher_for_the_right_pose_than_for_none():
    # the share of points within 2.5 voxels it replaced was 0.52 at identity and 0.44 at the right pose here
    from bufferx.geometry import transform_points
    from bufferx.tools.viz import fit_tolerance, surface_within

    source, target, T_target_source, _ = demo_pair()
    tolerance = fit_tolerance(source, target)
    assert 0.2 < tolerance < 0.3  # 1 % of a 26 m scene
    right = surface_within(transform_points(T_target_source, source), target, tolerance)
    identity = surface_within(source, target, tolerance)
    assert right > identity + 0.05, (right, identity)
    assert surface_within(source + [0.0, 0.0, 5.0], target, tolerance) < identity  # far off: lower still


def test_registration_title_names_the_unit_found_and_a_units_warning():
    """input.units "auto" found mm: the title says so (lengths are in mm); a units warning shows even on a success,
    and on a failure it is the first reason."""
    import dataclasses

    found = dataclasses.replace(_ground_truth_result(np.eye(4)), voxel_size=19.5, notes=(
        "input.units = 'auto': the clouds look like millimetres (median point spacing 6 units over a 4,462-unit "
        "extent), registered as millimetres: a 4.46 m scene sampled every 6 mm",))
    title = registration_title(found, "a.ply", "b.ply")
    assert "units: mm (found)" in title and "voxel 19.5 mm" in title
    metres = dataclasses.replace(_ground_truth_result(np.eye(4)), notes=(
        "input.units = 'auto': taken as metres (median point spacing 0.006 units over a 4.462-unit extent)",))
    assert "units:" not in registration_title(metres) and "mm" not in registration_title(metres)
    warned = dataclasses.replace(_ground_truth_result(np.eye(4)), warnings=(
        "the clouds look like millimetres, not metres: median point spacing 6 units over a 4,462-unit extent, which "
        "as metres would be a 4.46 km scene sampled every 6 m; the voxel and radius rules assume metres. Pass "
        "units='mm' (CLI --units mm; config input.units), or units='m' if they are metres (silences this)",))
    assert "Units: the clouds look like millimetres" in registration_title(warned)
    failed = dataclasses.replace(warned, success=False, failure_reason="confidence 0.07 below 0.87: ambiguous")
    lines = registration_title(failed).splitlines()
    assert lines[2].startswith("The clouds look like millimetres") and "--units mm" in " ".join(lines[2:])
