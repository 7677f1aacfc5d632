"""bufferx align --sequence (tools/align/sequence.py) and the loop scan sets, through the command line.

The registrations come from a stand-in pipeline (the exact relative pose of the scans, or a wrong one where a
test says so), put in place of the loaded model; everything else is the command as a user runs it.
"""
from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bufferx.feature_cache import cloud_fingerprint
from bufferx.geometry import invert_transform, make_transform, transform_errors
from bufferx.io import write_points
from bufferx.tools.align.outputs import read_edges_csv, read_poses_csv
from bufferx.tools.cli import main

HALF_TURN = make_transform(Rotation.from_euler("z", 180, degrees=True).as_matrix(), np.zeros(3))


class Stand:
    """A pipeline stand-in: ``register`` answers the exact T_target_source of two scans (found by fingerprint),
    except ``flipped`` scans, whose every edge carries a half turn about the scan's own z (a scan that looks
    alike turned round), the right pose then an alternative when ``alternatives``. ``drift_deg``: a yaw bias
    per step of every edge up to two steps long (odometry drift; longer edges exact). Records the calls."""

    feature_cache = None

    def __init__(self, scans, poses, flipped=(), alternatives=True, drift_deg=0.0):
        self.index = {cloud_fingerprint(s): k for k, s in enumerate(scans)}
        self.poses, self.flipped, self.alternatives = poses, set(flipped), alternatives
        self.drift = make_transform(Rotation.from_euler("z", drift_deg, degrees=True).as_matrix(), np.zeros(3))
        self.calls = []

    def register(self, source, target, seed=0):
        i, j = self.index[cloud_fingerprint(np.asarray(source))], self.index[cloud_fingerprint(np.asarray(target))]
        self.calls.append((i, j))
        T = invert_transform(self.poses[j]) @ self.poses[i]
        if abs(i - j) <= 2:
            T = np.linalg.matrix_power(self.drift, abs(i - j)) @ T
        shown = T
        if i in self.flipped:
            shown = shown @ HALF_TURN
        if j in self.flipped:
            shown = invert_transform(HALF_TURN) @ shown
        others = (SimpleNamespace(T_target_source=T),) if self.alternatives and shown is not T else ()
        return SimpleNamespace(T_target_source=shown, confidence=0.97, success=True, num_inliers=200,
                               failure_reason=None, alternatives=others)


def _walk(n: int, step: float = 3.0) -> list[np.ndarray]:
    """T_world_scan of a slow drive along x, a few degrees of yaw between scans."""
    yaw = np.cumsum(np.r_[0.0, np.full(n - 1, 4.0)])
    return [make_transform(Rotation.from_euler("z", a, degrees=True).as_matrix(), [step * k, 0.3 * np.sin(k), 0.0])
            for k, a in enumerate(yaw)]


def _scans(tmp_path: Path, n: int) -> tuple[list[str], list[np.ndarray]]:
    """n small distinct clouds as files, with a pose each (the stand-in needs only their fingerprints)."""
    rng = np.random.default_rng(0)
    files = []
    for k in range(n):
        files.append(str(write_points(tmp_path / f"scan_{k:02d}.npy", rng.uniform(-5, 5, size=(400, 3)))))
    return files, _walk(n)


def _stand_in(monkeypatch, stand: Stand) -> None:
    import bufferx.tools.align.registration as registration

    monkeypatch.setattr(registration, "load_pipeline", lambda cfg, entries: stand)


def _errors(out: Path, files, poses) -> dict[int, tuple[float, float]]:
    found = read_poses_csv(out / "poses.csv")
    return {files.index(name): transform_errors(T, poses[files.index(name)]) for name, T in found.items()}


