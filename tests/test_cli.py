"""The CLI through its real entry point: bad inputs exit 2 with one line, JSON output is one object."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    exe = shutil.which("bufferx")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "bufferx.tools.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _cloud(n: int = 500, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3))


def _write_txt(path: Path, points: np.ndarray) -> Path:
    np.savetxt(path, points)
    return path


def _bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, a word the one-line message must contain)."""
    good_header = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    cases = {}
    cases["missing"] = (tmp / "does_not_exist.ply", "does_not_exist.ply")
    (tmp / "cloud.xyzq").write_text("1 2 3\n")
    cases["unknown_extension"] = (tmp / "cloud.xyzq", "cloud.xyzq")
    (tmp / "corrupt.ply").write_bytes(b"this is not a ply file\x00\x01")
    cases["corrupt"] = (tmp / "corrupt.ply", "corrupt.ply")
    (tmp / "truncated.ply").write_bytes(good_header.encode() + np.zeros((10, 3), np.float32).tobytes())
    cases["truncated"] = (tmp / "truncated.ply", "truncated.ply")
    (tmp / "empty.xyz").write_text("")
    cases["empty"] = (tmp / "empty.xyz", "empty.xyz")
    few = _cloud(10)
    cases["ten_points"] = (_write_txt(tmp / "ten.xyz", few), "ten.xyz")
    nan_cloud = _cloud(500)
    nan_cloud[20:] = np.nan
    cases["too_few_finite"] = (_write_txt(tmp / "mostly_nan.xyz", nan_cloud), "mostly_nan.xyz")
    cases["identical"] = (_write_txt(tmp / "same.xyz", np.tile([[1.0, 2.0, 3.0]], (500, 1))), "same.xyz")
    line = np.outer(np.linspace(0, 5, 500), [1.0, 2.0, 0.5])
    cases["collinear"] = (_write_txt(tmp / "line.xyz", line), "line.xyz")
    np.save(tmp / "flat.npy", _cloud(500)[:, :2])
    cases["wrong_shape"] = (tmp / "flat.npy", "flat.npy")
    (tmp / "words.txt").write_text("x y z\n" + "\n".join("1.0 two 3.0" for _ in range(100)))
    cases["non_numeric"] = (tmp / "words.txt", "words.txt")
    return cases


@pytest.mark.slow  # ~20-30 s: one subprocess per bad file and command
def test_bad_inputs_exit_2_with_one_line(tmp_path):
    good = _write_txt(tmp_path / "good.xyz", _cloud(2000))
    for name, (path, expected) in _bad_inputs(tmp_path).items():
        proc = run_cli("register", str(path), str(good), "--json")
        assert proc.returncode == 2, (name, proc.returncode, proc.stderr)
        lines = [l for l in proc.stderr.splitlines() if l.strip()]
        assert len(lines) == 1, (name, proc.stderr)
        assert "Traceback" not in proc.stderr
        assert expected in lines[0], (name, lines[0])
        assert lines[0].startswith("bufferx: error:"), (name, lines[0])
        assert proc.stdout == "", (name, proc.stdout)


