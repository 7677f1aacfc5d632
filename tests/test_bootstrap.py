import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bufferx import patch_radii
from bufferx.bootstrap import (
    ground_flatness,
    ground_normal_direction,
    retry_estimate,
    tilt_deg,
    CloudShape,
    analyse_shape,
    choose_mode,
    estimate_up,
    estimate_viewpoint,
    radius_cap,
    run_bootstrap,
    up_disagreement_deg,
    voxel_size_from_shape,
    whole_clouds,
)
from bufferx.config import BootstrapConfig
from bufferx.errors import ConfigError, PointCloudError
from bufferx.patch_radii import estimate_radii
from bufferx.geometry import random_rotation
from bufferx.sampling import farthest_point_sampling, voxel_downsample
from scenes import ring_scan

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def grid(nx: int, ny: int, zs, spacing: float = 0.1) -> np.ndarray:
    x, y, z = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, np.asarray(zs), indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


def make_shape(num_points: int, sphericity: float, abs_cos: float) -> CloudShape:
    v3 = np.array([math.sqrt(1 - abs_cos**2), 0.0, abs_cos])
    return CloudShape(num_points, np.array([1.0, 0.5, sphericity]), v3, sphericity, 1.0, abs_cos, 10.0)


# --- shape and voxel size ---------------------------------------------------------------
def test_flat_grid_is_disc_like_with_known_extent():
    points = grid(41, 41, [0.0, 0.02])  # 4 m x 4 m, 2 cm thick
    shape = analyse_shape(points, 1.0, np.random.default_rng(0))
    # var_z = 0.01^2, var_x = var_y = (41^2 - 1) / 12 * 0.1^2 = 1.4
    assert shape.sphericity == pytest.approx(1e-4 / 1.4, rel=1e-9)
    assert shape.extent_v3 == pytest.approx(0.02, abs=1e-12)
    assert shape.abs_cos_v3_z == pytest.approx(1.0, abs=1e-12)
    assert shape.num_points == len(points)
    assert shape.bounding_box_diagonal == pytest.approx(math.sqrt(4**2 + 4**2 + 0.02**2))
    assert voxel_size_from_shape(shape, BootstrapConfig()) == pytest.approx(0.010 * math.sqrt(0.02), rel=1e-9)


def test_box_grid_is_spheric():
    points = grid(41, 21, np.arange(11) * 0.1)  # 4 x 2 x 1 m lattice
    shape = analyse_shape(points, 1.0, np.random.default_rng(0))
    # var_z = (11^2 - 1) / 12 * 0.01 = 0.1, var_x = 1.4 -> sphericity 1/14 > 0.05
    assert shape.sphericity == pytest.approx(0.1 / 1.4, rel=1e-9)
    assert shape.extent_v3 == pytest.approx(1.0, abs=1e-12)
    assert voxel_size_from_shape(shape, BootstrapConfig()) == pytest.approx(0.015, rel=1e-9)


def test_voxel_floor_and_tilted_disc():
    points = grid(41, 41, [0.0, 0.001])
    R = random_rotation(np.random.default_rng(4))
    shape = analyse_shape(points @ R.T, 1.0, np.random.default_rng(0))
    assert shape.extent_v3 == pytest.approx(0.001, abs=1e-9)
    assert shape.abs_cos_v3_z == pytest.approx(abs(R[2, 2]), abs=1e-9)  # the normal is R e_z
    assert voxel_size_from_shape(shape, BootstrapConfig()) == 0.001  # 0.01 * sqrt(0.001) < floor


def test_extent_uses_all_points_not_the_sample():
    points = np.vstack([grid(60, 60, [0.0, 0.02]), [[3.0, 3.0, 5.0]]])
    rng = np.random.default_rng(0)
    shape = analyse_shape(points, 0.1, rng)
    assert shape.sphericity < 0.05 and shape.abs_cos_v3_z > 0.999
    assert shape.extent_v3 == pytest.approx(5.0, abs=0.02)


