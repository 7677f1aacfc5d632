"""Registration from a known rough pose (``init=`` / ``--init``, docs/ALGORITHM.md section 18): a right pose
perturbed comes back right and judged, on the local path, in the input frames and units; a far-off pose falls
back to the global registration with a note; malformed poses and files are refused with one clear message."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bufferx import BufferXConfig
from bufferx.errors import ConfigError
from bufferx.geometry import transform_errors
from bufferx.pipeline import BufferX
from oracles import oracle_pipeline
from test_cli import DATA, run_cli

KITTI = "outdoor_lidar_kitti00_000010_to_000000"


def offset_pose(T: np.ndarray, degrees: float, translation: float, seed: int = 0) -> np.ndarray:
    """T (4, 4) turned by ``degrees`` about a random axis and moved by ``translation`` along a random direction."""
    rng = np.random.default_rng(seed)
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = Rotation.from_rotvec(axis * math.radians(degrees)).as_matrix() @ out[:3, :3]
    out[:3, 3] += translation * direction
    return out


@pytest.fixture(scope="module")
def lidar_pair():
    from bufferx.synth.pairs import make_pair

    return make_pair(2, kind="outdoor_lidar")


def _radius(points: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def test_perturbed_right_pose_comes_back_right_and_judged_locally(lidar_pair):
    pair = lidar_pair
    T_init = offset_pose(pair.T_target_source, 3.0, 0.02 * _radius(pair.source))
    stages: list[str] = []
    result = BufferX().register(pair.source, pair.target, init=T_init, progress=stages.append)
    rte, rre = transform_errors(result.T_target_source, pair.T_target_source)
    assert result.initial_pose is not None and result.initial_pose.path == "local", result.initial_pose
    assert result.success and 0.0 < result.confidence <= 1.0 and result.failure_reason is None
    assert rre < 1.0 and rte < 0.01 * _radius(pair.source), (rte, rre)
    assert (result.mode, result.solver, result.scales_used) == ("local", "point_to_plane_icp", ())
    assert stages == ["input", "bootstrap", "local"]  # no feature, matching or network stage
    assert result.verification is not None and result.verification.accepted
    assert result.evidence.overlap == pytest.approx(result.verification.overlap)
    assert any("registered locally" in note for note in result.notes)
    start = result.initial_pose
    np.testing.assert_allclose(start.T_init, T_init)
    assert start.local_success and start.global_rotation_deg is None
    assert start.rotation_deg == pytest.approx(transform_errors(result.T_target_source, T_init)[1], abs=1e-6)
    record = json.loads(json.dumps(result.to_dict()))
    assert record["initial_pose"]["path"] == "local" and record["mode"] == "local"


def test_the_initial_pose_is_read_in_the_input_frames_and_units(lidar_pair):
    """Far from the origin and in millimetres: the pose given and the pose returned are both between the input
    frames, in the input units (the working frame's offset and scale are undone both ways)."""
    pair = lidar_pair
    shift = np.array([4.5e5, 5.3e6, 120.0])
    source, target = (pair.source + shift) * 1000.0, (pair.target + shift) * 1000.0

    def shifted_mm(T: np.ndarray) -> np.ndarray:  # the same motion between the shifted millimetre frames
        out = T.copy()
        out[:3, 3] = (T[:3, 3] + shift - T[:3, :3] @ shift) * 1000.0
        return out

    T_init = shifted_mm(offset_pose(pair.T_target_source, 3.0, 0.02 * _radius(pair.source)))
    config = BufferXConfig().replace(input={"units": "mm"})
    result = BufferX(config).register(source, target, init=T_init)
    assert result.initial_pose.path == "local" and result.success
    R, t = result.T_target_source[:3, :3], result.T_target_source[:3, 3]
    back = np.eye(4)  # the returned pose between the original metre frames (RTE far from the origin is no measure)
    back[:3, :3], back[:3, 3] = R, t / 1000.0 - shift + R @ shift
    rte, rre = transform_errors(back, pair.T_target_source)
    assert rre < 1.0 and rte < 0.01 * _radius(pair.source), (rte, rre)


def test_the_local_path_loads_no_network_runtime():
    """Neither torch nor ONNX Runtime is imported when the local registration is judged a success."""
    from test_lazy_torch import run_without_torch

    out = run_without_torch("""
        import sys
        import numpy as np
        from bufferx.pipeline import BufferX
        from bufferx.synth.pairs import make_pair

        pair = make_pair(2, kind="outdoor_lidar")
        result = BufferX().register(pair.source, pair.target, init=pair.T_target_source)
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "onnxruntime"))
        assert result.initial_pose.path == "local" and result.success, result.initial_pose
        assert not loaded, loaded
        print("ok")
    """)
    assert out.strip() == "ok"


def test_a_far_off_pose_falls_back_to_the_global_registration_with_a_note(lidar_pair):
    pair = lidar_pair
    T_init = offset_pose(pair.T_target_source, 90.0, 0.5 * _radius(pair.source), seed=1)
    config = BufferXConfig().replace(keypoints={"num_keypoints": 300})
    result = oracle_pipeline(pair, config).register(pair.source, pair.target, init=T_init)
    start = result.initial_pose
    assert start.path == "global" and not start.local_success and start.local_failure_reason
    assert result.mode != "local" and result.scales_used  # the global registration's result
    # exactly the global registration's pose (same seed), not the start
    plain = oracle_pipeline(pair, config).register(pair.source, pair.target)
    np.testing.assert_array_equal(result.T_target_source, plain.T_target_source)
    assert result.confidence == plain.confidence and result.success == plain.success
    note = next(note for note in result.notes if "registered globally instead" in note)
    assert "not judged a success by the local registration" in note
    assert start.global_rotation_deg == pytest.approx(transform_errors(result.T_target_source, T_init)[1], abs=1e-6)
    assert f"{start.global_rotation_deg:.1f} deg" in note and start.global_rotation_deg > 80.0
    assert result.timings["local"] > 0.0 and result.timings["total"] >= result.timings["local"]


@pytest.mark.parametrize("init, words", [
    (np.eye(3), "shape (3, 3)"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, "x"], [0, 0, 0, 1]], "matrix of numbers"),
    (np.diag([1.0, 1.0, 1.0, 2.0]), "last row"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
    (np.full((4, 4), np.nan), "NaN"),
])
def test_a_malformed_initial_pose_is_refused(init, words, lidar_pair):
    with pytest.raises(ConfigError, match="init") as error:
        BufferX().register(lidar_pair.source, lidar_pair.target, init=init)
    assert words in str(error.value)


