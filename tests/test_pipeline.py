"""End-to-end pipeline tests that do not depend on trained weights.

A ground-truth oracle replaces the two networks: its descriptors are keypoint
positions mapped by the true pose (so mutual matching finds true correspondences)
and its equivariant maps are phase-shifted patterns whose circular correlation
gives the true yaw between the two local frames. Everything else — input
hygiene, bootstrap, keypoints, patches and local frames, hypotheses, consensus,
solver, offset bookkeeping, result — is the real pipeline.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bufferx import BufferXConfig
from bufferx.geometry import transform_errors, transform_points
from bufferx.nn.encoders import CorrelationYaw, PatchBatch
from bufferx.pipeline import BufferX
from oracles import GroundTruthOracle, oracle_pipeline
from scenes import ring_scan


@pytest.fixture(scope="module")
def small_config():
    # every scale runs (the default's early exit off), so the tests see all three; the exit has its own tests
    return BufferXConfig().replace(keypoints={"num_keypoints": 300}, early_exit={"enabled": False})


@pytest.mark.parametrize("kind, expected_mode", [("object", "lrf"), ("outdoor_lidar", "gravity")])
def test_stages_fit_together_with_ground_truth_oracle(kind, expected_mode, small_config):
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind=kind)
    pipeline = oracle_pipeline(pair, small_config)
    result = pipeline.register(pair.source, pair.target, seed=0)
    rte, rre = transform_errors(result.T_target_source, pair.T_target_source)
    scale = np.linalg.norm(np.ptp(pair.target, axis=0))
    assert result.mode == expected_mode
    assert result.scales_used == ("global", "middle", "local")
    assert pipeline._encoder.calls == 6  # two clouds x three scales
    assert rre < 2.0, (rre, result)
    assert rte < 0.02 * scale, (rte, scale)
    assert result.success and result.num_inliers >= 10
    assert result.num_correspondences > result.num_inliers > 0
    for stage in ("input", "bootstrap", "keypoints", "patches", "descriptor", "matching", "yaw", "consensus", "solver", "total"):
        assert stage in result.timings


def test_far_from_origin_offset_is_undone(small_config):
    """A UTM-like offset on both clouds gives the same relative motion (offset bookkeeping)."""
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    shift = np.array([4.5e6, 5.3e6, 120.0])
    source, target = pair.source + shift, pair.target + shift
    # the pose between the shifted frames: x_t + s = R (x_s + s) + t' => t' = t + s - R s
    T = pair.T_target_source.copy()
    T[:3, 3] = T[:3, 3] + shift - T[:3, :3] @ shift
    shifted = type(pair)(source, target, T, pair.domain, pair.overlap, pair.meta)
    result = oracle_pipeline(shifted, small_config).register(source, target, seed=0)
    centred = oracle_pipeline(pair, small_config).register(pair.source, pair.target, seed=0)
    # translations are ~1e6 here, so compare what the transforms do to the source points
    moved_shifted = transform_points(result.T_target_source, source) - shift
    moved_centred = transform_points(centred.T_target_source, pair.source)
    assert np.abs(moved_shifted - moved_centred).max() < 0.05
    _, rre = transform_errors(result.T_target_source, centred.T_target_source)
    assert rre < 1.0


def test_lite_early_exit_stops_after_one_scale(small_config):
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    config = small_config.replace(solver={"name": "kiss"}, early_exit={"enabled": True, "first_scale": "middle", "rule": "inliers",
                                                                     "min_inliers": 10})
    result = oracle_pipeline(pair, config).register(pair.source, pair.target, seed=0)
    assert result.scales_used == ("middle",)
    assert result.solver == "kiss"
    rte, rre = transform_errors(result.T_target_source, pair.T_target_source)
    assert rre < 2.0
    # the trace: one scale, solved alone, and the exit taken on it
    (step,) = result.trace
    assert step.scale == "middle" and step.exited is True and step.num_solver_inliers >= 10
    assert step.radius == result.radii["middle"] and step.source_keypoints == step.target_keypoints == 300
    assert step.num_matches == result.num_correspondences
    # the trace counts the scale's best per-match hypothesis; the winner may be a triple hypothesis (LRF mode) with more
    assert 0 < step.num_consensus <= result.evidence.num_consensus
    np.testing.assert_array_equal(step.T_target_source, result.verification.T_target_source_global)


def test_support_exit_stops_on_consensus_inliers_when_the_solver_counts_few(small_config):
    """early_exit.rule = "support": an unreachable solver bar, and the consensus bar decides alone."""
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    exits = {}
    for bar in (1, 10**9):
        config = small_config.replace(solver={"name": "kiss"}, early_exit={
            "enabled": True, "first_scale": "middle", "rule": "support", "min_inliers": 10**9, "min_consensus": bar})
        result = oracle_pipeline(pair, config).register(pair.source, pair.target, seed=0)
        exits[bar] = result.trace[0]
        assert result.trace[0].num_consensus >= 1
    assert exits[1].exited is True and len(exits) == 2
    assert exits[10**9].exited is False
    # the same first scale either way: the rule only decides whether the others run
    np.testing.assert_array_equal(exits[1].T_target_source, exits[10**9].T_target_source)


def test_trace_and_progress_report_every_scale_without_changing_the_result(small_config):
    """A failed early exit (unreachable tau_N): the first scale's own pose in the trace, then all scales
    pooled; the progress hook hears each stage and leaves the pose as it is."""
    import json

    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    config = small_config.replace(early_exit={"enabled": True, "first_scale": "local", "rule": "inliers", "min_inliers": 10**9})
    stages: list[str] = []
    result = oracle_pipeline(pair, config).register(pair.source, pair.target, seed=0, progress=stages.append)
    quiet = oracle_pipeline(pair, config).register(pair.source, pair.target, seed=0)
    np.testing.assert_array_equal(result.T_target_source, quiet.T_target_source)
    assert stages == ["input", "bootstrap", "features local", "matching local", "consensus", "features global",
                      "matching global", "features middle", "matching middle", "consensus", "verify"]
    assert [s.scale for s in result.trace] == ["local", "global", "middle"] == list(result.scales_used)
    first, *others = result.trace
    assert first.exited is False and first.T_target_source.shape == (4, 4) and first.num_solver_inliers >= 0
    assert all(s.T_target_source is None and s.exited is None for s in others)
    assert sum(s.num_matches for s in result.trace) == result.num_correspondences
    assert all(0 < s.num_consensus <= s.num_matches for s in result.trace)
    assert [s.elapsed_s for s in result.trace] == sorted(s.elapsed_s for s in result.trace)
    rte, rre = transform_errors(first.T_target_source, pair.T_target_source)
    assert rre < 2.0  # the oracle's first scale alone is right too, in the original frames
    trace = json.loads(json.dumps(result.to_dict()["trace"], allow_nan=False))
    assert trace[0]["scale"] == "local" and trace[1]["T_target_source"] is None and len(trace) == 3


def test_default_exits_after_the_global_scale_when_its_pose_is_flagged(small_config, monkeypatch):
    """The default preset's early exit (rule "confidence"): a flagged global scale stops there, with the
    verification that judged it reused; an unflagged one goes on to the other two scales."""
    from bufferx import pipeline as pipeline_module
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    default_exit = BufferXConfig().early_exit
    assert default_exit.enabled and default_exit.rule == "confidence" and default_exit.first_scale == "global"
    # the default's rule and first scale; the default's keypoint count (at 300 the oracle's global scale
    # alone is right but not confident enough to stop: 0.95 pooled, under the bar alone)
    config = small_config.replace(early_exit={"enabled": True}, keypoints={"num_keypoints": 1500})
    pipeline = oracle_pipeline(pair, config)
    result = pipeline.register(pair.source, pair.target, seed=0)
    assert result.scales_used == ("global",) and pipeline._encoder.calls == 2
    assert result.success and result.trace[0].exited is True
    _, rre = transform_errors(result.T_target_source, pair.T_target_source)
    assert rre < 2.0

    judged = []

    def never_flagged(evidence, failure_reason=None):
        judged.append(evidence.num_inliers)
        return False, 0.0, "test: not flagged"

    monkeypatch.setattr(pipeline_module, "judge", never_flagged)
    pipeline = oracle_pipeline(pair, config.replace(overlap_pass={"enabled": False}))  # no second look after it
    result = pipeline.register(pair.source, pair.target, seed=0)
    assert result.scales_used == ("global", "middle", "local") and pipeline._encoder.calls == 6
    assert result.trace[0].exited is False and judged  # the exit asked, was told no, and every scale ran


def test_scale_order_puts_the_exit_scale_first_and_keeps_a_chosen_subset_valid():
    from bufferx.pipeline import _scale_order

    assert _scale_order(BufferXConfig()) == ["global", "middle", "local"]
    assert _scale_order(BufferXConfig().replace(early_exit={"first_scale": "local"})) == ["local", "global", "middle"]
    # a subset without the exit's scale: the exit is tried after the subset's first scale, not an error
    assert _scale_order(BufferXConfig().replace(scales=("middle", "local"))) == ["middle", "local"]
    assert _scale_order(BufferXConfig().replace(early_exit={"enabled": False, "first_scale": "local"})) == [
        "global", "middle", "local"]


def test_same_seed_same_transform(small_config):
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    a = oracle_pipeline(pair, small_config).register(pair.source, pair.target, seed=7)
    b = oracle_pipeline(pair, small_config).register(pair.source, pair.target, seed=7)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)


def test_nan_rows_dropped_with_warning(small_config):
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    source = pair.source.copy()
    source[:5] = np.nan
    result = oracle_pipeline(pair, small_config).register(source, pair.target, seed=0)
    assert any("dropped 5 of" in w for w in result.warnings)
    assert np.all(np.isfinite(result.T_target_source))


@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_yaw_method_in_the_config_picks_the_estimator(runtime):
    # the runtime pinned: "auto" takes ONNX Runtime on a CPU without native bfloat16 (tests/test_runtime.py)
    if runtime == "onnx":
        pytest.importorskip("onnxruntime")
        from bufferx.nn.onnx_runtime import NumpyCorrelationYaw as correlation_class
        from bufferx.nn.onnx_runtime import OnnxCostNetYaw as costnet_class
    else:
        from bufferx.nn.encoders import CostNetYaw as costnet_class

        correlation_class = CorrelationYaw

    correlation = BufferX(BufferXConfig().replace(network={"yaw_method": "correlation", "runtime": runtime})).load()
    costnet = BufferX(BufferXConfig().replace(network={"yaw_method": "costnet", "runtime": runtime})).load()
    assert isinstance(correlation._yaw, correlation_class)
    assert isinstance(costnet._yaw, costnet_class)


def _unit_ball_patches(rng: np.random.Generator, m: int, p: int = 512) -> np.ndarray:
    """(m, p, 3) random points in the unit ball, the keypoint (offset 0) in the last slot."""
    d = rng.normal(size=(m, p, 3))
    d *= (rng.uniform(0, 1, (m, p, 1)) ** (1 / 3)) / np.linalg.norm(d, axis=2, keepdims=True)
    d[:, -1] = 0.0
    return d


def test_fused_encoder_equals_the_plain_network_in_float32_and_bf16_stays_close():
    """NetworkEncoder (binning fused with the point layer, folded BN, channels-last) computes what
    MiniSpinNet computes on the binned grid: float32 to 1e-5, bfloat16 to cosine > 0.99."""
    import torch

    from bufferx.nn.inference import InferenceSpinNet
    from bufferx.nn.weights import load_networks
    from bufferx.nn.encoders import NetworkEncoder

    networks = load_networks(None, device="cpu")
    offsets = _unit_ball_patches(np.random.default_rng(0), 48)
    batch = PatchBatch(offsets, np.zeros((48, 3)), np.repeat(np.eye(3)[None], 48, 0), "source")
    with torch.inference_mode():
        desc_plain, eqv_plain = networks.spinnet(batch.binned)
    encoder32 = NetworkEncoder(InferenceSpinNet(networks.spinnet, torch.float32), networks.device, 16)
    desc32, eqv32 = encoder32.encode(batch)
    np.testing.assert_allclose(desc32, desc_plain.numpy(), atol=1e-5)
    np.testing.assert_allclose(eqv32.numpy(), eqv_plain.numpy(), atol=1e-5)
    encoder16 = NetworkEncoder(InferenceSpinNet(networks.spinnet, torch.bfloat16), networks.device, 16)
    desc16, eqv16 = encoder16.encode(batch)
    assert np.sum(desc16 * desc_plain.numpy(), axis=1).min() > 0.99
    assert float((eqv16 * eqv_plain).sum(dim=1).mean()) > 0.99


def test_inference_costnet_equals_costnet_in_float32():
    import torch

    from bufferx.nn.inference import InferenceCostNet
    from bufferx.nn.weights import load_networks

    networks = load_networks(None, device="cpu")
    maps = torch.nn.functional.normalize(torch.randn(24, 32, 7, 20), dim=1)
    with torch.inference_mode():
        plain = networks.costnet(maps[:12], maps[12:])
        fast = InferenceCostNet(networks.costnet, torch.float32)(maps[:12], maps[12:])
        half = InferenceCostNet(networks.costnet, torch.bfloat16)(maps[:12], maps[12:])
    np.testing.assert_allclose(fast.numpy(), plain.numpy(), atol=1e-4)
    assert (half.argmax(dim=1) == plain.argmax(dim=1)).float().mean() >= 0.9


class RandomRecorder:
    """PatchEncoder with random descriptors (nothing matches right) that records each batch's keypoints."""

    def __init__(self):
        self.keypoints: list[tuple[str, np.ndarray]] = []
        self.rng = np.random.default_rng(0)

    def encode(self, batch: PatchBatch):
        self.keypoints.append((batch.role, batch.keypoints.copy()))
        m = len(batch.keypoints)
        descriptors = self.rng.normal(size=(m, 32)).astype(np.float32)
        eqv = torch.from_numpy(self.rng.normal(size=(m, 32, 7, 20))).float()
        return descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True), eqv / eqv.norm(dim=1, keepdim=True)