def test_shape_of_degenerate_clouds_is_refused():
    with pytest.raises(PointCloudError, match="at least 3"):
        analyse_shape(np.zeros((2, 3)), 0.1, np.random.default_rng(0))
    with pytest.raises(PointCloudError, match="coincide"):
        analyse_shape(np.ones((50, 3)), 0.1, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="sample_ratio"):
        analyse_shape(np.random.default_rng(0).normal(size=(50, 3)), 0.0, np.random.default_rng(0))
    small = analyse_shape(np.eye(3), 0.1, np.random.default_rng(0))  # 3 points: the sample is all of them
    assert small.num_points == 3


# --- radii -------------------------------------------------------------------------------------
def brute_force_radii(points, shares, num_queries, seed, min_neighbours=0):
    queries = points[farthest_point_sampling(points, num_queries, np.random.default_rng(seed))]
    dist = np.linalg.norm(queries[:, None] - points[None], axis=2)  # (Q, N) dense, fine when small
    pooled = np.sort(dist.ravel())
    n, q = len(points), len(queries)
    radii = []
    for tau in shares:
        needed = max(tau / 100.0 * n, 1.0 + min_neighbours)
        # smallest pooled distance r with mean count (d <= r) >= needed
        counts = np.searchsorted(pooled, pooled, side="right") / q
        radii.append(pooled[np.argmax(counts >= needed - 1e-9)])
    return radii, dist


@pytest.mark.parametrize("bins", [None, 7])
def test_radii_equal_brute_force(monkeypatch, bins):
    if bins is not None:  # a coarse histogram: many values share a bin, the partial sort inside it decides
        monkeypatch.setattr(patch_radii, "_BINS", bins)
    points = np.random.default_rng(1).uniform(size=(600, 3)) * [1.0, 2.0, 0.3]
    shares = (5.0, 2.0, 0.5, 37.3, 100.0)
    got = estimate_radii(points, shares, 50, np.random.default_rng(3))
    expected, dist = brute_force_radii(points, shares, 50, 3)
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0)
    for tau, r in zip(shares, got):  # the defining property: smallest r reaching the share
        assert (dist <= r * (1 + 1e-12)).sum(axis=1).mean() >= tau / 100 * 600 - 1e-9
        assert (dist < r * (1 - 1e-12)).sum(axis=1).mean() < tau / 100 * 600


def test_radii_neighbour_floor():
    tiny = np.random.default_rng(2).uniform(size=(600, 3))[:30]
    # 0.5 % of 30 points is below the query itself: r would be 0 without the floor
    assert estimate_radii(tiny, (0.5,), 10, np.random.default_rng(0)) == (0.0,)
    floored = estimate_radii(tiny, (0.5,), 10, np.random.default_rng(0), min_neighbours=1)
    expected, _ = brute_force_radii(tiny, (0.5,), 10, 0, min_neighbours=1)
    assert floored[0] == pytest.approx(expected[0], rel=1e-12)


def test_radii_reject_bad_shares():
    points = np.random.default_rng(0).uniform(size=(100, 3))
    with pytest.raises(ConfigError, match="share"):
        estimate_radii(points, (0.0,), 10, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="radius_queries"):
        estimate_radii(points, (5.0,), 0, np.random.default_rng(0))


def test_radius_cap_rules():
    cfg = BootstrapConfig()
    assert radius_cap(replace(cfg, radius_cap_rule="absolute"), 0.02) == 5.0
    assert radius_cap(replace(cfg, radius_cap_rule="voxel", radius_cap_voxels=200.0), 0.02) == pytest.approx(4.0)
    assert radius_cap(replace(cfg, radius_cap_rule="none"), 0.02) is None


# --- mode ---------------------------------------------------------------------------------------
def test_mode_rule_both():
    cfg = BootstrapConfig()
    level_disc = make_shape(1000, 0.01, 0.99)
    tilted_disc = make_shape(2000, 0.01, 0.75)
    spheric = make_shape(1000, 0.10, 0.99)
    assert choose_mode(level_disc, level_disc, cfg) == "gravity"
    assert choose_mode(level_disc, tilted_disc, cfg) == "lrf"
    assert choose_mode(spheric, level_disc, cfg) == "lrf"
    assert choose_mode(make_shape(10, 0.05, 0.99), level_disc, cfg) == "lrf"  # strict <
    assert choose_mode(make_shape(10, 0.01, 0.98), level_disc, cfg) == "lrf"  # strict >