def _align(files, out, *extra) -> dict:
    args = ["align", *files, "--out", str(out), "--json", "--no-progress", "--preset", "lite", "--units", "m", *extra]
    assert main(args) == 0
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("sequence", [False, True])
def test_sequence_picks_the_alternative_of_a_half_turned_scan(tmp_path, monkeypatch, capsys, sequence):
    """Scan 4 looks alike turned round: every edge of it half-turned, all consistent with one another, so the
    cycle check keeps them and the scan lands turned round; --sequence picks each edge's alternative."""
    files, poses = _scans(tmp_path, 8)
    _stand_in(monkeypatch, Stand([np.load(f) for f in files], poses, flipped={4}))
    summary = _align(files, tmp_path / "out", *(["--sequence"] if sequence else []))
    errors = _errors(tmp_path / "out", files, poses)
    assert all(rre < 1e-3 for k, (_, rre) in errors.items() if k != 4)
    if not sequence:  # what --sequence is for: the half-turned scan is placed turned round
        assert errors[4][1] > 170 and summary["sequence"] is None
        return
    assert errors[4][1] < 1e-3 and errors[4][0] < 1e-3
    assert summary["sequence"]["alternatives_picked"] == 7 and summary["sequence"]["rejected"] == 0
    rows = {(Path(r["source"]).name, Path(r["target"]).name): r for r in read_edges_csv(tmp_path / "out" / "edges.csv")}
    row = rows[("scan_04.npy", "scan_03.npy")]
    assert row["used"] == "1" and "alternative pose" in row["reason"] and row["T_alternative"]
    # resumed: the file holds the picked pose, its first one the alternative; the same choice again
    again = _align(files, tmp_path / "out", "--sequence")
    assert again["registrations"]["ran"] == 0 and _errors(tmp_path / "out", files, poses)[4][1] < 1e-3


def test_sequence_drops_half_turned_edges_without_an_alternative(tmp_path, monkeypatch):
    """No alternative to pick: the half-turned edges are not used and the scan is reported, not guessed."""
    files, poses = _scans(tmp_path, 8)
    _stand_in(monkeypatch, Stand([np.load(f) for f in files], poses, flipped={4}, alternatives=False))
    summary = _align(files, tmp_path / "out", "--sequence")
    assert summary["unaligned"] == [files[4]]
    assert all(rre < 1e-3 for _, rre in _errors(tmp_path / "out", files, poses).values())
    rows = read_edges_csv(tmp_path / "out" / "edges.csv")
    dropped = [r for r in rows if "scan_04" in r["source"] + r["target"]]
    assert len(dropped) == 7 and all(r["used"] == "0" and r["reason"].startswith("sequence:") for r in dropped)


def test_sequence_errors_are_one_line(tmp_path, capsys):
    for bad in ("0", "180", "-5"):
        assert main(["align", "a.ply", "b.ply", "--out", str(tmp_path), "--sequence", "--max-step-turn", bad]) == 2
        err = capsys.readouterr().err
        assert "sequence_turn_deg" in err and len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------- a loop
def test_synth_set_loop_meets_its_start_and_refuses_a_loop_too_short(tmp_path, capsys):
    pytest.importorskip("open3d")
    assert main(["synth-set", "--out", str(tmp_path / "loop"), "--n", "16", "--kind", "loop", "--seed", "1",
                 "--resolution", "0.3"]) == 0
    truth = list(read_poses_csv(tmp_path / "loop" / "poses.csv").values())
    steps = [np.linalg.norm(truth[k + 1][:3, 3] - truth[k][:3, 3]) for k in range(15)]
    closing = np.linalg.norm(truth[0][:3, 3] - truth[-1][:3, 3])
    assert closing < 1.5 * max(steps) and max(np.linalg.norm(T[:3, 3]) for T in truth) > 3 * max(steps)
    # the drive turns round: halfway it heads back
    assert transform_errors(truth[8], np.eye(4))[1] > 120
    assert main(["synth-set", "--out", str(tmp_path / "short"), "--n", "3", "--kind", "loop"]) == 2
    assert "too short" in capsys.readouterr().err