def test_overlap_region_draws_the_far_keypoints_near_its_viewpoint_and_a_failed_pose_retries_on_the_whole_clouds():
    near, far = ring_scan((0.0, 0.0), 15.0, 1, per_ring=300), ring_scan((1.0, 0.5), 100.0, 2, per_ring=3000)
    config = BufferXConfig().replace(keypoints={"num_keypoints": 200}, scales=("middle",),
                                     overlap_pass={"enabled": False})  # the retry alone (the pass would follow it)
    recorder = RandomRecorder()
    stages: list[str] = []
    result = BufferX(config, encoder=recorder, yaw=CorrelationYaw()).register(near, far, seed=0,
                                                                              progress=stages.append)
    assert not result.success and stages.count("bootstrap") == 2
    assert any("solved again on the whole clouds" in note for note in result.notes)
    targets = [k for role, k in recorder.keypoints if role == "target"]
    assert len(targets) == 2  # the region's run, then the whole clouds'
    offset = far.mean(axis=0)  # the working frame's offset (the target's centroid)
    reach_in_region = np.linalg.norm(targets[0] + offset - [1.0, 0.5, 0.0], axis=1).max()
    reach_whole = np.linalg.norm(targets[1] + offset - [1.0, 0.5, 0.0], axis=1).max()
    assert reach_in_region < 25.0 < 60.0 < reach_whole


