"""``scale="estimate"``: the per-cloud bootstrap, the similarity solver, the pipeline and the CLI
(docs/ALGORITHM.md section 19); ``scale="fixed"`` (the default) unchanged."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scenes import box_scene
from test_cli import run_cli

import bufferx
from bufferx.bootstrap.scale import cloud_scale, prior_scale
from bufferx.config import BootstrapConfig, BufferXConfig
from bufferx.errors import ConfigError
from bufferx.geometry import random_rotation
from bufferx.io import read_points, write_points
from bufferx.similarity import rescale_about, similarity_consensus, similarity_parts, umeyama

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
BUNNY = DATA / "clouds" / "stanford_bunny_scans"


def _similarity(rng: np.random.Generator, scale: float, yaw_only: bool = False, shift: float = 1.0) -> np.ndarray:
    T = np.eye(4)
    if yaw_only:
        angle = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    else:
        R = random_rotation(rng)
    T[:3, :3], T[:3, 3] = scale * R, shift * rng.normal(size=3)
    return T


def _bunny_pair(factor: float, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """bun000 scaled by ``factor`` and moved, bun045, and the similarity ground truth (4, 4) between them."""
    source, target = read_points(BUNNY / "bun000.ply"), read_points(BUNNY / "bun045.ply")
    T_gt = np.array([[0.826350588, 0.00413668099, -0.56314083, 0.0368384619],
                     [-0.0106003762, 0.999910111, -0.00820987873, -0.000257167502],
                     [0.563056248, 0.0127537427, 0.826320158, 0.0383210192], [0, 0, 0, 1]])
    M = _similarity(np.random.default_rng(seed), factor, shift=0.03 * factor)  # ~20 % of the bunny's extent
    return source @ M[:3, :3].T + M[:3, 3], target, T_gt @ np.linalg.inv(M)


# ---- the per-cloud bootstrap ---------------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [2.0, 3.7, 0.31])
def test_a_scaled_copy_scales_its_own_voxel_and_radii_exactly(factor):
    points = box_scene(np.random.default_rng(0), 6000)
    cfg = BootstrapConfig()
    own = cloud_scale(points, cfg, np.random.default_rng(1), "source")
    scaled = cloud_scale(points * factor, cfg, np.random.default_rng(1), "source")
    assert scaled.voxel_size / own.voxel_size == pytest.approx(factor, rel=1e-12)
    assert np.asarray(scaled.radii) / np.asarray(own.radii) == pytest.approx(np.full(3, factor), rel=1e-12)
    assert scaled.num_downsampled == own.num_downsampled
    assert prior_scale(scaled, own) == pytest.approx(1.0 / factor, rel=1e-12)


def test_a_cloud_without_extent_has_no_scale():
    with pytest.raises(bufferx.PointCloudError, match="coincide"):
        cloud_scale(np.ones((100, 3)), BootstrapConfig(), np.random.default_rng(0), "source")


# ---- the similarity solver -----------------------------------------------------------------------------------
@pytest.mark.parametrize("yaw_only", [False, True])
def test_umeyama_recovers_an_exact_similarity(yaw_only):
    rng = np.random.default_rng(4)
    T = _similarity(rng, 2.7, yaw_only)
    p = rng.normal(size=(50, 3))
    s, R, t = umeyama(p, p @ T[:3, :3].T + T[:3, 3], yaw_only)
    assert s == pytest.approx(2.7, rel=1e-12)
    assert np.allclose(s * R, T[:3, :3], atol=1e-12) and np.allclose(t, T[:3, 3], atol=1e-12)


@pytest.mark.parametrize("yaw_only", [False, True])
def test_the_consensus_finds_the_similarity_among_outliers(yaw_only):
    rng = np.random.default_rng(5)
    T = _similarity(rng, 1.12, yaw_only)  # the residual left after the prior: a few % to tens of %
    p = rng.uniform(-1, 1, (400, 3))
    q = p @ T[:3, :3].T + T[:3, 3]
    outliers = rng.random(400) < 0.6
    q[outliers] = rng.uniform(-1, 1, (outliers.sum(), 3)) * 2 + T[:3, 3]
    T_rigid = T.copy()
    T_rigid[:3, :3] /= 1.12  # the rigid pipeline's pose: the right rotation, the scale left out
    fit = similarity_consensus(p, q, np.full(400, 0.05), T_rigid, np.random.default_rng(0), yaw_only)
    assert fit.scale == pytest.approx(1.12, rel=1e-9)
    assert np.allclose(fit.T_target_source, T, atol=1e-9)
    assert np.array_equal(fit.inliers, ~outliers)


def test_the_consensus_refuses_mismatched_shapes():
    with pytest.raises(ConfigError, match=r"\(N, 3\)"):
        similarity_consensus(np.zeros((5, 3)), np.zeros((4, 3)), np.ones(5), np.eye(4), np.random.default_rng(0))


def test_rescale_about_keeps_its_centre_and_composes():
    centre = np.array([1.0, -2.0, 0.5])
    S = rescale_about(3.0, centre)
    assert np.allclose(S[:3, :3] @ centre + S[:3, 3], centre)
    assert np.allclose(rescale_about(2.0, centre) @ rescale_about(1.5, centre), S)
    assert similarity_parts(S)[0] == pytest.approx(3.0)


# ---- configuration -------------------------------------------------------------------------------------------
def test_scale_is_a_typed_config_field():
    assert BufferXConfig().scale == "fixed"
    assert BufferXConfig().replace(scale="estimate").scale == "estimate"
    with pytest.raises(ConfigError, match="config.scale"):
        BufferXConfig().replace(scale="guess")
    with pytest.raises(ConfigError, match="scale_passes"):
        BufferXConfig().replace(solver={"scale_passes": 0})


# ---- the pipeline --------------------------------------------------------------------------------------------
def _errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float, float]:
    """(relative scale error, rotation error in degrees, translation error) of two similarities."""
    s, R, t = similarity_parts(T)
    s_gt, R_gt, t_gt = similarity_parts(T_gt)
    angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_gt) - 1) / 2, -1, 1)))
    return abs(s / s_gt - 1), float(angle), float(np.linalg.norm(t - t_gt))


@pytest.mark.slow  # two registrations with two passes each
@pytest.mark.parametrize("factor", [3.1, 0.28])
def test_register_estimates_the_scale_of_a_scaled_scan(factor):
    source, target, T_gt = _bunny_pair(factor)
    result = bufferx.register(source, target, scale="estimate")
    scale_error, rre, rte = _errors(result.T_target_source, T_gt)
    assert result.success and scale_error < 0.02 and rre < 15 and rte < 0.0127
    assert result.scale == pytest.approx(similarity_parts(result.T_target_source)[0], rel=1e-9)
    assert np.allclose(result.rotation @ result.rotation.T, np.eye(3), atol=1e-9)
    est = result.scale_estimate
    assert est.prior == pytest.approx(1 / factor, rel=0.15)  # the prior alone: within the descriptors' reach
    assert est.passes[0].applied == est.prior and 0 <= est.kept < len(est.passes)
    assert np.asarray(est.source_radii) / np.asarray(est.target_radii) == pytest.approx(
        np.full(3, factor), rel=0.15)
    # every pose the result reports maps the input source: the verification's starting pose too
    assert _errors(result.verification.T_target_source_global, T_gt)[0] < 0.1


@pytest.mark.slow
def test_register_under_gravity_solves_scale_and_yaw_together():
    from bufferx.tools.demo import demo_pair

    source, target, T_gt, _ = demo_pair()
    result = bufferx.register(source * 2.5, target, scale="estimate")
    T_gt_scaled = T_gt @ np.diag([0.4, 0.4, 0.4, 1.0])
    scale_error, rre, rte = _errors(result.T_target_source, T_gt_scaled)
    assert result.mode == "gravity"
    assert scale_error < 0.02 and rre < 5 and rte < 2.0
    # right but not flagged: its three scales find a distinct rival that overlaps significantly more (capped at 0.5,
    # docs/ALGORITHM.md section 13.4); what this checks is the scale and the yaw solved together
    assert result.success or result.confidence <= 0.5


# ---- the CLI -------------------------------------------------------------------------------------------------
@pytest.mark.slow  # three registrations through subprocesses
def test_cli_scale_estimate_and_fixed(tmp_path):
    source, target, T_gt = _bunny_pair(2.2)
    write_points(tmp_path / "source.ply", source, dtype=np.float64)
    write_points(tmp_path / "target.ply", target, dtype=np.float64)
    src, tgt = str(tmp_path / "source.ply"), str(tmp_path / "target.ply")
    out = run_cli("register", src, tgt, "--scale", "estimate", "--json", "-o", str(tmp_path / "T.txt"))
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    T = np.asarray(report["T_target_source"])
    assert report["scale"] == pytest.approx(similarity_parts(T)[0], rel=1e-9)
    assert _errors(T, T_gt)[0] < 0.02 and report["scale_estimate"]["passes"]
    assert np.allclose(np.loadtxt(tmp_path / "T.txt"), T, atol=1e-6)
    # --scale fixed is the default: the same pose bit for bit, a rigid one, no scale estimate
    fixed = json.loads(run_cli("register", src, tgt, "--scale", "fixed", "--json").stdout)
    default = json.loads(run_cli("register", src, tgt, "--json").stdout)
    assert fixed["T_target_source"] == default["T_target_source"]
    assert fixed["scale"] == 1.0 and fixed["scale_estimate"] is None
    R = np.asarray(fixed["T_target_source"])[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_cli_refuses_an_unknown_scale_mode(tmp_path):
    points = box_scene(np.random.default_rng(0), 500)
    np.savetxt(tmp_path / "a.xyz", points)
    out = run_cli("register", str(tmp_path / "a.xyz"), str(tmp_path / "a.xyz"), "--scale", "guess")
    assert out.returncode == 2
    assert "--scale" in out.stderr and "estimate" in out.stderr


# ---- simulated scaled pairs ----------------------------------------------------------------------------------
def test_scaled_synthetic_pair_is_a_similarity_of_the_seen_surface():
    from scipy.spatial import cKDTree

    from bufferx.synth.scaled import MAX_SCALE, make_scaled_pair

    pair, factor = make_scaled_pair(0, 0, resolution=0.5)
    again, _ = make_scaled_pair(0, 0, resolution=0.5)
    assert np.array_equal(pair.source, again.source)
    assert 1 / MAX_SCALE <= factor <= MAX_SCALE and pair.meta["kind"] == "object"
    # the ground-truth similarity lays the source on the target's surface where they overlap (a share of it:
    # the views differ), and a scale 10 % off does not
    tree, spacing = cKDTree(pair.target), pair.meta["scaled"]["spacing"]

    def share_on_target(s: float) -> float:
        T = pair.T_target_source @ np.diag([s, s, s, 1.0])
        return float(np.mean(tree.query(pair.source @ T[:3, :3].T + T[:3, 3])[0] < spacing))

    assert share_on_target(1 / factor) > 0.2 > share_on_target(1.1 / factor)


def test_cli_synth_scaled_writes_the_scale_column(tmp_path):
    import csv

    out = run_cli("synth", "--scaled", "--n", "1", "--seed", "2", "--out", str(tmp_path / "set"))
    assert out.returncode == 0, out.stderr
    with open(tmp_path / "set" / "pairs.csv", newline="") as handle:
        (row,) = list(csv.DictReader(handle))
    assert row["gt_kind"] == "synthetic_exact_scaled" and 0.25 <= float(row["scale"]) <= 4.0
    from bufferx.datasets.pairs_csv import read_pairs_csv

    assert read_pairs_csv(tmp_path / "set" / "pairs.csv")[0].T_target_source_gt is not None  # rigid part: readable
    refused = run_cli("synth", "--scaled", "--kinds", "rgbd", "--n", "1", "--out", str(tmp_path / "other"))
    assert refused.returncode == 2 and "--kinds" in refused.stderr


def test_the_surface_fit_recovers_a_few_percent_of_scale_and_refuses_a_collapse():
    from bufferx.similarity import similarity_icp
    from bufferx.verification import TargetSurface

    target = box_scene(np.random.default_rng(0), 40000)
    source = box_scene(np.random.default_rng(1), 3000)  # another sampling of the same surfaces
    surface, voxel = TargetSurface(target), 0.05
    start = rescale_about(1.04, source.mean(axis=0))  # 4 % too large
    T = similarity_icp(source, surface, start, voxel, (3.0, 2.0, 1.5), 20)
    assert similarity_parts(T)[0] == pytest.approx(1.0, abs=0.005)
    # one plane and a source far too large for it: the fit would shrink it onto the plane; the start comes back
    plane = np.c_[np.random.default_rng(2).uniform(0, 1, (20000, 2)), np.zeros(20000)]
    blob = np.random.default_rng(3).normal(0.5, 0.3, (2000, 3))
    refused = similarity_icp(blob, TargetSurface(plane), np.eye(4), 0.2, (3.0, 2.0, 1.5), 50)
    assert similarity_parts(refused)[0] == 1.0


def test_alignment_of_many_scans_refuses_the_scale_estimate():
    from bufferx.tools.align.registration import load_pipeline

    with pytest.raises(ConfigError, match="align needs config.scale = 'fixed'"):
        load_pipeline(BufferXConfig().replace(scale="estimate"), 1)


def test_a_rough_rigid_pose_and_the_scale_estimate_do_not_mix():
    points = box_scene(np.random.default_rng(0), 500)
    with pytest.raises(ConfigError, match="init= .* needs config.scale = 'fixed'"):
        bufferx.register(points, points, scale="estimate", init=np.eye(4))


def test_the_cli_choices_are_the_configs_own():
    from typing import get_args, get_type_hints

    from bufferx.tools.options import ScaleName

    assert set(get_args(ScaleName)) == set(get_args(get_type_hints(BufferXConfig)["scale"]))


def test_a_scale_no_pass_confirms_is_no_success():
    """The passes with a stand-in for the rigid steps whose consensus always reports a residual of 0.8 on a plane
    (where the surfaces cannot tell the scale): the scale never settles, so the confident pose is no success."""
    import dataclasses

    from bufferx.inputs import prepare_pair
    from bufferx.result import RegistrationResult
    from bufferx.run_log import RunLog
    from bufferx.similarity import UNSETTLED_CAP, register_similarity

    plane = np.c_[np.random.default_rng(0).uniform(0, 2, (4000, 2)), np.zeros(4000)]
    cfg = BufferXConfig().replace(scale="estimate", solver={"scale_search": []})
    prepared = prepare_pair(plane, plane, cfg.input, np.random.default_rng(0), units_from_target=True)
    seen = []

    def solve_rigid(pair):
        seen.append(float(np.ptp(pair.source[:, 0])))
        return RegistrationResult(np.eye(4), True, 100, 0.5, 200, 0.05, {}, "lrf", ("global",), "ransac", {},
                                  confidence=0.95, scale=0.8)

    result = register_similarity(prepared, solve_rigid, cfg, np.random.default_rng(0), RunLog(None))
    assert len(seen) == cfg.solver.scale_passes and seen[1] == pytest.approx(0.8 * seen[0], rel=1e-6)
    assert [round(p.residual, 6) for p in result.scale_estimate.passes] == [0.8] * cfg.solver.scale_passes
    assert not result.success and result.confidence == UNSETTLED_CAP
    assert "did not settle" in result.failure_reason
    # the same stand-in reporting no residual settles at once and keeps its judgement
    settled = register_similarity(prepared, lambda pair: dataclasses.replace(solve_rigid(pair), scale=1.0), cfg,
                                  np.random.default_rng(0), RunLog(None))
    assert settled.success and settled.confidence == 0.95 and len(settled.scale_estimate.passes) == 1
