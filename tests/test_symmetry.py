"""Symmetric shapes: the poses that fit alike in the result (register's JSON and note), the benchmark's score
right up to symmetry beside the strict one, and the simulated pairs' identifiability oracle."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bufferx.config import VerificationConfig
from bufferx.geometry import invert_transform, make_transform, rotation_error_deg, rotation_z, transform_points
from bufferx.io import write_points
from bufferx.verification import ALIKE_MAX_Z, check_pose
from scenes import box_scene, candlestick  # noqa: E402
from scipy.spatial.transform import Rotation

PAIRS_HEADER = "case_id,domain,source,target,T_target_source,gt_kind,success_rte,success_rre_deg,note\n"
# source frame -> target frame: tipped, turned and moved, so the candlestick's axis is no axis of the source frame
T_GT = make_transform(Rotation.from_euler("xyz", [30, -20, 70], degrees=True).as_matrix(), [0.1, -0.05, 0.2])


def candlestick_pair(seed: int = 0, n: int = 5000) -> tuple[np.ndarray, np.ndarray]:
    """(source (n, 3), target (n, 3)): two independent samplings of one candlestick; T_GT maps the source onto it."""
    rng = np.random.default_rng(seed)
    target = candlestick(rng, n)
    return transform_points(invert_transform(T_GT), candlestick(rng, n)), target


def about_axis(degrees: float) -> np.ndarray:
    """(4, 4): a turn about the candlestick's axis (the target frame's z axis)."""
    return make_transform(rotation_z(np.radians(degrees)), np.zeros(3))


def run_cli(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("bufferx")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "bufferx.tools.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def test_check_pose_lists_a_rival_that_fits_alike_and_not_one_that_fits_worse():
    """A turn about the candlestick's axis fits as well as the pose: listed; a turn of a room does not."""
    source, target = candlestick_pair()
    voxel = 0.004
    check = check_pose(source, target, T_GT, about_axis(90.0) @ T_GT, voxel, VerificationConfig())
    assert check.rival_distinct and abs(check.rival_advantage) <= ALIKE_MAX_Z
    (alike,) = check.alike
    # the verification may slide the rival a little about the axis: a turn costs it nothing there
    assert alike.rotation_deg == pytest.approx(90.0, abs=10.0) and alike.overlap == pytest.approx(check.overlap, abs=0.05)
    room = box_scene(np.random.default_rng(0), 3000)
    turned = make_transform(rotation_z(np.pi / 2), [0.5, 0.0, 0.0])
    away = check_pose(room, room, np.eye(4), turned, 0.03, VerificationConfig())
    assert away.rival_distinct and away.alike == ()
    unverified = check_pose(source, target, T_GT, about_axis(90.0) @ T_GT, voxel, VerificationConfig(enabled=False))
    assert len(unverified.alike) == 1 and unverified.alike[0].T_target_source is not None


def test_register_lists_the_pose_turned_about_the_axis_of_a_solid_of_revolution(tmp_path):
    """Through the CLI: the JSON carries the alternative (input frame, its overlap, rotation about the axis) and
    the note says in words that the poses fit alike; the alternative maps the source onto the target too."""
    source, target = candlestick_pair()
    write_points(tmp_path / "source.ply", source)
    write_points(tmp_path / "target.ply", target)
    done = run_cli("register", str(tmp_path / "source.ply"), str(tmp_path / "target.ply"), "--json")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["alternatives"], result["evidence"]
    alternative = result["alternatives"][0]
    T_alt, T = np.array(alternative["T_target_source"]), np.array(result["T_target_source"])
    assert rotation_error_deg(T_alt[:3, :3], T[:3, :3]) == pytest.approx(alternative["rotation_deg"], abs=1e-6)
    assert alternative["rotation_deg"] > 10.0 and abs(alternative["advantage"]) <= ALIKE_MAX_Z
    # a turn about the candlestick's axis: the z axis of the target frame, either sign
    assert abs(alternative["axis"][2]) > 0.95
    assert alternative["overlap"] == pytest.approx(result["evidence"]["overlap"], abs=0.05)
    from scipy.spatial import cKDTree

    on_target = cKDTree(target).query(transform_points(T_alt, source))[0]
    assert np.median(on_target) < 0.005
    (note,) = [n for n in result["notes"] if "fit alike" in n]
    assert note.startswith("2 poses fit alike") and "symmetric" in note


@pytest.fixture
def posing_methods():
    """Benchmark methods that return the truth, the truth turned about the candlestick's axis, and the truth
    tipped over (about the x axis through the candlestick's middle); removed afterwards."""
    from bufferx.bench import methods as M

    tip = make_transform(Rotation.from_euler("x", 90, degrees=True).as_matrix(), np.zeros(3))
    centre = make_transform(np.eye(3), [0.0, 0.0, 0.15])
    poses = {"truth": T_GT, "turned": about_axis(120.0) @ T_GT, "tipped": centre @ tip @ invert_transform(centre) @ T_GT}
    for name, T in poses.items():
        M.register_method(name)(type(name, (M.Method,), {
            "run": lambda self, source, target, *, voxel_size, seed, T=T: M.MethodOutput(T, None, {})}))
    yield list(poses)
    for name in poses:
        M._METHODS.pop(name)