def test_a_pose_from_gravity_mode_not_judged_a_success_is_solved_again_in_lrf_mode():
    source, target = ring_scan((0.0, 0.0), 30.0, 1, per_ring=600), ring_scan((1.0, 0.5), 30.0, 2, per_ring=600)
    config = BufferXConfig().replace(keypoints={"num_keypoints": 200}, scales=("middle",),
                                     overlap_pass={"enabled": False})
    stages: list[str] = []
    result = BufferX(config, encoder=RandomRecorder(), yaw=CorrelationYaw()).register(source, target, seed=0,
                                                                                     progress=stages.append)
    assert not result.success and stages.count("bootstrap") == 2
    # nothing matches right, so the first, more confident pose is kept; the note names both tries
    assert result.mode == "gravity"
    assert any("the pose from gravity mode" in note and "on the clouds in LRF mode" in note for note in result.notes)
    # a mode the user pinned stays: no second try
    pinned = BufferX(config.replace(bootstrap={"gravity_aligned": True}), encoder=RandomRecorder(),
                     yaw=CorrelationYaw())
    again = pinned.register(source, target, seed=0)
    assert again.mode == "gravity" and not any("solved again" in note for note in again.notes)


class FrameRecorder(RandomRecorder):
    """RandomRecorder that also keeps each batch's local frames."""

    def __init__(self):
        super().__init__()
        self.frames: list[tuple[str, np.ndarray]] = []

    def encode(self, batch: PatchBatch):
        self.frames.append((batch.role, batch.frames.copy()))
        return super().encode(batch)


