"""Simulated scenes, sensors and pairs: determinism, exact ground truth, sensor models, data-set writer."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from bufferx.errors import ConfigError  # noqa: E402
from bufferx.geometry import invert_transform, make_transform, transform_points  # noqa: E402
from bufferx.io import read_points  # noqa: E402
from bufferx.synth import pairs as P  # noqa: E402
from bufferx.synth import sensors as S  # noqa: E402
from bufferx.synth.scenes import MeshBuilder, Scene, make_scene  # noqa: E402

SHARED_CSV = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"
FAST = 0.25  # ray-count factor that keeps every pair well under a second


def _plane_distances(scene: S.MeshRaycastingScene, points_world: np.ndarray) -> np.ndarray:
    """Float64 distance of each point to the plane of its closest triangle (N,)."""
    ids = scene.compute_closest_points(o3d.core.Tensor(points_world.astype(np.float32)))["primitive_ids"].numpy()
    return np.abs(np.einsum("ij,ij->i", scene.triangle_normals[ids], points_world) - scene.triangle_offsets[ids])


def _surface_distances(scene: S.MeshRaycastingScene, mesh, points_world: np.ndarray) -> np.ndarray:
    """Float64 distance to the mesh surface for points on or next to it (N,).

    The float32 closest-point query can name a neighbouring triangle for points within
    ~1 mm of an edge; those few are re-checked against every triangle whose bounding box
    holds them: a point on a triangle lies in its box and on its plane."""
    d = _plane_distances(scene, points_world)
    vertices = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]
    lo, hi = vertices.min(axis=1) - 1e-7, vertices.max(axis=1) + 1e-7
    for i in np.flatnonzero(d > 1e-9):
        p = points_world[i]
        candidates = np.flatnonzero(np.all((lo <= p) & (p <= hi), axis=1))
        if len(candidates):
            planes = np.abs(scene.triangle_normals[candidates] @ p - scene.triangle_offsets[candidates])
            d[i] = min(d[i], planes.min())
    return d


def _box_scene(size=(20.0, 20.0, 20.0), center=(0.0, 0.0, 0.0)) -> S.MeshRaycastingScene:
    builder = MeshBuilder()
    builder.box(size, center)
    return S.MeshRaycastingScene(builder.build())


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_pairs_and_other_seeds_differ():
    a = P.make_pair(11, "outdoor_lidar", resolution=FAST)
    b = P.make_pair(11, "outdoor_lidar", resolution=FAST)
    c = P.make_pair(12, "outdoor_lidar", resolution=FAST)
    np.testing.assert_array_equal(a.source, b.source)
    np.testing.assert_array_equal(a.target, b.target)
    np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
    assert a.meta == b.meta and a.overlap == b.overlap
    assert a.source.shape != c.source.shape or not np.array_equal(a.source, c.source)
    assert not np.allclose(a.T_target_source, c.T_target_source)


def test_scenes_are_deterministic():
    for kind in ("room", "street", "object"):
        m1 = make_scene(kind, np.random.default_rng(4)).mesh
        m2 = make_scene(kind, np.random.default_rng(4)).mesh
        m3 = make_scene(kind, np.random.default_rng(5)).mesh
        np.testing.assert_array_equal(np.asarray(m1.vertices), np.asarray(m2.vertices))
        np.testing.assert_array_equal(np.asarray(m1.triangles), np.asarray(m2.triangles))
        assert len(m1.vertices) != len(m3.vertices) or not np.array_equal(np.asarray(m1.vertices), np.asarray(m3.vertices))


def test_kind_none_cycles_through_all_kinds_by_seed():
    n = len(P.PAIR_KINDS)
    assert [P.resolve_kind(seed, None) for seed in range(n)] == list(P.PAIR_KINDS)
    assert P.resolve_kind(n, None) == P.PAIR_KINDS[0]


# --------------------------------------------------------------------------- pair contract and exact GT


@pytest.mark.parametrize("kind", P.PAIR_KINDS)
def test_each_kind_gives_big_enough_overlapping_clouds(kind):
    pair = P.make_pair(3, kind, resolution=FAST)
    assert pair.domain == P.DOMAINS[kind]
    assert pair.source.dtype == np.float64 and pair.target.dtype == np.float64
    assert pair.source.shape[1] == 3 and pair.target.shape[1] == 3
    assert min(len(pair.source), len(pair.target)) > P.MIN_POINTS_OF_KIND.get(kind, P.MIN_POINTS)
    assert max(len(pair.source), len(pair.target)) <= P.MAX_POINTS
    assert 0.10 <= pair.overlap <= 0.95
    R = pair.T_target_source[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(pair.T_target_source[3], [0, 0, 0, 1])
    # the stored overlap is the documented measure
    radius = pair.meta["overlap_radius"]
    assert P.overlap_fraction(pair.source, pair.target, pair.T_target_source, radius) == pair.overlap
    assert pair.meta["kind"] == kind and pair.meta["seed"] == 3


@pytest.mark.parametrize("kind", P.PAIR_KINDS)
def test_noise_free_pairs_land_exactly_on_the_scene_surface(kind):
    pair = P.make_pair(21, kind, noise=False, resolution=FAST)
    info = P.pair_scene(pair)
    scene = info.raycasting_scene()
    T_world_target = np.asarray(pair.meta["T_world_target"])
    np.testing.assert_allclose(
        pair.T_target_source, invert_transform(T_world_target) @ np.asarray(pair.meta["T_world_source"]), atol=1e-12)
    source_world = transform_points(T_world_target @ pair.T_target_source, pair.source)
    target_world = transform_points(T_world_target, pair.target)
    for points in (source_world, target_world):
        assert _surface_distances(scene, info.mesh, points).max() < 1e-9
    # the check has teeth: a GT 5 cm off leaves most points off the surface
    shifted = transform_points(make_transform(np.eye(3), [0.05, 0.03, 0.04]), source_world)
    assert np.median(_plane_distances(scene, shifted)) > 1e-3 * min(1.0, info.size)


def test_rig_near_field_scan_sees_the_car_body_and_the_top_scan_reaches_far():
    pair = P.make_pair(4, "rig", resolution=FAST)
    body = pair.meta["vehicle_body"]
    sensors = {pair.meta["source_sensor"]: pair.source, pair.meta["target_sensor"]: pair.target}
    assert "QT-64" in sensors and len(sensors) == 2
    near = sensors["QT-64"]
    other = next(points for name, points in sensors.items() if name != "QT-64")
    near_range, other_range = np.linalg.norm(near, axis=1), np.linalg.norm(other, axis=1)
    assert np.median(near_range) < 4.0 < np.median(other_range)  # a near-field sensor beside a long-range one
    # a dense shell of returns from the car body within its size of the sensor
    assert np.mean(near_range < max(body["size"])) > 0.2
    # the top LiDAR drops its own roof, as real drivers do (P.RIG_TOP_MIN_RANGE)
    assert other_range.min() >= P.RIG_TOP_MIN_RANGE - 0.1  # measured from the sensor, give or take range noise
    assert body["clearance"] > 0 and len(body["size"]) == 3


def test_handheld_scans_are_tilted_and_cad_samples_are_small_and_partial():
    from bufferx.bootstrap import analyse_shape, estimate_up, tilt_deg
    from bufferx.sampling import voxel_downsample

    tilts = []
    for seed in range(3):
        pair = P.make_pair(seed, "handheld", resolution=FAST)
        for points in (pair.source, pair.target):
            down = voxel_downsample(points, 0.2)
            tilts.append(tilt_deg(estimate_up(down, analyse_shape(down, 1.0, np.random.default_rng(0)).v3)))
    assert max(tilts) > 5.0  # held tilted (5-20 deg about a random horizontal axis)
    for seed in range(3):
        pair = P.make_pair(seed, "cad")
        assert 400 <= min(len(pair.source), len(pair.target)) and max(len(pair.source), len(pair.target)) <= 5000
        assert pair.overlap < 0.95  # each cut by its own plane
        R = np.asarray(pair.meta["source_rotation"])[:3, :3]  # any rotation (half of the pairs), not yaw only
        assert np.allclose(R, np.eye(3)) or not np.allclose(R[:, 2], [0, 0, 1])


def test_source_rotation_is_gravity_preserving_for_lidar_kinds():
    for seed in range(4):
        M = np.asarray(P.make_pair(seed, "indoor_lidar", resolution=FAST).meta["source_rotation"])
        np.testing.assert_allclose(M[:3, 2], [0, 0, 1], atol=1e-12)  # yaw only: z stays z


# --------------------------------------------------------------------------- sensor models


@pytest.mark.parametrize("beams", [16, 32, 64])
def test_spinning_lidar_beam_count_shows_in_distinct_elevations(beams):
    lidar = S.SpinningLidar(beams=beams, fov_up_deg=15.0, fov_down_deg=-15.0, columns=180, min_range=0.1)
    points = lidar.scan(_box_scene(), np.eye(4), np.random.default_rng(0))  # inside a 20 m box: every ray hits
    elevation = np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1]))
    distinct = np.unique(np.round(elevation, 9))
    assert len(distinct) == beams
    np.testing.assert_allclose(distinct, lidar.elevations(), atol=1e-9)


def test_depth_camera_noise_grows_with_depth_squared():
    camera = S.DepthCamera(width=160, height=120, noise_k=0.0025, dropout=0.0, hole_rate=0.0)
    rng = np.random.default_rng(1)
    for depth in (1.0, 3.0):
        wall = _box_scene(size=(10.0, 10.0, 1.0), center=(0.0, 0.0, depth + 0.5))  # front face at z = depth
        T_world_camera = make_transform(np.eye(3), np.zeros(3))  # optical z along world z
        z = camera.scan(wall, T_world_camera, rng)[:, 2]
        assert z.mean() == pytest.approx(depth, abs=3 * 0.0025 * depth**2 / np.sqrt(len(z)) + 1e-6)
        assert z.std() == pytest.approx(0.0025 * depth**2, rel=0.05)


def test_depth_camera_respects_range_and_frustum():
    camera = S.DepthCamera(width=64, height=48, noise=False)
    points = camera.scan(_box_scene(size=(4.0, 4.0, 4.0)), np.eye(4), np.random.default_rng(2))
    assert len(points) > 0.8 * 64 * 48 * (1 - camera.dropout - 2 * camera.hole_rate)
    assert np.all(points[:, 2] > 0)
    assert np.all(np.abs(points[:, 0] / points[:, 2]) <= np.tan(np.radians(29.0)) + 1e-9)
    far = camera.scan(_box_scene(size=(20.0, 20.0, 20.0)), np.eye(4), np.random.default_rng(2))
    assert len(far) == 0  # walls 10 m away are beyond the 4.5 m range


@pytest.mark.parametrize("pattern", ["rosette", "random"])
def test_solid_state_points_stay_inside_the_elliptical_fov(pattern):
    lidar = S.SolidStateLidar(fov_h_deg=70.4, fov_v_deg=38.0, points=5000, pattern=pattern, noise=False, dropout=0.0,
                              min_range=0.1)
    points = lidar.scan(_box_scene(), np.eye(4), np.random.default_rng(3))
    assert len(points) == 5000
    az = np.arctan2(points[:, 1], points[:, 0])
    el = np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1))
    assert np.all((az / np.radians(35.2)) ** 2 + (el / np.radians(19.0)) ** 2 <= 1 + 1e-9)
    assert np.all(points[:, 0] > 0)


def test_object_scanner_noise_level_and_triangulation_shadows():
    builder = MeshBuilder()
    builder.box((2.0, 2.0, 0.1), (0.0, 0.0, 1.05))  # back plate, front face at z = 1
    builder.box((0.1, 0.1, 0.1), (0.0, 0.0, 0.7))  # small block in front of it
    scene = S.MeshRaycastingScene(builder.build())
    T = np.eye(4)  # optical z along world z

    def scan(noise: bool, baseline: float) -> np.ndarray:
        scanner = S.ObjectScanner(noise=noise, dropout=0.0, grazing_cos=0.0, baseline=baseline)
        return scanner.scan(scene, T, np.random.default_rng(4))

    exact, noisy = scan(False, 0.0), scan(True, 0.0)
    assert len(exact) == len(noisy) > 1000
    residual = np.linalg.norm(noisy, axis=1) - np.linalg.norm(exact, axis=1)
    assert residual.std() == pytest.approx(0.0007, rel=0.1)
    shadowed = scan(False, 0.3)
    # the block casts its shadow (from the laser 0.3 m to the right) at x in [-0.24, -0.03] on the plate;
    # the camera sees the plate there for x < -0.077: those points are missing
    assert 0 < len(exact) - len(shadowed) < 0.2 * len(exact)
    on_plate = shadowed[np.abs(shadowed[:, 2] - 1.0) < 1e-9]
    assert not np.any((np.abs(on_plate[:, 0] + 0.16) < 0.04) & (np.abs(on_plate[:, 1]) < 0.05))
    assert np.any((np.abs(on_plate[:, 0] - 0.16) < 0.04) & (np.abs(on_plate[:, 1]) < 0.05))  # mirror side is lit


def test_free_space_check_rejects_points_inside_solids_and_near_walls():
    builder = MeshBuilder()
    builder.box((10.0, 10.0, 0.2), (0.0, 0.0, -0.1))
    builder.box((1.0, 1.0, 1.0), (2.0, 2.0, 0.5))
    scene = S.MeshRaycastingScene(builder.build())
    assert P.is_free(scene, np.array([0.0, 0.0, 1.0]), 0.3)
    assert not P.is_free(scene, np.array([2.0, 2.0, 0.5]), 0.3)  # inside the 1 m cube
    assert not P.is_free(scene, np.array([0.0, 0.0, 0.1]), 0.3)  # too close to the floor


def test_room_scene_sensors_stand_inside_the_walls():
    scene = make_scene("room", np.random.default_rng(7))
    assert isinstance(scene, Scene) and scene.kind == "room"
    lo, hi = np.asarray(scene.mesh.get_min_bound()), np.asarray(scene.mesh.get_max_bound())
    assert np.all(scene.stand_min > lo[:2]) and np.all(scene.stand_max < hi[:2])
    assert 2.4 <= scene.ceiling <= 3.2 and scene.floor_height(1.0) == 0.0


def test_unknown_kinds_raise_config_errors():
    with pytest.raises(ConfigError, match="pair kind 'lidar'"):
        P.make_pair(0, "lidar")
    with pytest.raises(ConfigError, match="scene kind 'forest'"):
        make_scene("forest", np.random.default_rng(0))
    with pytest.raises(ConfigError, match="SpinningLidar.beams"):
        S.SpinningLidar(beams=0)


# --------------------------------------------------------------------------- data set writer


def test_write_pairs_writes_the_shared_csv_format_and_resumes(tmp_path):
    kinds = ["object", "indoor_lidar", "solid_state"]
    csv_path = P.write_pairs(tmp_path, 3, seed=5, kinds=kinds, progress=False, resolution=0.2)
    assert csv_path == tmp_path / "pairs.csv"
    header = csv_path.read_text().splitlines()[0]
    if SHARED_CSV.exists():
        assert header == SHARED_CSV.read_text().splitlines()[0]
    assert header == ",".join(P.CSV_COLUMNS)
    rows = list(csv.DictReader(csv_path.open()))
    assert [r["case_id"] for r in rows] == [f"synth_s5_{i:05d}_{k}" for i, k in enumerate(kinds)]
    for index, (row, kind) in enumerate(zip(rows, kinds)):
        T = np.array([float(x) for x in row["T_target_source"].split(" ")])
        assert T.shape == (16,)
        T = T.reshape(4, 4)
        pair = P.make_pair(P.case_seed(5, index), kind, resolution=0.2, identifiable_only=True)
        np.testing.assert_allclose(T, pair.T_target_source, rtol=0, atol=1e-10)
        source = read_points(tmp_path / row["source"])
        target = read_points(tmp_path / row["target"])
        np.testing.assert_array_equal(source, pair.source)
        np.testing.assert_array_equal(target, pair.target)
        assert row["gt_kind"] == "synthetic_exact" and row["domain"] == P.DOMAINS[kind]
        if kind == "object":
            assert pair.meta["identifiability"]["identifiable"]
            diagonal = np.linalg.norm(pair.target.max(0) - pair.target.min(0))
            assert float(row["success_rte"]) == pytest.approx(0.05 * diagonal, rel=1e-5)
            assert float(row["success_rre_deg"]) == 15.0
        else:
            assert (float(row["success_rte"]), float(row["success_rre_deg"])) == (2.0, 5.0)
    # resume: complete cases are kept untouched, a missing one is rebuilt identically
    kept = tmp_path / rows[0]["source"]
    stamp = kept.stat().st_mtime_ns
    (tmp_path / rows[1]["target"]).unlink()
    before = csv_path.read_text()
    P.write_pairs(tmp_path, 3, seed=5, kinds=kinds, progress=False, resolution=0.2)
    assert kept.stat().st_mtime_ns == stamp
    assert (tmp_path / rows[1]["target"]).exists()
    assert csv_path.read_text() == before


# --------------------------------------------------------------------------- low overlap, identifiability, set seeds


@pytest.mark.parametrize("seed", [0, 1])  # seed 0: room fragments; 1: turntable views of an object
def test_low_overlap_pairs_share_10_to_30_percent_and_are_scored_by_their_scene(seed):
    pair = P.make_pair(seed, "low_overlap", resolution=FAST)
    low, high = P.LOW_OVERLAP_RANGE
    assert low <= pair.overlap <= high
    assert P.overlap_fraction(pair.source, pair.target, pair.T_target_source, pair.meta["overlap_radius"]) \
        == pair.overlap
    scene = pair.meta["scene_kind"]
    assert pair.domain == {"room": "synthetic_low_overlap_rgbd", "object": "synthetic_low_overlap_object"}[scene]
    rte, rre = P.success_thresholds(pair)
    if scene == "room":
        assert (rte, rre) == (0.3, 15.0)
    else:
        diagonal = np.linalg.norm(pair.target.max(0) - pair.target.min(0))
        assert (rte, rre) == (pytest.approx(0.05 * diagonal), 15.0)
    assert seed != 0 or scene == "room"
    assert seed != 1 or scene == "object"


def test_the_low_overlap_kind_leaves_the_other_kinds_seeds_as_they_were():
    """A set with the low-overlap kind gives every other kind's k-th case the seed index it had without it."""
    def by_kind(cases):
        out = {}
        for kind, seed_index in cases:
            out.setdefault(kind, []).append(seed_index)
        return out

    with_it, without = by_kind(P.set_cases(40)), by_kind(P.set_cases(40, P.PAIR_KINDS))
    assert [kind for kind, _ in P.set_cases(10)] == list(P.SET_KINDS)
    for kind, seeds in with_it.items():
        if kind != "low_overlap":
            assert seeds == without[kind][: len(seeds)]
    assert with_it["low_overlap"] == [0, 1, 2, 3]
    assert [s for _, s in P.set_cases(6, ["object", "object", "low_overlap"])] == [0, 1, 0, 2, 3, 1]
    with pytest.raises(ConfigError, match="'forest' is unknown"):
        P.set_cases(3, ["forest"])


