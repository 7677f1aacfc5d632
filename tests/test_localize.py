"""``localize``: tiling of the map, choosing the tile, the pose in the map frame, the command."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bufferx.geometry import invert_transform, make_transform, rotation_z, transform_errors, transform_points
from bufferx.tools.localize import localize, plan_tiles, submap_diameter, tile_mask
from bufferx.result import RegistrationResult


# --------------------------------------------------------------------------- #
# a synthetic town: ground and buildings of random size, height and heading
# --------------------------------------------------------------------------- #
def _buildings(seed: int, count: int = 45, extent: float = 100.0) -> list[tuple]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(0, extent, 2), rng.uniform(2.0, 9.0, 2), rng.uniform(2.0, 14.0), rng.uniform(0, np.pi))
            for _ in range(count)]


def town_scan(buildings, rng: np.random.Generator, extent: float = 100.0, per_square_metre: float = 1.5) -> np.ndarray:
    """Points on the ground and on the walls and roofs of the buildings: (N, 3), z up, metres."""
    ground = np.column_stack([rng.uniform(0, extent, (int(extent * extent * 0.3), 2)), rng.normal(0, 0.02, int(extent * extent * 0.3))])
    parts = [ground]
    for centre, (sx, sy), height, heading in buildings:
        c, s = np.cos(heading), np.sin(heading)
        for axis, size, other in ((0, sx, sy), (1, sy, sx)):
            n = int(2 * size * height * per_square_metre)
            along = rng.uniform(-size / 2, size / 2, n)
            side = rng.choice([-other / 2, other / 2], n)
            local = np.column_stack([along, side]) if axis == 0 else np.column_stack([side, along])
            z = rng.uniform(0, height, n)
            parts.append(np.column_stack([centre[0] + c * local[:, 0] - s * local[:, 1],
                                          centre[1] + s * local[:, 0] + c * local[:, 1], z]))
        n = int(sx * sy * per_square_metre)
        roof = np.column_stack([rng.uniform(-sx / 2, sx / 2, n), rng.uniform(-sy / 2, sy / 2, n)])
        parts.append(np.column_stack([centre[0] + c * roof[:, 0] - s * roof[:, 1],
                                      centre[1] + s * roof[:, 0] + c * roof[:, 1], np.full(n, height)]))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def town():
    """(map (N, 3) in the map frame, submap (M, 3) in its own frame, T_map_submap (4, 4))."""
    buildings = _buildings(4)
    map_points = town_scan(buildings, np.random.default_rng(0))
    scan = town_scan(buildings, np.random.default_rng(1))  # another visit: other samples of the same surfaces
    where = np.array([68.0, 31.0])
    local = scan[np.linalg.norm(scan[:, :2] - where, axis=1) < 16.0]
    T_map_submap = make_transform(rotation_z(np.deg2rad(70.0)), np.array([where[0], where[1], 1.7]))
    return map_points, transform_points(invert_transform(T_map_submap), local), T_map_submap


class FpfhRansacRegistrar:
    """A real registration method with ``register(source, target, seed=)``: Open3D FPFH + RANSAC (the
    benchmark's peer) at a fixed voxel; much faster than the networks, so the localisation logic can be
    tested on many tiles."""

    def __init__(self, voxel: float):
        from bufferx.bench.methods import get_method

        self.voxel = voxel
        self.method = get_method("fpfh-ransac")
        self.calls = 0

    def register(self, source, target, seed=0):
        self.calls += 1
        out = self.method.run(np.asarray(source), np.asarray(target), voxel_size=self.voxel, seed=seed)
        inliers = int(out.num_inliers)
        return RegistrationResult(T_target_source=out.T_target_source, success=inliers >= 30, num_inliers=inliers,
                                  inlier_ratio=float(out.extra["fitness"]), num_correspondences=inliers,
                                  voxel_size=self.voxel, radii={}, mode="gravity", scales_used=(), solver="fpfh-ransac",
                                  timings={}, confidence=float(1 - np.exp(-inliers / 30)))


# --------------------------------------------------------------------------- #
# tiling
# --------------------------------------------------------------------------- #
def test_tiles_cover_every_square_of_the_overlap_size():
    rng = np.random.default_rng(0)
    map_points = np.column_stack([rng.uniform(0, 100, 5000), rng.uniform(0, 60, 5000), rng.uniform(0, 5, 5000)])
    tile, overlap = 30.0, 0.5
    centers = np.array(plan_tiles(map_points, tile, overlap))
    assert len(centers) == 6 * 3  # x: ceil((100 - 30) / 15) + 1; y: ceil((60 - 30) / 15) + 1
    for _ in range(200):
        corner = rng.uniform([0, 0], [100 - tile * overlap, 60 - tile * overlap])
        square = np.array([corner, corner + tile * overlap])
        inside = np.all((centers - tile / 2 <= square[0] + 1e-9) & (square[1] <= centers + tile / 2 + 1e-9), axis=1)
        assert inside.any(), corner
    assert len(plan_tiles(map_points[:, :3] * [0.1, 0.1, 1], tile, overlap)) == 1  # narrower than a tile
    mask = tile_mask(map_points, tuple(centers[0]), tile)
    assert np.all(np.abs(map_points[mask, :2] - centers[0]) <= tile / 2) and 0 < mask.sum() < len(map_points)


def test_submap_diameter_ignores_a_few_stray_points():
    rng = np.random.default_rng(0)
    disc = rng.uniform(-10, 10, (5000, 3))
    with_strays = np.concatenate([disc, [[500.0, 500.0, 0.0], [-400.0, 0.0, 0.0]]])
    assert submap_diameter(disc) == pytest.approx(np.hypot(20, 20), rel=0.02)
    assert submap_diameter(with_strays) == pytest.approx(submap_diameter(disc), rel=0.02)


class _ScriptedRegistrar:
    """Answers by the tile's point count: (inliers, confidence) per count; identity pose."""

    def __init__(self, answers: dict[int, tuple[int, float]]):
        self.answers = answers

    def register(self, source, target, seed=0):
        inliers, confidence = self.answers[len(target)]
        return RegistrationResult(T_target_source=np.eye(4), success=confidence > 0.5, num_inliers=inliers,
                                  inlier_ratio=0.5, num_correspondences=2 * inliers, voxel_size=0.1, radii={},
                                  mode="gravity", scales_used=(), solver="scripted", timings={}, confidence=confidence)


def test_localize_chooses_by_confidence_not_inliers():
    rng = np.random.default_rng(0)
    submap = np.column_stack([rng.uniform(0, 10, (500, 2)), rng.uniform(0, 2, 500)])
    dense = np.column_stack([rng.uniform(0, 10, (3000, 2)), rng.uniform(0, 2, 3000)])  # many inliers, unsure
    sparse = np.column_stack([rng.uniform(200, 210, (2000, 2)), rng.uniform(0, 2, 2000)])  # fewer, confident
    map_points = np.concatenate([dense, sparse])
    result = localize(submap, map_points, pipeline=_ScriptedRegistrar({3000: (400, 0.30), 2000: (120, 0.95)}),
                      tile_factor=2.0)
    assert result.confidence == 0.95 and result.num_inliers == 120
    assert result.runner_up_inliers == 400 and result.runner_up_confidence == 0.30
    assert np.all(np.abs(np.array(result.tile_center_xy) - 205.0) <= result.tile_size / 2)
    # equal confidence: more inliers wins
    tie = localize(submap, map_points, pipeline=_ScriptedRegistrar({3000: (400, 0.95), 2000: (120, 0.95)}),
                   tile_factor=2.0)
    assert tie.num_inliers == 400


# --------------------------------------------------------------------------- #
# localisation
# --------------------------------------------------------------------------- #
@pytest.fixture(scope="module")
def town_localization(town):
    """One localisation of the town submap (with a far, nearly empty corner added to the map), ICP on the winner."""
    pytest.importorskip("open3d")
    map_points, submap, T_map_submap = town
    # a few stray points far away make tiles that must be skipped, not registered
    strays = np.column_stack([np.random.default_rng(2).uniform(180, 200, (40, 2)), np.zeros(40)])
    map_with_strays = np.concatenate([map_points, strays])
    inputs_before = map_with_strays.copy(), submap.copy()
    registrar = FpfhRansacRegistrar(voxel=1.0)
    seen = []
    result = localize(submap, map_with_strays, pipeline=registrar, refine="icp",
                      progress=lambda done, total, label: seen.append((done, total)))
    return result, registrar, seen, map_with_strays, submap, inputs_before, T_map_submap


@pytest.mark.slow  # the town_localization fixture: ~7 s
def test_localize_picks_the_most_confident_tile_and_skips_empty_ones(town_localization):
    result, registrar, seen, map_points, submap, (map_before, submap_before), T_map_submap = town_localization
    ran = [t for t in result.tiles if t.skipped is None]
    skipped = [t for t in result.tiles if t.skipped]
    assert registrar.calls == len(ran) == seen[-1][0] == seen[-1][1]
    assert skipped and all("nearly empty" in t.skipped or "same points" in t.skipped for t in skipped)
    assert len(result.tiles) == len(plan_tiles(map_points, result.tile_size, 0.5)) > len(ran) > 4
    assert result.tile_size == pytest.approx(1.5 * submap_diameter(submap))
    winner = result.tiles[result.best_tile]
    assert result.confidence == winner.confidence == max(t.confidence for t in ran)
    assert result.num_inliers == winner.num_inliers
    assert np.all(np.abs(np.array(winner.center_xy) - T_map_submap[:2, 3]) <= result.tile_size / 2)
    assert result.runner_up_inliers < result.num_inliers and result.runner_up_confidence <= result.confidence
    payload = json.loads(json.dumps(result.to_dict()))
    assert payload["best_tile"] == result.best_tile and len(payload["tiles"]) == len(result.tiles)
    np.testing.assert_array_equal(map_points, map_before)
    np.testing.assert_array_equal(submap, submap_before)


@pytest.mark.slow  # the town_localization fixture: ~7 s
def test_localize_pose_is_in_the_map_frame_and_icp_sharpens_it(town_localization):
    result, *_, T_map_submap = town_localization
    global_pose = result.registration.T_target_source  # the winner's pose before ICP, map frame
    rte_global, rre_global = transform_errors(global_pose, T_map_submap)
    assert rte_global < 2.0 and rre_global < 15.0, (rte_global, rre_global)  # the right place
    assert result.refinement is not None and result.refinement.method == "icp" and "refine" in result.timings
    np.testing.assert_array_equal(result.refinement.T_target_source_global, global_pose)
    rte, rre = transform_errors(result.T_map_submap, T_map_submap)
    assert rte < 0.3 and rre < 1.0, (rte, rre, rte_global, rre_global)


def test_localize_command_with_the_shipped_networks(tmp_path, capsys):
    """The real entry point and the real pipeline (shipped weights, 150 keypoints, one scale) on a small map."""
    from bufferx.tools.cli import main

    map_points, submap, T_map_submap = _small_town()
    np.save(tmp_path / "map.npy", map_points)
    np.save(tmp_path / "submap.npy", submap)
    (tmp_path / "small.json").write_text(json.dumps({"keypoints": {"num_keypoints": 150}, "scales": ["middle"]}))
    pose = tmp_path / "T_map_submap.txt"
    code = main(["localize", str(tmp_path / "submap.npy"), str(tmp_path / "map.npy"), "--config",
                 str(tmp_path / "small.json"), "--tile-factor", "1.2", "--json", "-o", str(pose)])
    assert code == 0
    payload = json.loads(capsys.readouterr().out)
    ran = [t for t in payload["tiles"] if t["skipped"] is None and t["error"] is None]
    assert len(ran) >= 2 and payload["best_tile"] in [t["index"] for t in ran]
    assert payload["confidence"] == max(t["confidence"] for t in ran)
    rte, rre = transform_errors(np.array(payload["T_map_submap"]), T_map_submap)
    assert payload["success"] and rte < 0.5 and rre < 3.0, (rte, rre, payload["tiles"])
    from bufferx.io import read_transform

    np.testing.assert_allclose(read_transform(pose), np.array(payload["T_map_submap"]), atol=1e-9)
    assert main(["localize", str(tmp_path / "submap.npy"), str(tmp_path / "nope.npy")]) == 2
    assert "nope.npy" in capsys.readouterr().err


def _small_town():
    """A 40 x 20 m strip of a town and an 8 m submap cut from it (the map's own points, in a frame of its own)."""
    buildings = _buildings(5, count=10, extent=40.0)
    map_points = town_scan(buildings, np.random.default_rng(0), extent=40.0)
    map_points = map_points[(map_points[:, 0] >= 0) & (map_points[:, 0] <= 40) & (map_points[:, 1] >= 0)
                            & (map_points[:, 1] <= 20)]
    where = np.array([10.0, 10.0])
    local = map_points[np.linalg.norm(map_points[:, :2] - where, axis=1) < 8.0]
    T_map_submap = make_transform(rotation_z(np.deg2rad(30.0)), np.array([where[0], where[1], 1.7]))
    return map_points, transform_points(invert_transform(T_map_submap), local), T_map_submap
