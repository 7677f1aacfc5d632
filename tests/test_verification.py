"""The local verification of a global pose (bufferx.verification)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bufferx.config import BufferXConfig, VerificationConfig
from bufferx.errors import ConfigError
from bufferx.geometry import make_transform, rotation_z, transform_errors
from bufferx.result import EvidenceReport, VerificationReport
from bufferx.verification import TargetSurface, aligned_overlap, strided_sample, verify_pose


def _room(seed: int = 0, n: int = 6000) -> np.ndarray:
    """Floor, two walls and a box: every pose direction is pinned."""
    rng = np.random.default_rng(seed)
    k = n // 4
    floor = np.c_[rng.uniform(0, 4, k), rng.uniform(0, 3, k), np.zeros(k)]
    wall_x = np.c_[np.zeros(k), rng.uniform(0, 3, k), rng.uniform(0, 2.5, k)]
    wall_y = np.c_[rng.uniform(0, 4, k), np.zeros(k), rng.uniform(0, 2.5, k)]
    box = np.c_[rng.uniform(1.5, 2.0, k), rng.uniform(1.0, 1.5, k), rng.uniform(0, 0.8, k)]
    return np.concatenate([floor, wall_x, wall_y, box]) + rng.normal(0, 0.002, (n, 3))


def _rot_x(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_a_pose_one_degree_off_is_refined_and_reported():
    target = _room(0)
    source = _room(1)  # another sampling of the same room, so no point pairs are exact
    T_true = np.eye(4)
    T_off = make_transform(rotation_z(np.radians(1.2)) @ _rot_x(0.8), np.array([0.04, -0.03, 0.02]))
    voxel = 0.03
    out = verify_pose(strided_sample(source, 3000), TargetSurface(target), T_off, voxel, VerificationConfig())
    rte_before, rre_before = transform_errors(T_off, T_true)
    rte, rre = transform_errors(out.T_target_source, T_true)
    assert out.accepted
    assert rre < 0.2 * rre_before and rte < 0.2 * rte_before
    assert out.rotation_deg == pytest.approx(rre_before, abs=0.3)
    assert out.overlap > 0.9
    assert out.constraint > 1e-3
    np.testing.assert_array_equal(out.T_input, T_off)


def test_a_single_plane_pins_few_directions():
    rng = np.random.default_rng(2)
    plane = np.c_[rng.uniform(0, 5, 4000), rng.uniform(0, 5, 4000), rng.normal(0, 0.001, 4000)]
    room = _room(3)
    voxel = 0.03
    flat = verify_pose(strided_sample(plane, 3000), TargetSurface(plane), np.eye(4), voxel, VerificationConfig())
    full = verify_pose(strided_sample(room, 3000), TargetSurface(room), np.eye(4), voxel, VerificationConfig())
    assert flat.constraint < 1e-4 < full.constraint


def test_the_guard_keeps_the_input_pose_when_the_refinement_loses_overlap():
    target = _room(4)
    source = _room(5)
    voxel = 0.03
    # min_overlap_ratio above any reachable ratio: the refined pose is never kept
    cfg = VerificationConfig(min_overlap_ratio=1e9)
    T_off = make_transform(rotation_z(np.radians(1.0)), np.array([0.03, 0.0, 0.0]))
    out = verify_pose(strided_sample(source, 3000), TargetSurface(target), T_off, voxel, cfg)
    assert not out.accepted
    np.testing.assert_array_equal(out.T_target_source, T_off)
    assert out.rotation_deg > 0.5  # what the ICP would have done is still reported


def test_deterministic_and_independent_of_a_far_offset():
    target, source = _room(6), _room(7)
    voxel = 0.03
    T_off = make_transform(rotation_z(np.radians(1.5)), np.array([0.05, 0.02, -0.01]))
    a = verify_pose(strided_sample(source, 3000), TargetSurface(target), T_off, voxel, VerificationConfig())
    b = verify_pose(strided_sample(source, 3000), TargetSurface(target), T_off, voxel, VerificationConfig())
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    # the same problem 5 km away: the pose moves with the frame, the evidence does not change
    o = np.array([4.5e3, -2.0e3, 300.0])
    shift = make_transform(np.eye(3), o)
    T_far = shift @ T_off @ np.linalg.inv(shift)
    c = verify_pose(strided_sample(source + o, 3000), TargetSurface(target + o), T_far, voxel, VerificationConfig())
    back = np.linalg.inv(shift) @ c.T_target_source @ shift
    rte, rre = transform_errors(back, a.T_target_source)
    assert rte < 1e-3 and rre < 0.01
    assert c.overlap == pytest.approx(a.overlap, abs=0.01)


def test_aligned_overlap_takes_a_surface_or_points_and_empty_clouds():
    cloud = _room(8, 2000)
    assert aligned_overlap(cloud, cloud, np.eye(4), 0.05) == 1.0
    assert aligned_overlap(cloud, TargetSurface(cloud), np.eye(4), 0.05) == 1.0
    assert aligned_overlap(cloud[:0], cloud, np.eye(4), 0.05) == 0.0
    assert aligned_overlap(cloud, cloud[:0], np.eye(4), 0.05) == 0.0


def test_too_little_overlap_leaves_the_pose_alone():
    target = _room(9)
    far = make_transform(np.eye(3), np.array([100.0, 0.0, 0.0]))
    out = verify_pose(strided_sample(_room(10), 3000), TargetSurface(target), far, 0.03, VerificationConfig())
    np.testing.assert_array_equal(out.T_target_source, far)
    assert out.overlap == 0.0 and out.iterations == 0


@pytest.mark.parametrize("bad", [{"distances_voxels": ()}, {"distances_voxels": (3.0, -1.0)}, {"max_points": 2},
                                 {"iterations": 0}, {"normal_neighbours": 1}, {"min_overlap_ratio": -0.5}])
def test_bad_verification_config_is_refused(bad):
    with pytest.raises(ConfigError):
        BufferXConfig().replace(verify=bad)


def test_the_pipeline_returns_the_verified_pose_and_reports_the_verification():
    from oracles import oracle_pipeline

    from bufferx.synth.pairs import make_pair

    pair = make_pair(3, kind="outdoor_lidar")
    # every scale: the early exit judges the verified evidence, so with it a run may stop where the disabled stage's
    # run goes on, and the global poses would come from different scales
    base = BufferXConfig().replace(keypoints={"num_keypoints": 300}, early_exit={"enabled": False})
    runs = {name: oracle_pipeline(pair, base.replace(verify=v)).register(pair.source, pair.target, seed=0)
            for name, v in (("on", {}), ("measure", {"apply": False}), ("off", {"enabled": False}))}
    on, measure, off = runs["on"], runs["measure"], runs["off"]
    assert isinstance(on.verification, VerificationReport) and isinstance(on.evidence, EvidenceReport)
    names = {"accepted", "rotation_deg", "shift_voxels", "overlap", "constraint", "iterations", "T_target_source_global"}
    assert {f.name for f in dataclasses.fields(on.verification)} == names == set(on.verification.to_dict())
    np.testing.assert_allclose(on.verification.T_target_source_global, off.T_target_source, atol=1e-12)
    assert "verify" in on.timings and on.evidence.constraint is not None and on.evidence.mode == "gravity"
    # measuring only returns the global pose, which is what the disabled stage returns too
    np.testing.assert_array_equal(measure.T_target_source, off.T_target_source)
    assert measure.verification.to_dict() == on.verification.to_dict() and off.verification is None
    assert off.evidence.verify_rotation_deg is None and off.evidence.overlap is not None
    # the oracle's global pose is near exact (0.2 deg); the verified one stays within the ICP's accuracy on
    # ring-structured LiDAR scans (its effect from real global poses: benchmarks/verification.py)
    _, rre_on = transform_errors(on.T_target_source, pair.T_target_source)
    assert rre_on < 1.0
    assert not np.array_equal(on.T_target_source, off.T_target_source)
    assert on.to_dict()["verification"] == on.verification.to_dict()


def test_translate_frames_and_median_displacement():
    from bufferx.geometry import median_displacement, transform_points, translate_frames

    rng = np.random.default_rng(11)
    T = make_transform(rotation_z(0.7) @ _rot_x(20.0), np.array([1.0, -2.0, 0.5]))
    d = np.array([4.5e3, -2.0e3, 300.0])
    p = rng.normal(size=(50, 3))
    # the same motion with every coordinate moved by d
    np.testing.assert_allclose(transform_points(translate_frames(T, d), p + d), transform_points(T, p) + d, atol=1e-9)
    np.testing.assert_allclose(translate_frames(translate_frames(T, d), -d), T, atol=1e-9)
    shifted = make_transform(np.eye(3), np.array([0.0, 0.3, 0.4])) @ T
    assert median_displacement(p, shifted, T) == pytest.approx(0.5)
    assert median_displacement(p[:0], shifted, T) == 0.0


def test_check_pose_says_whether_the_verified_rival_is_still_another_pose():
    """A rival the verification pulls onto the pose (12 deg about the room's centre, at a coarse voxel) is no
    rival any more; one turned 90 deg at a fine voxel stays distinct; no rival, nothing to compare."""
    from bufferx.verification import check_pose

    target, source = _room(6), _room(7)
    voxel = 0.4  # the farthest points of the turned rival move 1.3 voxels: within the 3-voxel cut-off
    centre = source.mean(axis=0)
    turn = rotation_z(np.radians(12.0))
    turned = make_transform(turn, centre - turn @ centre)
    assert rotation_error_deg_between(turned, np.eye(4)) > 10.0
    pulled = check_pose(source, target, np.eye(4), turned, voxel, VerificationConfig())
    assert not pulled.rival_distinct and pulled.rival_overlap == pytest.approx(pulled.overlap, abs=0.02)
    quarter = rotation_z(np.radians(90.0))
    away = check_pose(source, target, np.eye(4), make_transform(quarter, centre - quarter @ centre), 0.03,
                      VerificationConfig())
    assert away.rival_distinct and away.rival_overlap < away.overlap and away.rival_advantage < -3.0
    # the advantage is the paired statistic of the two poses' overlap masks: the pose against itself is 0
    assert check_pose(source, target, np.eye(4), np.eye(4), 0.03, VerificationConfig()).rival_advantage == 0.0
    alone = check_pose(source, target, np.eye(4), None, voxel, VerificationConfig())
    assert not alone.rival_distinct and alone.rival_overlap == 0.0 and alone.rival_advantage == 0.0
    unverified = check_pose(source, target, np.eye(4), turned, voxel, VerificationConfig(enabled=False))
    assert unverified.verification is None and unverified.rival_distinct


def rotation_error_deg_between(A: np.ndarray, B: np.ndarray) -> float:
    return transform_errors(A, B)[1]


def test_checks_sharing_one_target_surface_equal_checks_on_the_points():
    """The pipeline builds one TargetSurface per bootstrap estimate for all its pose checks: whatever an earlier
    check left in its normal cache, each check is the one a fresh surface gives, bit for bit."""
    from bufferx.verification import check_pose

    target, source = _room(8), _room(9)
    voxel, cfg = 0.05, VerificationConfig()
    centre = source.mean(axis=0)
    poses = [make_transform(rotation_z(np.radians(a)) @ _rot_x(b), centre - rotation_z(np.radians(a)) @ centre
                            + np.array([0.02, -0.01, 0.0])) for a, b in ((2.0, 1.0), (-3.0, 0.5), (40.0, 0.0))]
    shared = TargetSurface(target, cfg.normal_neighbours)
    for T, T_rival in ((poses[0], poses[2]), (poses[1], None), (poses[1], poses[0])):
        on_shared = check_pose(source, shared, T, T_rival, voxel, cfg)
        on_points = check_pose(source, target, T, T_rival, voxel, cfg)
        np.testing.assert_array_equal(on_shared.verification.T_target_source, on_points.verification.T_target_source)
        assert (on_shared.overlap, on_shared.rival_overlap, on_shared.rival_distinct, on_shared.rival_advantage) == \
            (on_points.overlap, on_points.rival_overlap, on_points.rival_distinct, on_points.rival_advantage)
        assert on_shared.verification.constraint == on_points.verification.constraint