def test_unknown_preset_and_option_exit_2(tmp_path):
    good = _write_txt(tmp_path / "good.xyz", _cloud(2000))
    proc = run_cli("register", str(good), str(good), "--preset", "nope")
    assert proc.returncode == 2 and "nope" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_cli("register", str(good), str(good), "--no-such-flag")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_inspect_json_on_teaser_fragment():
    path = DATA / "clouds" / "teaser_fpfh" / "cloud_bin_4.ply"
    if not path.exists():
        pytest.skip("shared data not present")
    proc = run_cli("inspect", str(path), str(DATA / "clouds" / "teaser_fpfh" / "cloud_bin_0.ply"), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert 0.015 <= report["voxel_size"] <= 0.035
    assert report["mode"] == "lrf"
    assert set(report["radii"]) == {"global", "middle", "local"}
    assert report["radii"]["global"] > report["radii"]["middle"] > report["radii"]["local"] > 0


def test_inspect_kitti_pair_is_gravity():
    src = DATA / "clouds" / "kitti00_mulls" / "000010.bin"
    tgt = DATA / "clouds" / "kitti00_patchworkpp" / "000000.bin"
    if not src.exists():
        pytest.skip("shared data not present")
    proc = run_cli("inspect", str(src), str(tgt), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["mode"] == "gravity"


def test_help_is_fast_and_lists_commands():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for command in ("register", "inspect"):
        assert command in proc.stdout


# ---------------------------------------------------------------------------
# help, version and the refusals of the parser (in-process, through the real entry point)
# ---------------------------------------------------------------------------
def _main(capsys, *args: str) -> tuple[int, str, str]:
    from bufferx.tools.cli import main

    code = main(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_version_and_short_help_everywhere(capsys):
    import bufferx
    from bufferx.tools.cli import COMMANDS

    for flag in ("--version", "-V"):
        code, out, _ = _main(capsys, flag)
        assert code == 0 and out.strip() == f"bufferx {bufferx.__version__}"
    for flag in ("-h", "--help"):
        code, out, _ = _main(capsys, flag)
        assert code == 0 and "register" in out and "--version" in out
    for command in COMMANDS:
        code, out, err = _main(capsys, command, "-h")
        assert code == 0 and "Usage: bufferx " + command in out, (command, err)


def test_boolean_flags_show_as_plain_flags_and_take_no_value(capsys):
    from bufferx.tools.cli import COMMANDS

    for command in COMMANDS:
        code, out, _ = _main(capsys, command, "-h")
        assert code == 0 and "<bool>" not in out, (command, out)
    code, out, _ = _main(capsys, "register", "-h")
    json_line = next(line for line in out.splitlines() if "--json" in line)
    assert "print one JSON object" in json_line  # a flag: its help follows the name, no value in between
    code, _, err = _main(capsys, "register", "a.ply", "b.ply", "--json=false")
    assert code == 2 and "--json" in err and "does not take a value" in err


def test_choices_are_the_configs_own():
    from typing import get_args, get_type_hints

    from bufferx.config import PRESETS, RefineConfig
    from bufferx.tools.options import PresetName, RefineMethod

    assert set(get_args(PresetName)) == set(PRESETS)
    assert set(get_args(RefineMethod)) == set(get_args(get_type_hints(RefineConfig)["method"]))


def test_bad_preset_is_refused_before_torch_is_imported(tmp_path):
    cloud = _write_txt(tmp_path / "cloud.xyz", _cloud(500))
    for command in (["inspect", str(cloud)], ["register", str(cloud), str(cloud)]):
        script = ("import sys; from bufferx.tools.cli import main; "
                  f"code = main({command + ['--preset', 'nope']!r}); print(code, 'torch' in sys.modules)")
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
        assert proc.stdout.split() == ["2", "False"], (command, proc.stdout, proc.stderr)
        assert "--preset" in proc.stderr and "'nope'" in proc.stderr and "'lite'" in proc.stderr


def test_unknown_refine_names_the_option_and_its_choices(capsys):
    code, _, err = _main(capsys, "register", "a.ply", "b.ply", "--refine", "gicp")
    assert code == 2 and "--refine" in err and "'icp'" in err and "'none'" in err, err
    assert "config.refine" not in err and len(err.strip().splitlines()) == 1


def test_inspect_of_one_cloud_names_no_reference(tmp_path, capsys):
    cloud = _write_txt(tmp_path / "cloud.xyz", _cloud(3000))
    code, out, err = _main(capsys, "inspect", str(cloud))
    assert code == 0, err
    assert "voxel" in out and "reference cloud" not in out
    code, out, err = _main(capsys, "inspect", str(cloud), str(cloud))
    assert code == 0 and "reference cloud" in out, err


def test_inspect_reads_a_config_file_as_register_does(tmp_path, capsys):
    """--config FILE: the file's settings (over --preset) give the estimates; a bad file is one line, exit 2."""
    cloud = _write_txt(tmp_path / "cloud.xyz", _cloud(3000))
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"bootstrap": {"voxel_size": 0.125, "gravity_aligned": False}}))
    code, out, err = _main(capsys, "inspect", str(cloud), "--config", str(config), "--preset", "lite", "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["voxel_size"] == pytest.approx(0.125) and report["mode"] == "lrf"
    code, out, err = _main(capsys, "inspect", str(cloud), "--json")
    assert code == 0 and json.loads(out)["voxel_size"] != pytest.approx(0.125), err
    config.write_text(json.dumps({"bootstrap": {"voxel_sise": 0.125}}))
    code, out, err = _main(capsys, "inspect", str(cloud), "--config", str(config))
    assert code == 2 and out == "" and "voxel_sise" in err and len(err.strip().splitlines()) == 1


def test_register_many_counts_one_good_and_one_bad_pair(tmp_path, capsys, monkeypatch):
    import bufferx.tools.batch
    from bufferx.result import RegistrationResult

    class Identity:
        def register(self, source, target, *, seed=0):
            return RegistrationResult(
                T_target_source=np.eye(4), success=True, num_inliers=50, inlier_ratio=0.5, num_correspondences=100,
                voxel_size=0.05, radii={}, mode="lrf", scales_used=("middle",), solver="ransac", timings={},
                confidence=0.95)

    monkeypatch.setattr(bufferx.tools.batch, "_build_pipeline", lambda *args, **kwargs: Identity())
    _write_txt(tmp_path / "a.xyz", _cloud(500))
    (tmp_path / "pairs.csv").write_text("source,target\na.xyz,a.xyz\nmissing.xyz,a.xyz\n")
    out = tmp_path / "results.csv"
    code, stdout, err = _main(capsys, "register-many", str(tmp_path / "pairs.csv"), "--out", str(out), "--no-progress")
    assert code == 0, err
    summary = stdout.splitlines()[0]
    assert summary.startswith("2 pairs: 1 registered (1 successful), 1 error"), summary
    assert "this run: 2 run, 0 already in" in summary


def test_a_header_ordered_csv_reads_its_xyz_columns_through_the_cli(tmp_path, capsys):
    # issue 16: "r,g,b,x,y,z" used to be read with the colours as coordinates
    xyz = np.column_stack([np.random.default_rng(1).uniform(0, 4, (400, 2)), np.zeros(400)]) + [0, 0, 0.5]
    xyz[:, 2] += 0.05 * np.sin(xyz[:, 0] * 3)  # a gently curved floor, not a plane
    colours = np.random.default_rng(2).integers(0, 256, (400, 3))
    csv_path = tmp_path / "coloured.csv"
    np.savetxt(csv_path, np.column_stack([colours, xyz]), delimiter=",", header="r,g,b,x,y,z", comments="",
               fmt=["%d", "%d", "%d", "%.6f", "%.6f", "%.6f"])
    npy_path = tmp_path / "plain.npy"
    np.save(npy_path, xyz)
    reports = []
    for path in (csv_path, npy_path):
        code, out, _ = _main(capsys, "inspect", str(path), "--json")
        assert code == 0
        reports.append(json.loads(out))
    from_csv, from_npy = (r["clouds"]["source"] for r in reports)
    assert from_csv["points"] == from_npy["points"] == 400
    assert from_csv["sphericity"] == pytest.approx(from_npy["sphericity"], rel=1e-6)
    assert reports[0]["voxel_size"] == pytest.approx(reports[1]["voxel_size"], rel=1e-6)


def test_the_notes_say_the_unit_of_their_lengths():
    # "reaches 116 from its viewpoint": the notes' lengths are in the working frame, metres
    from bufferx.bootstrap.viewpoint import OverlapRegion

    text = OverlapRegion("target", 58.0, np.zeros(3), {"source": 38.6, "target": 116.0}).describe()
    assert "reaches 116 m from its viewpoint" in text and "the source 38.6 m" in text and "within 58 m" in text


def test_console_entry_flushes_its_output_and_keeps_the_exit_code(tmp_path):
    """The executable ends the process itself after ``main`` (no interpreter teardown): what a command printed to a
    pipe must still arrive whole, and the exit codes must be main's."""
    cloud = _write_txt(tmp_path / "cloud.xyz", _cloud(3000))
    script = "import sys; sys.argv[0] = 'bufferx'; from bufferx.tools.cli import console; console()"

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=300)

    inspected = run("inspect", str(cloud))
    in_process = subprocess.run([sys.executable, "-c", "import sys; from bufferx.tools.cli import main; "
                                 f"sys.exit(main(['inspect', {str(cloud)!r}]))"],
                                capture_output=True, text=True, timeout=300)
    assert inspected.returncode == in_process.returncode == 0, inspected.stderr
    assert inspected.stdout == in_process.stdout and "voxel" in inspected.stdout
    missing = run("register", str(tmp_path / "nope.ply"), str(cloud))
    assert missing.returncode == 2 and "nope.ply" in missing.stderr and missing.stdout == ""
    version = run("--version")
    assert version.returncode == 0 and version.stdout.startswith("bufferx ")