def test_identifiable_only_redraws_an_unidentifiable_object_pair_from_the_next_scene():
    """make_pair(3, 'cad') at FAST is identifiable and kept as it is; seed 0's is not: it is redrawn from another
    scene, and the kept pair's verdict says identifiable."""
    plain = P.make_pair(3, "cad", resolution=FAST)
    kept = P.make_pair(3, "cad", resolution=FAST, identifiable_only=True)
    np.testing.assert_array_equal(plain.source, kept.source)
    np.testing.assert_array_equal(plain.T_target_source, kept.T_target_source)
    assert kept.meta["identifiability"]["identifiable"] and kept.meta["rejected"]["identifiability"] == 0
    unidentifiable = P.make_pair(0, "cad", resolution=FAST)
    assert not P.pair_identifiability(unidentifiable).identifiable
    redrawn = P.make_pair(0, "cad", resolution=FAST, identifiable_only=True)
    assert redrawn.meta["rejected"]["identifiability"] >= 1
    assert redrawn.meta["scene_seed"] != unidentifiable.meta["scene_seed"]
    assert redrawn.meta["identifiability"]["identifiable"] and P.pair_identifiability(redrawn).identifiable
    assert P.pair_identifiability(P.make_pair(3, "rgbd", resolution=FAST)) is None  # rooms: no oracle