def test_mode_rule_reference_cloud_and_pins():
    cfg = BootstrapConfig(gravity_rule="reference_cloud")
    level_big = make_shape(5000, 0.01, 0.99)
    tilted_small = make_shape(1000, 0.01, 0.70)
    assert choose_mode(tilted_small, level_big, cfg) == "gravity"  # looks at the bigger target only
    assert choose_mode(level_big, tilted_small, cfg) == "gravity"  # bigger source
    assert choose_mode(make_shape(1000, 0.01, 0.99), make_shape(1000, 0.01, 0.7), cfg) == "lrf"  # tie: target
    assert choose_mode(make_shape(1000, 0.01, 0.7), make_shape(1000, 0.01, 0.99), cfg) == "gravity"
    assert choose_mode(level_big, level_big, BootstrapConfig(gravity_aligned=False)) == "lrf"
    spheric = make_shape(10, 0.3, 0.1)
    assert choose_mode(spheric, spheric, BootstrapConfig(gravity_aligned=True)) == "gravity"


# --- run_bootstrap ------------------------------------------------------------------------------
def lidar_like(seed: int, n: int) -> np.ndarray:
    """Ground plane plus a few vertical walls: disc-like and level."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-5, 5, size=(n, 2)), rng.normal(0, 0.02, n)]
    walls = np.c_[rng.uniform(-5, 5, n // 10), np.full(n // 10, 4.0), rng.uniform(0, 1.0, n // 10)]
    return np.vstack([ground, walls])


def test_run_bootstrap_estimates_everything():
    source, target = lidar_like(0, 6000), lidar_like(1, 5000)
    cfg = BootstrapConfig(radius_queries=200)
    est = run_bootstrap(source, target, cfg, np.random.default_rng(0))
    assert est.reference == "source" and est.mode == "gravity"
    assert est.voxel_size == pytest.approx(voxel_size_from_shape(est.shapes["source"], cfg))
    assert list(est.radii) == ["global", "middle", "local"]
    assert est.radii["global"] > est.radii["middle"] > est.radii["local"] > 0
    assert est.estimated == {"voxel_size": True, "radii": True, "mode": True}
    dense = est.source_down if est.density_reference == "source" else est.target_down
    assert len(dense) == max(len(est.source_down), len(est.target_down))
    expected = estimate_radii(dense, cfg.scale_shares_percent, 200, _rng_after_shapes(source, target, cfg))
    assert tuple(est.radii.values()) == pytest.approx(expected, rel=1e-12)
    assert est.radius_cap == pytest.approx(200 * est.voxel_size)
    assert est.warnings == () and est.notes == ()


def _rng_after_shapes(source, target, cfg):
    rng = np.random.default_rng(0)
    analyse_shape(source, cfg.sample_ratio, rng)
    analyse_shape(target, cfg.sample_ratio, rng)
    return rng


def test_run_bootstrap_pins_and_reference_ties():
    cloud = lidar_like(2, 3000)
    cfg = BootstrapConfig(voxel_size=0.5, radii=(3.0, 2.0, 1.0), gravity_aligned=False)
    est = run_bootstrap(cloud, cloud[::-1].copy(), cfg, np.random.default_rng(0))
    assert est.reference == "target"  # tie
    assert est.voxel_size == 0.5 and est.radii == {"global": 3.0, "middle": 2.0, "local": 1.0}
    assert est.mode == "lrf"
    assert est.estimated == {"voxel_size": False, "radii": False, "mode": False}
    np.testing.assert_allclose(est.source_down, est.target_down, atol=1e-9)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"voxel_size": -1.0}, "bootstrap.voxel_size"),
        ({"voxel_size": float("nan")}, "bootstrap.voxel_size"),
        ({"radii": (1.0, 0.0, 1.0)}, r"bootstrap.radii\[1\]"),
        ({"radii": (1.0, float("inf"), 1.0)}, r"bootstrap.radii\[1\]"),
    ],
)
def test_run_bootstrap_rejects_bad_pins(changes, message):
    cloud = lidar_like(0, 500)
    with pytest.raises(ConfigError, match=message):
        run_bootstrap(cloud, cloud, replace(BootstrapConfig(), **changes), np.random.default_rng(0))


def test_run_bootstrap_notes_what_it_decided_and_warns_of_nothing_routine():
    # a capped radius or a share rounded up to 2 points is the rule working, not something to fix: notes,
    # not warnings (the units of the clouds are the input stage's check, tests/test_units.py)
    cloud = lidar_like(3, 2000)
    cfg = BootstrapConfig(radius_queries=100, radius_cap_rule="absolute", radius_cap=1.0)
    huge = run_bootstrap(cloud * 1500.0, cloud * 1500.0, cfg, np.random.default_rng(0))  # spans ~20 km
    assert all(r == 1.0 for r in huge.radii.values())
    assert sum("capped at 1" in n for n in huge.notes) == 3 and huge.warnings == ()
    small = lidar_like(4, 120)
    est = run_bootstrap(small, small, BootstrapConfig(radius_queries=50), np.random.default_rng(0))
    assert any("under 2 points" in n for n in est.notes) and est.warnings == ()


def test_run_bootstrap_on_bunny_scans():
    ply = DATA / "clouds" / "stanford_bunny_scans"
    if not (ply / "bun000.ply").exists():
        pytest.skip("shared data not present")
    o3d = pytest.importorskip("open3d")
    source = np.asarray(o3d.io.read_point_cloud(str(ply / "bun000.ply")).points, dtype=np.float64)
    target = np.asarray(o3d.io.read_point_cloud(str(ply / "bun045.ply")).points, dtype=np.float64)
    est = run_bootstrap(source, target, BootstrapConfig(radius_queries=500), np.random.default_rng(0))
    assert 0.004 <= est.voxel_size <= 0.005  # ALGORITHM 1.1 measured range
    assert est.mode == "lrf"
    assert all(0.05 < s.sphericity for s in est.shapes.values())


def test_voxel_is_capped_by_the_cloud_size():
    # a 3 mm cloud: the sqrt formula (and the 1 mm floor) would give a voxel as large as a third of the
    # cloud; the cap keeps it at 3 % of the bounding-box diagonal
    points = grid(41, 41, [0.0, 0.0003]) * 0.003
    shape = analyse_shape(points, 1.0, np.random.default_rng(0))
    voxel = voxel_size_from_shape(shape, BootstrapConfig())
    assert voxel == pytest.approx(0.03 * shape.bounding_box_diagonal, rel=1e-9)
    assert voxel < 0.001
    # metre-sized clouds are not affected
    big = analyse_shape(grid(41, 41, [0.0, 0.3]), 1.0, np.random.default_rng(0))
    assert voxel_size_from_shape(big, BootstrapConfig()) == voxel_size_from_shape(
        big, BootstrapConfig(voxel_max_diagonal_fraction=1e9))


# --- the up-direction guard of gravity mode ------------------------------------------------------
def _axis_rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = math.radians(degrees)
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def scan_like(seed: int, n: int = 8000) -> np.ndarray:
    """A simulated level LiDAR scan: a 40 m ground disc (2 cm noise) with four walls up to 3 m."""
    rng = np.random.default_rng(seed)
    r, phi = 20.0 * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * math.pi, n)
    ground = np.c_[r * np.cos(phi), r * np.sin(phi), rng.normal(0, 0.02, n)]
    m = n // 8
    walls = [np.c_[rng.uniform(-12, 12, m), np.full(m, y), rng.uniform(0, 3, m)] for y in (-12.0, 12.0)]
    walls += [np.c_[np.full(m, x), rng.uniform(-12, 12, m), rng.uniform(0, 3, m)] for x in (-12.0, 12.0)]
    return np.vstack([ground, *walls])


def test_up_estimate_on_a_tilted_plane_and_walls_scene():
    scene = scan_like(5)
    for tilt, seed in ((0.0, 0), (7.0, 1), (10.0, 2), (15.0, 3)):
        rng = np.random.default_rng(seed)
        R = _axis_rotation(np.r_[rng.normal(size=2), 0.0], tilt) @ _axis_rotation([0, 0, 1], rng.uniform(0, 360))
        points = scene @ R.T
        truth = R[:, 2]
        v3 = analyse_shape(points, 1.0, np.random.default_rng(0)).v3
        up = estimate_up(points, v3)
        assert np.linalg.norm(up) == pytest.approx(1.0) and up[2] > 0
        error = math.degrees(math.acos(min(1.0, float(up @ truth))))
        assert error < 0.2, (tilt, error)
        v3_error = math.degrees(math.acos(min(1.0, abs(float(v3 @ truth)))))
        assert error <= v3_error + 1e-9  # the walls (on one side more than the other) pull v3 off
        assert up_disagreement_deg(up, np.array([0.0, 0.0, 1.0])) == pytest.approx(tilt, abs=0.2)


def test_up_disagreement_ignores_yaw():
    up = _axis_rotation([1, 0, 0], 4.0)[:, 2]
    assert up_disagreement_deg(up, _axis_rotation([0, 0, 1], 90.0) @ up) == pytest.approx(0.0, abs=1e-9)
    assert up_disagreement_deg(up, np.array([0.0, 0.0, 1.0])) == pytest.approx(4.0, abs=1e-9)


def test_level_scan_pair_is_gravity_and_a_tilted_source_is_lrf_with_a_note():
    source, target = scan_like(0), scan_like(1)
    yaw = _axis_rotation([0, 0, 1], 40.0)
    cfg = BootstrapConfig(radius_queries=100, tilt_rule="lrf")  # levelling: the next test
    level = run_bootstrap(source @ yaw.T, target, cfg, np.random.default_rng(0))
    assert level.mode == "gravity" and level.up_disagreement_deg < 0.3
    assert not any("up directions" in n for n in level.notes)
    assert set(level.up) == {"source", "target"}
    tilt = _axis_rotation([1, 1, 0], 10.0) @ yaw  # within the 11.5 deg level test, 10 deg from the target
    tilted = run_bootstrap(source @ tilt.T, target, cfg, np.random.default_rng(0))
    assert tilted.shapes["source"].is_level(cfg.gravity_min_abs_cos)  # the old rule said gravity
    assert choose_mode(tilted.shapes["source"], tilted.shapes["target"], cfg) == "gravity"
    assert tilted.mode == "lrf"
    assert tilted.up_disagreement_deg == pytest.approx(10.0, abs=0.3)
    assert any("up directions differ by 10." in n and "LRF mode" in n for n in tilted.notes)
    # the guard draws nothing: everything else is what the guard-off run gives
    off = run_bootstrap(source @ tilt.T, target, replace(cfg, gravity_max_up_disagreement_deg=None),
                        np.random.default_rng(0))
    assert off.mode == "gravity" and off.radii == tilted.radii and off.voxel_size == tilted.voxel_size
    # a pinned mode is kept
    pinned = run_bootstrap(source @ tilt.T, target, replace(cfg, gravity_aligned=True), np.random.default_rng(0))
    assert pinned.mode == "gravity" and not any("up directions" in n for n in pinned.notes)


def test_the_retry_of_a_pair_solved_in_gravity_mode_as_given_is_the_same_estimate_in_lrf_mode():
    source, target = scan_like(0), scan_like(1)
    cfg = BootstrapConfig(radius_queries=100, tilt_rule="lrf")
    est = run_bootstrap(source @ _axis_rotation([0, 0, 1], 40.0).T, target, cfg, np.random.default_rng(0))
    assert est.mode == "gravity" and est.levelling is None and est.region is None
    plan = retry_estimate(est, cfg, np.random.default_rng(0))
    again = plan.estimate
    assert (plan.dropped, plan.instead) == ("gravity mode", "the clouds in LRF mode") and again.mode == "lrf"
    assert again.radii == est.radii and again.voxel_size == est.voxel_size
    assert again.source_down is est.source_down and again.target_down is est.target_down
    assert any("solved again in LRF mode" in n for n in again.notes)
    # a mode the user pinned is no assumption to drop: no retry
    pinned = run_bootstrap(source, target, replace(cfg, gravity_aligned=True), np.random.default_rng(0))
    assert pinned.mode == "gravity" and retry_estimate(pinned, cfg, np.random.default_rng(0)) is None


def test_a_tilted_scan_is_levelled_by_its_own_up_and_solved_in_gravity_mode():
    source, target = scan_like(0), scan_like(1)
    cfg = BootstrapConfig(radius_queries=100)
    origin = np.array([1.0, -2.0, 0.5])
    for degrees in (10.0, 45.0):
        tilt = _axis_rotation([1, 1, 0], degrees) @ _axis_rotation([0, 0, 1], 40.0)
        tilted_source = (source - origin) @ tilt.T + origin  # tilted about its sensor
        est = run_bootstrap(tilted_source, target, cfg, np.random.default_rng(0), origin)
        assert est.mode == "gravity" and est.levelling is not None
        assert any("levelled by its own up direction" in n and f"source tilted {degrees:.1f}" in n for n in est.notes)
        # each levelled cloud's up is +z, and the levelling turns about the sensor origin
        for role in ("source", "target"):
            assert tilt_deg(est.up[role]) < 0.3
            motion = est.levelling[role]
            assert np.allclose(motion[:3, :3] @ origin + motion[:3, 3], origin)
        # the levelled source is the scene turned upright: a yaw of the untilted source about the origin
        R_source = est.levelling["source"][:3, :3] @ tilt
        assert abs(R_source[2, 2]) > math.cos(math.radians(0.3))
        # a pose between the levelled clouds comes back composed with both levellings
        T_levelled = np.eye(4)
        T_levelled[:3, 3] = [0.5, 0.0, 0.0]
        composed = est.to_working_frame(T_levelled)
        assert np.allclose(composed, np.linalg.inv(est.levelling["target"]) @ T_levelled @ est.levelling["source"])
        # the retry bootstraps the clouds as given: LRF mode, what tilt_rule="lrf" gives with the same draws
        plan = retry_estimate(est, cfg, np.random.default_rng(0))
        again = plan.estimate
        assert (plan.dropped, plan.instead) == ("the levelled clouds", "the clouds as given")
        assert again.mode == "lrf" and again.levelling is None
        lrf = run_bootstrap(tilted_source, target, replace(cfg, tilt_rule="lrf"), np.random.default_rng(0), origin)
        assert lrf.mode == "lrf" and np.array_equal(lrf.source_down, again.source_down) and lrf.radii == again.radii
    # past level_max_tilt_deg, or without a flat ground, the pair stays in LRF mode
    tilt = _axis_rotation([1, 1, 0], 45.0)
    assert run_bootstrap(source @ tilt.T, target, replace(cfg, level_max_tilt_deg=30.0),
                         np.random.default_rng(0)).levelling is None
    plane = np.c_[np.random.default_rng(4).uniform(-10, 10, (3000, 2)), np.zeros(3000)]
    bowl = plane + np.c_[np.zeros((3000, 2)), 0.2 * np.sum(plane[:, :2] ** 2, axis=1)]  # a near-field shell
    up = np.array([0.0, 0.0, 1.0])
    assert ground_flatness(plane, up) < 1e-12 and ground_flatness(bowl, up) > 0.05
    assert ground_flatness(source, up) < cfg.level_max_ground_flatness  # the scan's ground
    assert run_bootstrap(source @ tilt.T, target, replace(cfg, level_max_ground_flatness=1e-9),
                         np.random.default_rng(0)).levelling is None
    with pytest.raises(ConfigError, match="tilt_rule"):
        run_bootstrap(source @ tilt.T, target, replace(cfg, tilt_rule="upright"), np.random.default_rng(0))


def near_field_like(seed: int, n: int = 4000) -> np.ndarray:
    """A near-field wide-field scan: a 5 m ground patch beside a 15 m facade and a vehicle-sized box, so that
    the smallest principal axis is no up direction (79 deg off) and the cloud is not disc-like."""
    rng = np.random.default_rng(seed)
    r, phi = 5.0 * np.sqrt(rng.uniform(size=n)), rng.uniform(0, 2 * math.pi, n)
    ground = np.c_[r * np.cos(phi), r * np.sin(phi), rng.normal(0, 0.01, n)]
    wall = np.c_[np.full(n, 2.0), rng.uniform(-5, 5, n), rng.uniform(0, 15, n)]
    box = np.c_[rng.uniform(-3, -1, n // 2), np.full(n // 2, -1.0), rng.uniform(0.3, 1.5, n // 2)]
    return np.vstack([ground, wall, box])


def test_ground_normal_start_finds_the_ground_where_v3_does_not():
    scene = near_field_like(0)
    R = _axis_rotation([1.0, 0.3, 0.0], 25.0) @ _axis_rotation([0, 0, 1], 70.0)
    points = voxel_downsample(scene @ R.T, 0.1)
    truth = R[:, 2]
    angle = lambda u: math.degrees(math.acos(min(1.0, abs(float(u @ truth)))))
    start = ground_normal_direction(points, 60.0)
    assert start is not None and start[2] > 0 and angle(start) < 1.0
    v3 = analyse_shape(points, 1.0, np.random.default_rng(0)).v3
    assert angle(estimate_up(points, start)) < 0.5
    assert angle(estimate_up(points, v3)) > 5.0  # from v3 the lowest points are facade and ground
    # deterministic, and none without normals near +z (a wall seen from a sensor whose z lies in it)
    assert np.array_equal(start, ground_normal_direction(points, 60.0))
    wall = np.c_[np.zeros(2000), np.random.default_rng(1).uniform(-5, 5, (2000, 2))]
    assert ground_normal_direction(wall, 60.0) is None


def test_a_wide_field_scan_beside_a_ground_vehicle_scan_is_levelled_by_its_ground():
    target = scan_like(1)  # disc-like, level
    tilt = _axis_rotation([1.0, 0.3, 0.0], 25.0) @ _axis_rotation([0, 0, 1], 70.0)
    source = near_field_like(0) @ tilt.T
    cfg = BootstrapConfig(radius_queries=100)
    est = run_bootstrap(source, target, cfg, np.random.default_rng(0))
    assert not est.shapes["source"].is_disc_like(cfg.sphericity_threshold)
    assert est.levelling is not None and est.mode == "gravity"
    assert abs((est.levelling["source"][:3, :3] @ tilt)[2, 2]) > math.cos(math.radians(1.0))
    # the settings before: both clouds disc-like (LRF mode), or the up from v3 (no flat lowest points)
    both = run_bootstrap(source, target, replace(cfg, level_min_disc_like=2), np.random.default_rng(0))
    assert both.levelling is None
    assert run_bootstrap(source, target, replace(cfg, up_start="v3"), np.random.default_rng(0)).levelling is None
    with pytest.raises(ConfigError, match="up_start"):
        run_bootstrap(source, target, replace(cfg, up_start="gravity"), np.random.default_rng(0))


def test_clouds_tilted_alike_in_different_directions_are_levelled_though_they_pass_the_gravity_test():
    source_tilt = _axis_rotation([1.0, 0.0, 0.0], 8.0) @ _axis_rotation([0, 0, 1], 30.0)
    target_tilt = _axis_rotation([0.0, 1.0, 0.0], 9.0)
    source, target = scan_like(0) @ source_tilt.T, scan_like(1) @ target_tilt.T
    cfg = BootstrapConfig(radius_queries=100)
    before = run_bootstrap(source, target, replace(cfg, level_above_tilt_deg=None), np.random.default_rng(0))
    assert before.mode == "gravity" and before.levelling is None  # the guard sees |8 - 9| = 1 deg
    assert before.up_disagreement_deg < cfg.gravity_max_up_disagreement_deg
    now = run_bootstrap(source, target, cfg, np.random.default_rng(0))
    assert now.mode == "gravity" and now.levelling is not None
    # levelled, the pair differs by a yaw only: the source's tilt undone, the target's too
    R = now.levelling["target"][:3, :3] @ target_tilt @ source_tilt.T @ now.levelling["source"][:3, :3].T
    assert abs(R[2, 2]) > math.cos(math.radians(0.5))
    # level clouds are solved as before: nothing to level below the bound
    level = run_bootstrap(scan_like(0), scan_like(1), cfg, np.random.default_rng(0))
    assert level.mode == "gravity" and level.levelling is None


def test_mode_guard_threshold():
    cfg = BootstrapConfig()
    level = make_shape(1000, 0.01, 0.99)
    assert choose_mode(level, level, cfg, up_disagreement=2.4) == "gravity"
    assert choose_mode(level, level, cfg, up_disagreement=2.6) == "lrf"
    assert choose_mode(level, level, replace(cfg, gravity_max_up_disagreement_deg=None), 30.0) == "gravity"
    assert choose_mode(level, level, replace(cfg, gravity_aligned=True), 30.0) == "gravity"


# --- overlap region [ours] ------------------------------------------------------------------------
def test_viewpoint_is_where_the_scan_is_densest_and_moves_with_the_cloud():
    scan = ring_scan((7.0, -3.0), 60.0, 0)
    viewpoint = estimate_viewpoint(scan)
    assert np.linalg.norm(viewpoint[:2] - [7.0, -3.0]) < 0.05 * 120  # within one viewpoint cell
    R, t = random_rotation(np.random.default_rng(1)), np.array([40.0, -12.0, 5.0])
    moved = estimate_viewpoint(scan @ R.T + t)
    assert np.linalg.norm(moved - (R @ viewpoint + t)) < 0.05 * 120
    # a cloud of even density (a fused or CAD cloud) has no single scanner: no viewpoint
    even = np.random.default_rng(2).uniform(-1, 1, (20000, 3))
    assert estimate_viewpoint(even) is None and estimate_viewpoint(np.ones((10, 3))) is None


def test_overlap_region_fires_for_a_near_field_scan_beside_a_long_range_one():
    near, far = ring_scan((0.0, 0.0), 15.0, 1, per_ring=300), ring_scan((1.0, 0.5), 100.0, 2, per_ring=3000)
    R, t = random_rotation(np.random.default_rng(3)), np.array([30.0, 20.0, -4.0])
    source = near @ R.T + t  # the near scan anywhere: the rule reads no frame origin
    cfg = BootstrapConfig(radius_queries=200)
    est = run_bootstrap(source, far, cfg, np.random.default_rng(0))
    region = est.region
    assert region is not None and region.far_role == "target" and region.near_role == "source"
    assert region.reach["target"] > cfg.overlap_min_reach_ratio * region.reach["source"]
    assert region.radius == pytest.approx(cfg.overlap_margin * region.reach["source"])
    assert est.keypoint_region("source") is None
    ball = est.keypoint_region("target")
    assert np.linalg.norm(np.asarray(ball[:2]) - [1.0, 0.5]) < 6.0 and 15.0 < ball[3] < 25.0
    assert any("overlap region" in note for note in est.notes)
    # the radii serve the region: smaller than from the whole long-range cloud (the reference)
    whole = run_bootstrap(source, far, replace(cfg, overlap_region="whole"), np.random.default_rng(0))
    assert whole.region is None and whole.keypoint_region("target") is None
    assert all(est.radii[k] <= whole.radii[k] for k in est.radii)  # (the voxel cap binds on the global radius)
    assert est.radii["local"] < 0.5 * whole.radii["local"]
    assert whole.voxel_size == est.voxel_size and whole.mode == est.mode
    # whole_clouds gives the reference estimate back from the region's (same draws after the shapes)
    again = whole_clouds(est, cfg, _rng_after_shapes(source, far, cfg))
    assert again.region is None and again.radii == pytest.approx(whole.radii)
    assert not any("overlap region" in note for note in again.notes)


def test_overlap_region_stays_off_for_scans_of_similar_reach_and_when_switched_off():
    a, b = ring_scan((0.0, 0.0), 40.0, 4), ring_scan((3.0, 0.0), 45.0, 5)
    assert run_bootstrap(a, b, BootstrapConfig(radius_queries=200), np.random.default_rng(0)).region is None
    near, far = ring_scan((0.0, 0.0), 15.0, 1), ring_scan((1.0, 0.5), 100.0, 2)
    off = BootstrapConfig(radius_queries=200, overlap_region="whole")
    assert run_bootstrap(near, far, off, np.random.default_rng(0)).region is None


@pytest.mark.parametrize("changes, message", [
    ({"overlap_region": "crop"}, "overlap_region"),
    ({"overlap_margin": 0.5}, "overlap_margin"),
    ({"overlap_min_reach_ratio": float("nan")}, "overlap_min_reach_ratio"),
])
def test_overlap_region_refuses_bad_settings(changes, message):
    near, far = ring_scan((0.0, 0.0), 15.0, 1), ring_scan((1.0, 0.5), 100.0, 2)
    with pytest.raises(ConfigError, match=message):
        run_bootstrap(near, far, BootstrapConfig(radius_queries=200, **changes), np.random.default_rng(0))