def _source_keypoints_and_frame_z(source: np.ndarray, target: np.ndarray, bootstrap: dict):
    """One middle-scale registration with ``bootstrap`` settings -> the source's keypoints (M, 3) in the input
    frame and the z axes (M, 3) of their local frames (A @ z = +Z, so z is A's last row)."""
    config = BufferXConfig().replace(keypoints={"num_keypoints": 150}, scales=("middle",),
                                     bootstrap={**bootstrap, "gravity_aligned": False})
    recorder = FrameRecorder()
    BufferX(config, encoder=recorder, yaw=CorrelationYaw()).register(source, target, seed=0)
    offset = target.mean(axis=0)  # the working frame's offset (the target's centroid)
    (_, keypoints), = [(r, k) for r, k in recorder.keypoints if r == "source"][:1]
    (_, frames), = [(r, f) for r, f in recorder.frames if r == "source"][:1]
    return keypoints + offset, frames[:, 2, :]


@pytest.mark.parametrize("rule", ["origin", "estimated"])
def test_local_frames_face_the_view_point_of_bootstrap_viewpoint(rule):
    from bufferx.bootstrap import estimate_viewpoint
    from bufferx.geometry import canonical_frame, random_rotation

    scan = ring_scan((0.0, 0.0), 30.0, 6, per_ring=600)
    R, t = random_rotation(np.random.default_rng(4)), np.array([25.0, -30.0, 12.0])
    source = scan @ R.T + t  # the scan given in another pose: its sensor is no longer at the origin
    keypoints, z = _source_keypoints_and_frame_z(source, scan, {"viewpoint": rule})
    # as the bootstrap estimates it: in the working frame (minus the target's centroid), on the cloud's own grid
    offset = scan.mean(axis=0)
    estimated = estimate_viewpoint(source - offset, canonical_frame(source - offset)) + offset
    view = estimated if rule == "estimated" else np.zeros(3)
    facing = np.einsum("mi,mi->m", z, keypoints - view)
    assert np.all(facing <= 1e-9)
    assert np.linalg.norm(estimated - t) < 0.05 * 80  # the true sensor: R @ 0 + t


