"""ICP refinement after the global pose (``config.refine``): the stage function and the pipeline hook."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bufferx import BufferXConfig, ConfigError
from bufferx.config import RefineConfig
from bufferx.geometry import make_transform, transform_errors, transform_points
from scenes import box_scene

pytest.importorskip("open3d")


def _rotation_about(axis: np.ndarray, degrees: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(degrees)).as_matrix()


@pytest.fixture(scope="module")
def box_pair():
    """A box room (~4 m) seen twice: target, and a resampled copy moved by T_source_target (source frame)."""
    rng = np.random.default_rng(0)
    target = box_scene(rng, n=8000)
    T_target_source = make_transform(_rotation_about([0.2, 0.3, 1.0], 20.0), np.array([0.4, -0.3, 0.1]))
    in_target_frame = box_scene(np.random.default_rng(1), n=8000)  # other samples of the same surfaces
    source = transform_points(np.linalg.inv(T_target_source), in_target_frame)
    return source, target, T_target_source


def test_icp_pulls_a_few_voxel_error_back_and_leaves_inputs_alone(box_pair):
    from bufferx.refinement import refine_icp

    source, target, T_gt = box_pair
    voxel = 0.05
    T_init = T_gt.copy()
    T_init[:3, :3] = _rotation_about([1.0, -0.5, 0.2], 1.5) @ T_init[:3, :3]
    T_init[:3, 3] += [0.08, -0.06, 0.05]  # ~2 voxels
    source_before, target_before = source.copy(), target.copy()
    out = refine_icp(source, target, T_init, voxel, RefineConfig(method="icp"))
    rte0, rre0 = transform_errors(T_init, T_gt)
    rte1, rre1 = transform_errors(out.T_target_source, T_gt)
    assert rte1 < 0.25 * rte0 and rre1 < 0.3 * rre0, (rte0, rte1, rre0, rre1)
    assert out.accepted and out.fitness > out.fitness_before
    assert out.inlier_rmse < out.max_correspondence_distance
    assert out.max_correspondence_distance == pytest.approx(1.5 * voxel)
    np.testing.assert_array_equal(source, source_before)
    np.testing.assert_array_equal(target, target_before)


@pytest.mark.parametrize("variant", ["point_to_plane", "point_to_point"])
def test_other_icp_variants_run(box_pair, variant):
    from bufferx.refinement import refine_icp

    source, target, T_gt = box_pair
    T_init = T_gt.copy()
    T_init[:3, 3] += [0.05, 0.0, -0.04]
    out = refine_icp(source, target, T_init, 0.05, RefineConfig(method="icp", icp_variant=variant))
    assert transform_errors(out.T_target_source, T_gt)[0] < transform_errors(T_init, T_gt)[0]


def test_divergence_guard_keeps_the_global_pose(box_pair):
    """A pose ICP cannot improve on its fitness within the guard comes back unchanged, flagged."""
    from bufferx.refinement import refine_icp

    source, target, T_gt = box_pair
    # min_fitness_ratio above any reachable gain forces the rejection path
    out = refine_icp(source, target, T_gt, 0.05, RefineConfig(method="icp", min_fitness_ratio=50.0))
    assert not out.accepted
    np.testing.assert_array_equal(out.T_target_source, T_gt)
    assert out.fitness == out.fitness_before
    assert any("kept the global pose" in w for w in out.warnings)


def test_stage_schedule_from_the_voxel_and_from_a_given_distance():
    from bufferx.refinement import stage_schedule

    stages = stage_schedule(0.1, RefineConfig())
    assert np.allclose(stages, [(0.2, 0.4), (0.1, 0.15)])
    scaled = stage_schedule(0.1, RefineConfig(max_correspondence_distance=0.3))
    assert [d for _, d in scaled] == pytest.approx([0.8, 0.3])  # distances keep their ratio, last = given
    with pytest.raises(ConfigError):
        BufferXConfig().replace(refine={"method": "gicp"})
    with pytest.raises(ConfigError):
        BufferXConfig().replace(refine={"stages_voxels": [[1.0, -2.0]]})


def test_pipeline_hook_refines_after_the_global_pose():
    """Through BufferX with the ground-truth oracle: the global pose is kept in the result, ICP runs, JSON has it."""
    from oracles import GroundTruthOracle

    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    config = BufferXConfig().replace(keypoints={"num_keypoints": 300}, scales=["middle"], refine={"method": "icp"})
    oracle = GroundTruthOracle(pair.T_target_source, pair.target.mean(axis=0))
    result = BufferX(config, encoder=oracle, yaw=CorrelationYaw()).register(pair.source, pair.target, seed=0)
    ref = result.refinement
    assert ref is not None and ref.method == "icp" and ref.variant == "generalized"
    assert "refine" in result.timings and result.timings["refine"] <= result.timings["total"]
    assert 0.0 < ref.fitness <= 1.0 and ref.inlier_rmse <= ref.max_correspondence_distance
    if ref.accepted:
        assert ref.fitness >= 0.8 * ref.fitness_before
    else:
        np.testing.assert_array_equal(result.T_target_source, ref.T_target_source_global)
    rte_global, _ = transform_errors(ref.T_target_source_global, pair.T_target_source)
    rte_refined, _ = transform_errors(result.T_target_source, pair.T_target_source)
    assert rte_refined < max(2 * rte_global, 3 * result.voxel_size), (rte_global, rte_refined)
    payload = json.loads(json.dumps(result.to_dict()))
    assert payload["refinement"]["fitness"] == pytest.approx(ref.fitness)
    assert np.array(payload["refinement"]["T_target_source_global"]).shape == (4, 4)


def test_the_result_records_the_icp_quality_it_was_given(box_pair):
    """IcpOutput and Refinement share IcpQuality's six fields; Refinement.of copies them, JSON keeps its keys."""
    from dataclasses import fields

    from bufferx.refinement import IcpOutput, refine_icp
    from bufferx.result import IcpQuality, Refinement

    quality = [f.name for f in fields(IcpQuality)]
    assert quality == ["fitness", "inlier_rmse", "fitness_before", "inlier_rmse_before", "max_correspondence_distance",
                       "accepted"]
    assert issubclass(IcpOutput, IcpQuality) and issubclass(Refinement, IcpQuality)
    source, target, T_gt = box_pair
    out = refine_icp(source, target, T_gt, 0.05, RefineConfig(method="icp"))
    ref = Refinement.of(out, method="icp", variant="generalized", T_target_source_global=T_gt)
    assert all(getattr(ref, name) == getattr(out, name) for name in quality)
    assert list(ref.to_dict()) == ["method", "variant", *quality, "T_target_source_global"]


def test_missing_open3d_is_a_clear_error(monkeypatch):
    import sys

    from bufferx.errors import MissingDependencyError
    from bufferx.refinement import refine_icp

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes "import open3d" fail as if not installed
    with pytest.raises(MissingDependencyError, match=r"pip install 'bufferx\[open3d\]'"):
        refine_icp(np.zeros((10, 3)), np.zeros((10, 3)), np.eye(4), 0.1, RefineConfig(method="icp"))


def test_register_command_refuses_an_unknown_refine_method(tmp_path, capsys):
    from bufferx.tools.cli import main

    cloud = tmp_path / "cloud.xyz"
    np.savetxt(cloud, box_scene(np.random.default_rng(0), n=500))
    assert main(["register", str(cloud), str(cloud), "--refine", "magic"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bufferx: error:") and "magic" in err and len(err.strip().splitlines()) == 1