def test_the_loop_edge_is_found_used_and_corrects_the_drift(tmp_path, monkeypatch):
    """Odometry edges drifting 0.7 deg a step; the candidate search finds the edge closing the loop, the graph uses
    it, and the last scan ends closer to its pose than the chained odometry puts it."""
    pytest.importorskip("open3d")
    from bufferx.synth.scan_sets import make_scan_set, write_scan_set

    set_dir = tmp_path / "loop"
    write_scan_set(set_dir, make_scan_set(1, "loop", 16, max_points=3000))
    files = sorted(str(p) for p in (set_dir / "clouds").glob("*.ply"))
    truth = [read_poses_csv(set_dir / "poses.csv")[f"clouds/{Path(f).name}"] for f in files]
    stand = Stand([np.asarray(__import__("bufferx").io.read_points(f)) for f in files], truth, drift_deg=0.7)
    _stand_in(monkeypatch, stand)
    _align(files, tmp_path / "out", "--sequence")
    closing = [(i, j) for i, j in stand.calls if i - j > 2 and (i >= 13 and j <= 2)]
    assert closing, stand.calls  # the loop candidates reach back to the start
    rows = read_edges_csv(tmp_path / "out" / "edges.csv")
    names = {f: k for k, f in enumerate(files)}
    used = [r for r in rows if names[r["source"]] >= 13 and names[r["target"]] <= 2 and r["used"] == "1"]
    assert used
    chained = np.eye(4)
    for k in range(1, 16):
        chained = chained @ stand.drift @ invert_transform(truth[k - 1]) @ truth[k]
    found = read_poses_csv(tmp_path / "out" / "poses.csv")[files[-1]]
    _, rre_chained = transform_errors(chained, truth[-1])
    _, rre_found = transform_errors(found, truth[-1])
    assert rre_chained > 10 and rre_found < 0.3 * rre_chained


def test_a_resumed_sequence_registers_no_new_loop_pairs(tmp_path, monkeypatch):
    """More than 12 scans: neighbours, then loop candidates; a rerun finds every pair done and adds none."""
    files, _ = _scans(tmp_path, 16)
    poses = _walk(16, step=1.0)  # scans 1 m apart: more loop candidates than the 2 a scan takes
    stand = Stand([np.load(f) for f in files], poses)
    _stand_in(monkeypatch, stand)
    first = _align(files, tmp_path / "out", "--sequence")
    assert any(i - j > 2 for i, j in stand.calls)  # loop candidates were registered
    stand.calls.clear()
    again = _align(files, tmp_path / "out", "--sequence")
    assert stand.calls == [] and again["registrations"]["ran"] == 0
    assert again["registrations"]["pairs"] == first["registrations"]["pairs"]


@pytest.mark.slow
def test_lite_closes_a_simulated_loop(tmp_path):
    """The real pipeline (lite) on a small simulated loop with --sequence: the edge back to the start is found
    and used, and every scan is within 2 m / 5 deg of its exact pose."""
    pytest.importorskip("open3d")
    set_dir = tmp_path / "loop"
    assert main(["synth-set", "--out", str(set_dir), "--n", "16", "--kind", "loop", "--seed", "0",
                 "--resolution", "0.5"]) == 0
    files = sorted(str(p) for p in (set_dir / "clouds").glob("*.ply"))
    truth = [read_poses_csv(set_dir / "poses.csv")[f"clouds/{Path(f).name}"] for f in files]
    assert main(["align", *files, "--out", str(tmp_path / "out"), "--preset", "lite", "--sequence", "--json",
                 "--no-progress"]) == 0
    names = {f: k for k, f in enumerate(files)}
    rows = read_edges_csv(tmp_path / "out" / "edges.csv")
    assert any(names[r["source"]] >= 13 and names[r["target"]] <= 2 and r["used"] == "1" for r in rows)
    found = read_poses_csv(tmp_path / "out" / "poses.csv")
    assert len(found) == 16
    for name, T in found.items():
        rte, rre = transform_errors(T, truth[names[name]])
        assert rte < 2.0 and rre < 5.0, (name, rte, rre)