@pytest.mark.parametrize("fallback", ["origin", "centroid"])
def test_a_cloud_without_a_view_point_faces_its_centroid_or_the_origin(fallback):
    """bootstrap.viewpoint_fallback: an even-density cloud (no estimated view point) moved far from the origin."""
    from bufferx.bootstrap import estimate_viewpoint
    from bufferx.geometry import random_rotation

    rng = np.random.default_rng(5)
    sphere = rng.normal(size=(6000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)  # an even shell: no densest cells
    assert estimate_viewpoint(sphere) is None
    source = sphere @ random_rotation(rng).T + np.array([40.0, -25.0, 10.0])
    keypoints, z = _source_keypoints_and_frame_z(source, sphere, {"viewpoint_fallback": fallback})
    view = source.mean(axis=0) if fallback == "centroid" else np.zeros(3)
    facing = np.einsum("mi,mi->m", z, keypoints - view)
    assert np.mean(facing <= 1e-6) > 0.99  # the centroid of the downsampled cloud, not of the raw points
    # on a sphere about its centre, frames toward the centroid point inward; toward the far origin they do not
    inward = np.einsum("mi,mi->m", z, keypoints - source.mean(axis=0)) <= 0
    assert inward.mean() > 0.99 if fallback == "centroid" else inward.mean() < 0.9


def test_a_tilted_lidar_pair_is_solved_levelled_and_its_pose_composed_back(small_config):
    """bootstrap.tilt_rule = "level": the stages work in the levelled frames; the result is in the input frames."""
    from bufferx.bootstrap import run_bootstrap
    from bufferx.geometry import make_transform
    from bufferx.inputs import prepare_pair
    from bufferx.synth.pairs import make_pair
    from scipy.spatial.transform import Rotation

    pair = make_pair(3, kind="outdoor_lidar")
    tilt = make_transform(Rotation.from_rotvec(np.radians(12.0) * np.array([0.6, 0.8, 0.0])).as_matrix(), np.zeros(3))
    source = transform_points(tilt, pair.source)  # the source sensor held 12 deg off level
    T_gt = pair.T_target_source @ np.linalg.inv(tilt)
    # the oracle knows the pose between the levelled working frames the pipeline will build (same draws)
    rng = np.random.default_rng(0)
    prepared = prepare_pair(source, pair.target, small_config.input, rng)
    boot = run_bootstrap(prepared.source, prepared.target, small_config.bootstrap, rng, prepared.sensor_origin)
    assert boot.levelling is not None and boot.mode == "gravity"
    offset = prepared.offset
    T_work = np.linalg.inv(make_transform(np.eye(3), offset)) @ T_gt @ make_transform(np.eye(3), offset)
    T_levelled = boot.levelling["target"] @ T_work @ np.linalg.inv(boot.levelling["source"])
    pipeline = BufferX(small_config, encoder=GroundTruthOracle(T_levelled, np.zeros(3)), yaw=CorrelationYaw())
    result = pipeline.register(source, pair.target, seed=0)
    assert result.mode == "gravity"
    assert any("levelled by its own up direction" in note for note in result.notes)
    rte, rre = transform_errors(result.T_target_source, T_gt)
    assert rre < 1.0 and rte < 0.5
    # the per-scale trace and the verification's global pose are in the input frames too
    _, rre_global = transform_errors(result.verification.T_target_source_global, T_gt)
    assert rre_global < 2.0


class ScrambledYaw:
    """A yaw estimator that is always wrong: the oracle's true yaw plus 3-17 of the 20 bins (54-306 deg)."""

    def yaw_index(self, eqv_source, eqv_target) -> np.ndarray:
        right = CorrelationYaw().yaw_index(eqv_source, eqv_target)
        return (right + np.random.default_rng(len(right)).uniform(3.0, 17.0, len(right))) % 20


def test_triple_hypotheses_register_where_every_per_match_hypothesis_is_wrong(small_config):
    """Right matches but wrong local yaws (what small smooth objects do to the network): with
    consensus.triple_hypotheses the positions of compatible matches still give the pose; off, they cannot.
    A gravity-mode pair does not use them with the default "lrf"."""
    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="object")
    offset = pair.target.mean(axis=0)
    outcomes = {}
    for setting in ("lrf", "off"):
        config = small_config.replace(consensus={"triple_hypotheses": setting}, overlap_pass={"enabled": False})
        pipeline = BufferX(config, encoder=GroundTruthOracle(pair.T_target_source, offset), yaw=ScrambledYaw())
        result = pipeline.register(pair.source, pair.target, seed=0)
        outcomes[setting] = transform_errors(result.T_target_source, pair.T_target_source)[1]
        assert result.mode == "lrf"
    assert outcomes["lrf"] < 2.0 and outcomes["off"] > 10.0, outcomes

    lidar = make_pair(3, kind="outdoor_lidar")
    runs = []
    for setting in ("lrf", "off"):
        config = small_config.replace(consensus={"triple_hypotheses": setting}, overlap_pass={"enabled": False})
        runs.append(oracle_pipeline(lidar, config).register(lidar.source, lidar.target, seed=0))
    assert runs[0].mode == "gravity"
    np.testing.assert_array_equal(runs[0].T_target_source, runs[1].T_target_source)