def test_benchmark_counts_a_pose_turned_about_the_axis_right_up_to_symmetry_only(tmp_path, posing_methods):
    """Through `bufferx benchmark pairs`: the turned pose is strictly wrong and right up to symmetry, the tipped
    one wrong both ways, the truth right both ways; the summary reports the two rates in separate columns."""
    from typer.testing import CliRunner
    import typer

    from bufferx.bench.runner import read_results_csv
    from bufferx.tools.commands.benchmark import benchmark_command

    source, target = candlestick_pair()
    write_points(tmp_path / "s.ply", source)
    write_points(tmp_path / "t.ply", target)
    numbers = " ".join(f"{v:.12g}" for v in T_GT.reshape(-1))
    (tmp_path / "pairs.csv").write_text(PAIRS_HEADER + f"c0,object_scan,s.ply,t.ply,{numbers},exact,0.015,15,\n")
    app = typer.Typer()
    app.command()(benchmark_command)
    out = tmp_path / "res"
    done = CliRunner().invoke(app, ["pairs", str(tmp_path / "pairs.csv"), "--methods", ",".join(posing_methods),
                                    "--out", str(out), "--workers", "0", "--json"])
    assert done.exit_code == 0, done.output
    rows = {r["method"]: (r["success"], r["success_sym"]) for r in read_results_csv(out / "results.csv")}
    assert rows == {"truth": ("1", "1"), "turned": ("0", "1"), "tipped": ("0", "0")}
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    rates = {g["method"]: (g["success_rate"], g["success_sym_rate"]) for g in summary["groups"]}
    assert rates == {"truth": (1.0, 1.0), "turned": (0.0, 1.0), "tipped": (0.0, 0.0)}
    markdown = (out / "summary.md").read_text()
    assert "| success % | up to symmetry % |" in markdown and "| turned | 1 | 0.0 | 100.0 |" in markdown


def test_the_plain_reason_names_the_poses_that_fit_alike_first():
    """An unsuccessful result with an alternative: the plain reason leads with it, in words and figures."""
    from types import SimpleNamespace

    from bufferx.result import AlternativePose
    from bufferx.tools.explain import plain_reason

    alternative = AlternativePose(about_axis(180.0), 0.80, 0.4, 180.0, np.array([0.0, 0.0, 1.0]), 0.02)
    evidence = SimpleNamespace(overlap=0.81, rival_support=0.3, valid=True, num_correspondences=400,
                               num_consensus=40, scale_agreement=1.0, num_scales=3, constraint=0.01)
    result = SimpleNamespace(success=False, confidence=0.4, failure_reason="consensus margin 0.9", evidence=evidence,
                             scales_used=("global", "middle", "local"), alternatives=(alternative,))
    text = plain_reason(result)
    assert text.startswith("2 poses fit alike (overlap 0.81 vs 0.80, 180 deg apart about the axis (0.00, 0.00, 1.00)")
    assert "symmetric" in text and "also" in text  # the consensus margin's own sentence follows
    assert "fit alike" not in plain_reason(SimpleNamespace(**{**vars(result), "alternatives": ()}))
    named = SimpleNamespace(**{**vars(result), "failure_reason": "the scales disagree; ambiguous: a different pose"})
    assert plain_reason(named).startswith("2 poses fit alike")  # first even when the reason names it second


def test_the_identifiability_oracle_finds_the_candlesticks_turns_and_none_on_an_asymmetric_room():
    from bufferx.synth.identifiability import identifiability, object_axes

    source, target = candlestick_pair()
    centre, axes = object_axes(target)
    verdict = identifiability(source, target, T_GT, centre, axes, 0.004)
    assert not verdict.identifiable and verdict.candidates == 33 + 59  # principal-axis turns, icosahedral group
    assert all(a.rotation_deg > 10.0 and a.distance <= a.truth_distance + 0.005 for a in verdict.alike)
    # the turns about the axis (11 of them) fit alike, and group turns that refine onto one
    assert len(verdict.alike) >= 8 and verdict.to_dict()["alike"][0]["rotation_deg"] == verdict.alike[0].rotation_deg
    rng = np.random.default_rng(1)
    room, room_again = box_scene(rng, 3000), box_scene(rng, 3000)
    centre, axes = object_axes(room_again)
    assert identifiability(room, room_again, np.eye(4), centre, axes, 0.05).identifiable


def test_check_pose_reports_verify_pose_of_the_pose_and_of_its_rival():
    from bufferx.verification import TargetSurface, strided_sample, verify_pose

    source, target = candlestick_pair()
    voxel, cfg = 0.004, VerificationConfig()
    T_rival = about_axis(90.0) @ T_GT
    check = check_pose(source, target, T_GT, T_rival, voxel, cfg)
    surface = TargetSurface(target, cfg.normal_neighbours)
    sample = strided_sample(source, cfg.max_points)
    first = verify_pose(sample, surface, T_GT, voxel, cfg)
    second = verify_pose(sample, surface, T_rival, voxel, cfg)
    np.testing.assert_array_equal(check.verification.T_target_source, first.T_target_source)
    assert check.verification.overlap == first.overlap
    assert check.rival_overlap == second.overlap
