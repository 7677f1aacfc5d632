"""The stage spinner of `bufferx register` / `bufferx demo`: on a terminal only, never with --json."""
from __future__ import annotations

import json

import numpy as np
import pytest

import bufferx.api
import bufferx.tools.progress
from bufferx.result import RegistrationResult
from bufferx.tools.cli import main

STAGES = ("input", "bootstrap", "features middle", "consensus")


@pytest.fixture
def fake_register(monkeypatch):
    """Replace the registration: record the progress argument, announce a few stages, return identity."""
    calls = []

    def register(source, target, *, progress=None, **kwargs):
        calls.append(progress)
        for stage in STAGES:
            if progress is not None:
                progress(stage)
        return RegistrationResult(
            T_target_source=np.eye(4), success=True, num_inliers=50, inlier_ratio=0.5, num_correspondences=100,
            voxel_size=0.05, radii={}, mode="lrf", scales_used=("middle",), solver="ransac",
            timings={"total": 0.1}, confidence=0.95)

    monkeypatch.setattr(bufferx.api, "register", register)
    return calls


@pytest.fixture
def clouds(tmp_path):
    points = np.random.default_rng(0).uniform(-1, 1, (300, 3))
    np.savetxt(tmp_path / "a.xyz", points)
    np.savetxt(tmp_path / "b.xyz", points)
    return str(tmp_path / "a.xyz"), str(tmp_path / "b.xyz")


def _terminal(monkeypatch, value: bool) -> None:
    monkeypatch.setattr(bufferx.tools.progress, "stderr_is_terminal", lambda: value)


def test_register_on_a_terminal_shows_each_stage(monkeypatch, capsys, fake_register, clouds):
    _terminal(monkeypatch, True)
    assert main(["register", *clouds]) == 0
    assert len(fake_register) == 1 and callable(fake_register[0])
    captured = capsys.readouterr()
    for stage in STAGES:
        assert f"bufferx register: {stage}" in captured.err
    assert "bufferx register:" not in captured.out and "T_target_source" in captured.out


@pytest.mark.parametrize("terminal, args", [(True, ["--json"]), (False, []), (False, ["--json"])])
def test_register_with_json_or_piped_shows_nothing(monkeypatch, capsys, fake_register, clouds, terminal, args):
    _terminal(monkeypatch, terminal)
    assert main(["register", *clouds, *args]) == 0
    assert fake_register == [None]
    captured = capsys.readouterr()
    assert captured.err == ""
    if args:
        assert json.loads(captured.out)["success"] is True and len(captured.out.splitlines()) == 1


def test_the_real_check_sees_a_pipe(capsys):
    assert bufferx.tools.progress.stderr_is_terminal() is False  # pytest captures stderr: not a terminal
    with bufferx.tools.progress.stage_spinner() as progress:
        assert progress is None


@pytest.mark.parametrize("terminal", [True, False])
def test_demo_shows_stages_on_a_terminal_only(monkeypatch, capsys, fake_register, tmp_path, terminal):
    _terminal(monkeypatch, terminal)
    assert main(["demo", "--plot", str(tmp_path / "demo.png")]) == 0
    captured = capsys.readouterr()
    assert callable(fake_register[0]) is terminal
    assert ("bufferx demo: bootstrap" in captured.err) is terminal
    if not terminal:
        assert captured.err == ""
    assert "BSD-3-Clause" in " ".join(captured.out.split()) and "fast_gicp" in captured.out
