"""Every script in examples/ runs as a user would run it (a subprocess) and prints what it promises.

One full registration in this file: register_two_files.py on the shipped demo pair written as files;
open3d_pictures.py then reuses the transform it saved (its --transform option).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bufferx.tools.demo import demo_pair
from bufferx.geometry import transform_errors, transform_points
from bufferx.io import read_points, read_transform, write_points

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
REGISTRATION_TIMEOUT_S = 900  # ~20-30 s on 2 free cores; generous for a machine shared with other jobs


def run_example(name: str, *args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg"}  # no display, ever
    return subprocess.run([sys.executable, str(EXAMPLES / name), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def _printed_matrix(stdout: str) -> np.ndarray:
    """The 4 x 4 matrix printed under the 'T_target_source' line."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("T_target_source")) + 1
    rows = [[float(v) for v in re.sub(r"[\[\]]", " ", line).split()] for line in lines[start:start + 4]]
    return np.array(rows)


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory) -> tuple[Path, Path, np.ndarray, Path]:
    folder = tmp_path_factory.mktemp("examples")
    source, target, T_target_source, _ = demo_pair()
    return (write_points(folder / "source.ply", source), write_points(folder / "target.pcd", target),
            T_target_source, folder)


@pytest.fixture(scope="module")
def registered(demo_files) -> tuple[subprocess.CompletedProcess, Path]:
    source_path, target_path, _, folder = demo_files
    saved = folder / "T_target_source.txt"
    proc = run_example("register_two_files.py", str(source_path), str(target_path), "-o", str(saved),
                       cwd=folder, timeout=REGISTRATION_TIMEOUT_S)
    return proc, saved


def test_every_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == ["open3d_pictures.py", "register_two_files.py"]


@pytest.mark.slow
def test_register_two_files_prints_and_saves_the_transform(demo_files, registered):
    _, _, T_target_source_true, _ = demo_files
    proc, saved = registered
    assert proc.returncode == 0, proc.stderr[-3000:]
    printed = _printed_matrix(proc.stdout)
    np.testing.assert_allclose(printed, read_transform(saved), atol=1e-6)  # printed with 6 decimals
    rte, rre_deg = transform_errors(read_transform(saved), T_target_source_true)
    assert rte < 0.1 and rre_deg < 2.0, (rte, rre_deg)
    assert "success: True" in proc.stdout and re.search(r"inliers: \d+ of \d+ matches", proc.stdout)
    assert re.search(r"estimated voxel size: 0\.\d{4}", proc.stdout)


def test_register_two_files_wants_both_files_or_none(tmp_path):
    proc = run_example("register_two_files.py", "only_one.ply", cwd=tmp_path)
    assert proc.returncode == 2 and "give both SOURCE and TARGET" in proc.stderr


@pytest.mark.slow
def test_open3d_pictures_with_a_saved_transform(demo_files, registered):
    pytest.importorskip("open3d")
    source_path, target_path, _, folder = demo_files
    proc, saved = registered
    assert proc.returncode == 0, "register_two_files.py failed; see its test"
    out = folder / "pictures"
    proc = run_example("open3d_pictures.py", str(source_path), str(target_path), "--out", str(out),
                       "--transform", str(saved), cwd=folder)
    assert proc.returncode == 0, proc.stderr[-3000:]
    written = {Path(line.removeprefix("wrote ")).name for line in proc.stdout.splitlines() if line.startswith("wrote ")}
    assert written == {"registration.png", "registration.html", "source_aligned.ply"}
    assert (out / "registration.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (out / "registration.html").read_text(encoding="utf-8")
    assert "T_target_source.txt" in page and "://" not in page
    expected = transform_points(read_transform(saved), read_points(source_path))
    np.testing.assert_allclose(read_points(out / "source_aligned.ply"), expected, atol=1e-9)
