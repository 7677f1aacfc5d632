"""``register_many`` / ``bufferx register-many``: CSV formats, one row per pair, errors as rows, resume."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from bufferx import BufferXConfig, InputFileError
from bufferx.tools.batch import RESULT_COLUMNS, CloudCache, read_pairs_csv, register_many
from bufferx.geometry import make_transform, transform_points

SHARED_PAIRS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_reads_the_shared_pairs_format_with_ground_truth():
    if not SHARED_PAIRS.is_file():
        pytest.skip("../shared/data/pairs.csv is not here")
    pairs = read_pairs_csv(SHARED_PAIRS)
    with SHARED_PAIRS.open(newline="") as handle:
        assert len(pairs) == sum(1 for _ in csv.DictReader(handle)) >= 17
    kitti = next(p for p in pairs if p.case_id == "outdoor_lidar_kitti00_000010_to_000000")
    assert kitti.source == SHARED_PAIRS.parent / "clouds/kitti00_mulls/000010.bin" and kitti.source.is_file()
    assert kitti.T_target_source_gt.shape == (4, 4) and kitti.T_target_source_gt[0, 3] == pytest.approx(7.49046455)
    assert kitti.thresholds == (2.0, 5.0)


def test_reads_minimal_csvs_and_refuses_bad_ones(tmp_path):
    (tmp_path / "with_header.csv").write_text("source,target\na.ply,b.ply\nc.ply,/abs/d.ply\n")
    pairs = read_pairs_csv(tmp_path / "with_header.csv")
    assert [(p.case_id, p.source, p.target) for p in pairs] == [
        ("a.ply -> b.ply", tmp_path / "a.ply", tmp_path / "b.ply"), ("c.ply -> /abs/d.ply", tmp_path / "c.ply", Path("/abs/d.ply"))]
    assert pairs[0].T_target_source_gt is None and pairs[0].thresholds is None
    (tmp_path / "no_header.csv").write_text("a.ply,b.ply\n")
    assert read_pairs_csv(tmp_path / "no_header.csv")[0].target == tmp_path / "b.ply"
    (tmp_path / "three.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputFileError, match="source"):
        read_pairs_csv(tmp_path / "three.csv")
    (tmp_path / "twice.csv").write_text("case_id,source,target\nk,a.ply,b.ply\nk,c.ply,d.ply\n")
    with pytest.raises(InputFileError, match="repeats line 2"):
        read_pairs_csv(tmp_path / "twice.csv")
    (tmp_path / "bad_gt.csv").write_text("source,target,T_target_source\na.ply,b.ply,1 2 3\n")
    with pytest.raises(InputFileError, match="16"):
        read_pairs_csv(tmp_path / "bad_gt.csv")


def test_cloud_cache_reads_a_file_once_and_hands_out_read_only_arrays(tmp_path):
    path = tmp_path / "cloud.npy"
    np.save(path, np.random.default_rng(0).uniform(size=(100, 3)))
    reads = []
    cache = CloudCache(reader=lambda p: reads.append(p) or np.load(p))
    a, b = cache.load(path), cache.load(path)
    assert a is b and len(reads) == 1 and cache.reads == 1
    with pytest.raises(ValueError):
        a[0, 0] = 1.0


# --------------------------------------------------------------------------- #
# through the pipeline with the ground-truth oracle (no network)
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def shared_target_pairs(tmp_path_factory):
    """Two sources (two samplings of one scan) against one target, with ground truth, as .npy files + CSV."""
    from bufferx.synth.pairs import make_pair

    folder = tmp_path_factory.mktemp("batch")
    pair = make_pair(3, kind="object")
    rng = np.random.default_rng(1)
    np.save(folder / "target.npy", pair.target)
    np.save(folder / "source_a.npy", pair.source)
    np.save(folder / "source_b.npy", pair.source[np.sort(rng.choice(len(pair.source), int(0.9 * len(pair.source)), replace=False))])
    gt = " ".join(f"{v:.12g}" for v in pair.T_target_source.ravel())
    scale = float(np.linalg.norm(np.ptp(pair.target, axis=0)))
    lines = ["case_id,source,target,T_target_source,success_rte,success_rre_deg"]
    lines += [f"{name},{name}.npy,target.npy,{gt},{0.05 * scale},15" for name in ("source_a", "source_b")]
    (folder / "pairs.csv").write_text("\n".join(lines) + "\n")
    return folder, pair


def _oracle_pipeline(pair):
    from oracles import GroundTruthOracle

    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX

    # the batch mechanics are under test, not the pose: the local verification's ICP slides this 23 %-overlap
    # object scan by ~3 deg (RRE still right, not the frame-origin RTE), so the global pose is returned; the local
    # scale alone is right for every seed tried (0-5: RTE <= 0.036 of 0.056), the middle one for most only
    config = BufferXConfig().replace(keypoints={"num_keypoints": 300}, scales=["local"], verify={"apply": False})
    oracle = GroundTruthOracle(pair.T_target_source, pair.target.mean(axis=0))
    return BufferX(config, encoder=oracle, yaw=CorrelationYaw())


def test_two_pairs_two_rows_then_resume_redoes_nothing(shared_target_pairs, monkeypatch):
    import bufferx.tools.batch

    folder, pair = shared_target_pairs
    out = folder / "results.csv"
    pipeline = _oracle_pipeline(pair)
    summary = register_many(folder / "pairs.csv", out, pipeline=pipeline)
    rows = _rows(out)
    assert [r["case_id"] for r in rows] == ["source_a", "source_b"]
    assert list(rows[0]) == list(RESULT_COLUMNS)
    assert all(r["status"] == "ok" and r["error"] == "" for r in rows)
    assert all(r["gt_success"] == "1" for r in rows), rows
    T = np.array([float(v) for v in rows[0]["T_target_source"].split()]).reshape(4, 4)
    assert np.allclose(T[3], [0, 0, 0, 1])
    assert summary.ran == 2 and summary.skipped == 0 and summary.errors == 0 and summary.gt_successes == 2
    assert summary.cloud_reads == 3  # the shared target was read once
    calls = pipeline._encoder.calls

    before = out.read_bytes(), out.stat().st_mtime_ns

    def no_pipeline(*args, **kwargs):
        raise AssertionError("a resumed run with nothing left must not build a pipeline")

    monkeypatch.setattr(bufferx.tools.batch, "_build_pipeline", no_pipeline)
    again = register_many(folder / "pairs.csv", out)
    assert again.ran == 0 and again.skipped == 2 and again.gt_successes == 2
    assert (out.read_bytes(), out.stat().st_mtime_ns) == before  # not even rewritten
    again_with_pipeline = register_many(folder / "pairs.csv", out, pipeline=pipeline)
    assert again_with_pipeline.ran == 0 and pipeline._encoder.calls == calls


def test_a_failing_pair_is_a_row_and_the_run_goes_on(shared_target_pairs, tmp_path):
    folder, pair = shared_target_pairs
    csv_path = tmp_path / "pairs.csv"
    csv_path.write_text(f"source,target\n{folder}/missing.npy,{folder}/target.npy\n{folder}/source_a.npy,{folder}/target.npy\n")
    out = tmp_path / "out" / "results.csv"  # the folder is created
    summary = register_many(csv_path, out, pipeline=_oracle_pipeline(pair))
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["error", "ok"]
    assert "missing.npy" in rows[0]["error"] and "\n" not in rows[0]["error"]
    assert summary.errors == 1 and summary.ran == 2
    # a resume keeps the error row; --retry-errors tries it again (and it fails again, as a row)
    assert register_many(csv_path, out, pipeline=_oracle_pipeline(pair)).ran == 0
    assert register_many(csv_path, out, pipeline=_oracle_pipeline(pair), retry_errors=True).ran == 1


def test_refuses_to_overwrite_an_input_or_a_foreign_file(shared_target_pairs, tmp_path):
    folder, pair = shared_target_pairs
    with pytest.raises(Exception, match="refusing to overwrite"):
        register_many(folder / "pairs.csv", folder / "pairs.csv", pipeline=_oracle_pipeline(pair))
    foreign = tmp_path / "notes.csv"
    foreign.write_text("name,value\na,1\n")
    with pytest.raises(InputFileError, match="not a register-many results file"):
        register_many(folder / "pairs.csv", foreign, pipeline=_oracle_pipeline(pair))
    assert foreign.read_text() == "name,value\na,1\n"


# --------------------------------------------------------------------------- #
# the real command with the shipped weights, on small clouds
# --------------------------------------------------------------------------- #
def test_register_many_command_writes_two_rows_and_resumes(tmp_path, capsys):
    pytest.importorskip("open3d")
    from bufferx.tools.cli import main
    from scenes import box_scene

    target = box_scene(np.random.default_rng(0), n=3000)
    T = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.3, 0.2, 0.0]))
    for name, seed in (("a", 1), ("b", 2)):
        moved = transform_points(np.linalg.inv(T), box_scene(np.random.default_rng(seed), n=3000))
        np.savetxt(tmp_path / f"src_{name}.xyz", moved)
    np.savetxt(tmp_path / "tgt.xyz", target)
    (tmp_path / "pairs.csv").write_text("source,target\nsrc_a.xyz,tgt.xyz\nsrc_b.xyz,tgt.xyz\n")
    (tmp_path / "small.json").write_text(json.dumps({"keypoints": {"num_keypoints": 64}, "scales": ["middle"]}))
    out = tmp_path / "results.csv"
    args = ["register-many", str(tmp_path / "pairs.csv"), "--out", str(out), "--config", str(tmp_path / "small.json"),
            "--refine", "icp", "--no-progress", "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ran"] == 2 and summary["errors"] == 0 and summary["cloud_reads"] == 3
    rows = _rows(out)
    assert [r["case_id"] for r in rows] == ["src_a.xyz -> tgt.xyz", "src_b.xyz -> tgt.xyz"]
    assert all(r["status"] == "ok" and r["refine_fitness"] != "" for r in rows), rows
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["ran"] == 0
    assert main(["register-many", str(tmp_path / "nope.csv"), "--out", str(out)]) == 2
    assert "nope.csv" in capsys.readouterr().err


# --------------------------------------------------------------------------- #
# on the engine: worker processes and Ray, through the command
# --------------------------------------------------------------------------- #
def _three_pairs(folder: Path) -> list[str]:
    """Three small box pairs (two share a target) and a small config; returns the command's arguments."""
    from scenes import box_scene

    T = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.3, 0.2, 0.0]))
    for name, seed in (("a", 1), ("b", 2), ("c", 3)):
        moved = transform_points(np.linalg.inv(T), box_scene(np.random.default_rng(seed), n=3000))
        np.savetxt(folder / f"src_{name}.xyz", moved)
    for name, seed in (("t", 0), ("u", 4)):
        np.savetxt(folder / f"{name}.xyz", box_scene(np.random.default_rng(seed), n=3000))
    (folder / "pairs.csv").write_text("source,target\nsrc_a.xyz,t.xyz\nsrc_b.xyz,u.xyz\nsrc_c.xyz,t.xyz\n")
    (folder / "small.json").write_text(json.dumps({"keypoints": {"num_keypoints": 64}, "scales": ["middle"]}))
    return ["register-many", str(folder / "pairs.csv"), "--config", str(folder / "small.json"), "--no-progress",
            "--json"]


