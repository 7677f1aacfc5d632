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