def test_a_3x4_initial_pose_is_the_4x4_with_its_last_row(lidar_pair):
    pair = lidar_pair
    T_init = offset_pose(pair.T_target_source, 3.0, 0.02 * _radius(pair.source))
    full = BufferX().register(pair.source, pair.target, init=T_init)
    short = BufferX().register(pair.source, pair.target, init=T_init[:3].tolist())
    np.testing.assert_array_equal(full.T_target_source, short.T_target_source)


def test_the_optional_refinement_runs_after_the_local_pose(lidar_pair):
    pytest.importorskip("open3d")
    pair = lidar_pair
    T_init = offset_pose(pair.T_target_source, 3.0, 0.02 * _radius(pair.source))
    config = BufferXConfig().replace(refine={"method": "icp"})
    result = BufferX(config).register(pair.source, pair.target, init=T_init)
    assert result.initial_pose.path == "local" and result.refinement is not None
    np.testing.assert_allclose(result.refinement.T_target_source_global, result.initial_pose.local_T_target_source)
    assert "refine" in result.timings
    assert transform_errors(result.T_target_source, pair.T_target_source)[1] < 1.0


def _kitti() -> tuple[str, str, np.ndarray]:
    import csv

    with open(DATA / "pairs.csv", newline="") as handle:
        row = next(r for r in csv.DictReader(handle) if r["case_id"] == KITTI)
    T = np.array([float(v) for v in row["T_target_source"].split()]).reshape(4, 4)
    return str(DATA / row["source"]), str(DATA / row["target"]), T


needs_data = pytest.mark.skipif(not (DATA / "pairs.csv").exists(), reason="shared pairs not present")


@needs_data
def test_cli_init_from_a_kitti_pose_4_deg_and_1_3_m_off_is_registered_locally(tmp_path):
    source, target, T_gt = _kitti()
    T_init = offset_pose(T_gt, 4.0, 1.3)
    path = tmp_path / "init.txt"
    path.write_text("# a rough pose\n" + "\n".join(" ".join(repr(float(v)) for v in row) for row in T_init) + "\n")
    proc = run_cli("register", source, target, "--init", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout)
    rte, rre = transform_errors(np.array(record["T_target_source"]), T_gt)
    assert record["initial_pose"]["path"] == "local" and record["success"], record["initial_pose"]
    assert rte < 2.0 and rre < 5.0, (rte, rre)  # the KITTI bounds
    one_line = tmp_path / "one_line.txt"  # 16 numbers on one line give the same pose
    one_line.write_text(" ".join(repr(float(v)) for v in T_init.ravel()) + "\n")
    proc = run_cli("register", source, target, "--init", str(one_line))
    assert proc.returncode == 0, proc.stderr
    assert "registered locally from --init" in proc.stdout


@needs_data
def test_cli_init_far_off_falls_back_with_the_note(tmp_path):
    source, target, T_gt = _kitti()
    path = tmp_path / "far.txt"
    path.write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in offset_pose(T_gt, 40.0, 8.0)[:3]) + "\n")
    proc = run_cli("register", source, target, "--init", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout)
    assert record["initial_pose"]["path"] == "global" and record["success"]
    assert any("registered globally instead" in note for note in record["notes"])
    rte, rre = transform_errors(np.array(record["T_target_source"]), T_gt)
    assert rte < 2.0 and rre < 5.0, (rte, rre)


def test_cli_malformed_init_files_exit_2_with_one_line(tmp_path):
    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, np.random.default_rng(0).uniform(-1, 1, (2000, 3)))
    cases = {
        "missing": (tmp_path / "nope.txt", None, "nope.txt"),
        "words": (tmp_path / "words.txt", "1 0 0 0\n0 1 0 zero\n0 0 1 0\n0 0 0 1\n", "non-numeric"),
        "count": (tmp_path / "nine.txt", "1 0 0\n0 1 0\n0 0 1\n", "9 numbers"),
        "not_rigid": (tmp_path / "scaled.txt", "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not a rigid transform"),
    }
    for name, (path, text, words) in cases.items():
        if text is not None:
            Path(path).write_text(text)
        proc = run_cli("register", str(cloud), str(cloud), "--init", str(path), "--json")
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2 and len(lines) == 1, (name, proc.returncode, proc.stderr)
        assert lines[0].startswith("bufferx: error:") and words in lines[0], (name, lines[0])
        assert proc.stdout == "" and "Traceback" not in proc.stderr