def _poses(path: Path) -> dict[str, np.ndarray]:
    return {r["case_id"]: np.array([float(v) for v in r["T_target_source"].split()]).reshape(4, 4)
            for r in _rows(path)}


def _same_poses(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b) and len(a) == 3
    for case in a:  # the same seed and config; only the thread count differs (torch reductions)
        assert np.abs(a[case] - b[case]).max() < 1e-6, (case, a[case], b[case])  # the CSV keeps 9 digits


@pytest.fixture(scope="module")
def inline_run(tmp_path_factory):
    """The three pairs registered in this process: (folder, command arguments, poses)."""
    from bufferx.tools.cli import main

    folder = tmp_path_factory.mktemp("engine")
    args = _three_pairs(folder)
    assert main([*args, "--out", str(folder / "inline.csv")]) == 0
    return folder, args, _poses(folder / "inline.csv")


@pytest.mark.slow
def test_register_many_in_two_worker_processes_gives_the_poses_and_resumes(inline_run, capsys):
    from bufferx.tools.cli import main

    folder, args, inline = inline_run
    capsys.readouterr()
    out = folder / "workers.csv"
    assert main([*args, "--out", str(out), "--workers", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ran"] == 3 and summary["errors"] == 0
    assert summary["feature_cache"]["processes"] == 2  # one model per worker, both used
    assert summary["cloud_reads"] <= 6
    _same_poses(inline, _poses(out))
    # resumable as ever: a row lost is the only pair run again
    rows = _rows(out)
    with out.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows[:2])
    assert main([*args, "--out", str(out), "--workers", "2"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["ran"] == 1 and again["skipped"] == 2 and again["feature_cache"]["processes"] == 1
    _same_poses(inline, _poses(out))
    assert main([*args, "--out", str(out), "-j", "2"]) == 0 and json.loads(capsys.readouterr().out)["ran"] == 0


@pytest.mark.slow
def test_register_many_on_a_local_ray_cluster_gives_the_poses(inline_run, capsys):
    ray = pytest.importorskip("ray")
    import os

    from bufferx.tools.cli import main

    folder, args, inline = inline_run
    src = Path(__file__).resolve().parents[1] / "src"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([str(src), os.environ.get("PYTHONPATH", "")])}})
    try:
        capsys.readouterr()
        out = folder / "ray.csv"
        assert main([*args, "--out", str(out), "--ray", "auto", "--workers", "2"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["ran"] == 3 and summary["errors"] == 0 and 1 <= summary["feature_cache"]["processes"] <= 2
        _same_poses(inline, _poses(out))
        assert ray.is_initialized()  # a cluster the caller started is left running
    finally:
        ray.shutdown()


def test_register_many_refuses_a_given_pipeline_with_workers_and_bad_counts(shared_target_pairs, tmp_path, capsys):
    from bufferx import ConfigError
    from bufferx.tools.cli import main

    folder, pair = shared_target_pairs
    with pytest.raises(ConfigError, match="in this process only"):
        register_many(folder / "pairs.csv", tmp_path / "r.csv", pipeline=_oracle_pipeline(pair), workers=2)
    assert main(["register-many", str(folder / "pairs.csv"), "--out", str(tmp_path / "r.csv"), "--workers", "-1"]) == 2
    assert "--workers" in capsys.readouterr().err
