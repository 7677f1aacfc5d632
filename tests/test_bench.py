"""bufferx.bench: loaders on fixtures in the published layouts, metrics, the timed loop, resume,
crash / timeout recording, outputs, the command."""
from __future__ import annotations

import csv
import json
import math
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bufferx.bench import Pair, get_dataset, get_method, load_cloud, register_dataset, run_benchmark
from bufferx.datasets import CloudFile, distance_range_pairs, fcgf_pairs, read_log
from bufferx.bench.methods import FALLBACK_VOXEL_SHARE, PEER_VOXEL_BY_DOMAIN, MethodOutput, resolve_peer_voxel
from bufferx.bench.metrics import is_success, registration_errors, rmse_error, rmse_recall
from bufferx.bench.runner import CSV_COLUMNS, read_results_csv
from bufferx.errors import ConfigError, InputFileError
from scenes import ListDataset, box_scene  # noqa: E402
from bufferx.geometry import invert_transform, make_transform, random_rotation, rotation_z, transform_points
from bufferx.io import write_points

SHARED_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #


def synthetic_pair(case_id: str = "box0", seed: int = 0) -> Pair:
    rng = np.random.default_rng(seed)
    source = box_scene(rng)
    T = make_transform(random_rotation(rng), [0.5, -0.3, 0.2])
    return Pair(case_id, "synthetic", source, transform_points(T, source), T, (0.3, 15.0), {})




def tiny_cloud(seed: int = 0, n: int = 40) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 3))


def log_entry(header: tuple[int, int, int], M: np.ndarray) -> str:
    """One Redwood trajectory entry as the 3DMatch files write it (tab-separated)."""
    rows = "".join(" " + "\t".join(f"{v:.12e}" for v in row) + "\n" for row in M)
    return "\t".join(str(v) for v in header) + "\n" + rows


def read_csv_rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames), list(reader)


def quiet_console():
    from rich.console import Console
    import io

    return Console(file=io.StringIO())


def write_plugin(tmp_path: Path, monkeypatch, name: str) -> str:
    """A module registering test methods; importable in spawned workers through sys.path."""
    (tmp_path / f"{name}.py").write_text(textwrap.dedent('''
        import os, time
        import numpy as np
        from bufferx.bench.methods import Method, MethodOutput, register_method

        @register_method("boom")
        class Boom(Method):
            def run(self, source, target, *, voxel_size, seed):
                raise ValueError("kaput")

        @register_method("dies")
        class Dies(Method):
            def run(self, source, target, *, voxel_size, seed):
                os._exit(3)

        @register_method("sleepy")
        class Sleepy(Method):
            def run(self, source, target, *, voxel_size, seed):
                time.sleep(120)

        @register_method("quits")
        class Quits(Method):
            def run(self, source, target, *, voxel_size, seed):
                raise SystemExit(4)

        @register_method("identity")
        class Identity(Method):
            def run(self, source, target, *, voxel_size, seed):
                return MethodOutput(np.eye(4), 7, {"note": np.float32(1.5)})
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    return name


# --------------------------------------------------------------------------- #
# pairs CSV
# --------------------------------------------------------------------------- #
PAIRS_HEADER = "case_id,domain,source,target,T_target_source,gt_kind,success_rte,success_rre_deg,note\n"


def test_pairs_csv_fixture(tmp_path):
    clouds = tmp_path / "clouds"
    clouds.mkdir()
    write_points(clouds / "a.ply", tiny_cloud(0))
    write_points(tmp_path / "b.ply", tiny_cloud(1))
    T = make_transform(rotation_z(0.3), [1.0, 2.0, 3.0])
    numbers = " ".join(f"{v:.12g}" for v in T.reshape(-1))
    (tmp_path / "pairs.csv").write_text(
        PAIRS_HEADER
        + f'one,outdoor_lidar,clouds/a.ply,{tmp_path / "b.ply"},{numbers},dataset_gt,2.0,5,"a, quoted note"\n'
        + "two,indoor_rgbd_3dmatch,clouds/a.ply,clouds/missing.ply,,none,,,\n")
    data = get_dataset("pairs", root=tmp_path / "pairs.csv")
    assert len(data) == 2
    first, second = data[0], data[1]
    assert first.case_id == "one" and first.domain == "outdoor_lidar"
    assert first.source == clouds / "a.ply" and first.target == tmp_path / "b.ply"
    np.testing.assert_allclose(first.T_target_source_gt, T, atol=1e-11)
    assert first.thresholds == (2.0, 5.0)
    assert first.meta == {"gt_kind": "dataset_gt", "note": "a, quoted note", "line": 2}
    np.testing.assert_allclose(load_cloud(first.source), tiny_cloud(0), atol=1e-6)
    # no GT; thresholds from the domain; a missing cloud is not read while listing
    assert second.T_target_source_gt is None and second.thresholds == (0.3, 15.0)


@pytest.mark.parametrize("row, problem", [
    ("x,lidar,a.ply,b.ply,1 2 3,k,2,5,\n", "holds 3 numbers"),
    ("x,lidar,a.ply,b.ply," + " ".join(["2"] * 16) + ",k,2,5,\n", "not a rigid transform"),
    ("x,weird,a.ply,b.ply,,k,,,\n", "names no known protocol"),
])
def test_pairs_csv_errors_name_the_row(tmp_path, row, problem):
    (tmp_path / "p.csv").write_text(PAIRS_HEADER + row)
    with pytest.raises(InputFileError, match=problem) as info:
        get_dataset("pairs", root=tmp_path / "p.csv")
    assert "line 2" in str(info.value) and "p.csv" in str(info.value)


def test_pairs_csv_missing_columns(tmp_path):
    (tmp_path / "p.csv").write_text("case_id,source\nx,a.ply\n")
    with pytest.raises(InputFileError, match="missing columns"):
        get_dataset("pairs", root=tmp_path / "p.csv")


def test_pairs_csv_on_shared_data():
    csv_path = SHARED_DATA / "pairs.csv"
    if not csv_path.is_file():
        pytest.skip("../shared/data is absent")
    data = get_dataset("pairs", root=csv_path)
    with csv_path.open(newline="") as handle:
        assert len(data) == sum(1 for _ in csv.DictReader(handle)) >= 17
    first = data[0]
    assert first.case_id == "obj_stanford_bun000_to_bun045" and first.domain == "object_scan"
    assert first.thresholds == (0.0127, 15.0)
    assert first.T_target_source_gt[0, 0] == pytest.approx(0.826350588)
    assert all(Path(p.source).is_file() and Path(p.target).is_file() for p in data)
    assert {p.domain for p in data} == {"object_scan", "indoor_rgbd_3dmatch", "outdoor_lidar", "hetero_lidar",
                                        "indoor_lidar", "object_cad"}


# --------------------------------------------------------------------------- #
# 3DMatch / 3DLoMatch
# --------------------------------------------------------------------------- #
def write_3dmatch_scene(root: Path, scene: str, entries, gt_folder: str, fragments_folder: str = "{scene}",
                        info: bool = True) -> None:
    frag = root / fragments_folder.format(scene=scene)
    frag.mkdir(parents=True, exist_ok=True)
    n = 1 + max(max(i, j) for (i, j), _ in entries)
    for k in range(n):
        write_points(frag / f"cloud_bin_{k}.ply", tiny_cloud(k))
    gt = root / gt_folder.format(scene=scene)
    gt.mkdir(parents=True, exist_ok=True)
    (gt / "gt.log").write_text("".join(log_entry((i, j, n), T) for (i, j), T in entries))
    if info:
        (gt / "gt.info").write_text("".join(log_entry((i, j, n), np.diag([1.0 + i, 1, 1, 1, 1, 1 + j]))
                                            for (i, j), _ in entries))


def test_3dmatch_official_layout(tmp_path):
    T01 = make_transform(rotation_z(0.2), [0.1, 0.2, 0.3])
    T03 = make_transform(rotation_z(-0.4), [1.0, 0.0, 0.5])
    write_3dmatch_scene(tmp_path, "7-scenes-redkitchen", [((0, 1), T01), ((0, 3), T03)], "{scene}-evaluation")
    data = get_dataset("3dmatch", root=tmp_path)
    assert [p.case_id for p in data] == ["7-scenes-redkitchen/1_0", "7-scenes-redkitchen/3_0"]
    pair = data[1]
    # fragment j maps into fragment i's frame: source = j, target = i
    assert pair.source == tmp_path / "7-scenes-redkitchen" / "cloud_bin_3.ply"
    assert pair.target == tmp_path / "7-scenes-redkitchen" / "cloud_bin_0.ply"
    np.testing.assert_allclose(pair.T_target_source_gt, T03, atol=1e-11)
    assert pair.thresholds == (0.3, 15.0) and pair.domain == "3dmatch"
    assert (pair.meta["i"], pair.meta["j"], pair.meta["num_fragments"]) == (0, 3, 4)
    np.testing.assert_array_equal(pair.meta["info"], np.diag([1.0, 1, 1, 1, 1, 4]))


def test_3dmatch_buffer_layout_and_3dlomatch(tmp_path):
    T = make_transform(rotation_z(0.5), [0.0, 0.1, 0.0])
    write_3dmatch_scene(tmp_path, "sun3d-hotel_uc-scan3", [((2, 5), T)], "gt_result/{scene}", "fragments/{scene}",
                        info=False)
    write_3dmatch_scene(tmp_path, "sun3d-hotel_uc-scan3", [((1, 4), T)], "3DLoMatch/{scene}", "fragments/{scene}")
    match = get_dataset("3dmatch", root=tmp_path)
    assert [p.case_id for p in match] == ["sun3d-hotel_uc-scan3/5_2"] and match[0].meta["info"] is None
    assert match[0].source == tmp_path / "fragments" / "sun3d-hotel_uc-scan3" / "cloud_bin_5.ply"
    lo = get_dataset("3dlomatch", root=tmp_path)
    assert [p.case_id for p in lo] == ["sun3d-hotel_uc-scan3/4_1"] and lo[0].domain == "3dlomatch"
    with pytest.raises(InputFileError, match=r"no fragments cloud_bin_\*.ply for scene 'nope'"):
        get_dataset("3dmatch", root=tmp_path, scenes="nope,")


def test_read_log_rejects_a_cut_file(tmp_path):
    (tmp_path / "gt.log").write_text(log_entry((0, 1, 2), np.eye(4))[:-30])
    with pytest.raises(InputFileError, match="gt.log"):
        read_log(tmp_path / "gt.log", 4)


# --------------------------------------------------------------------------- #
# metrics
# --------------------------------------------------------------------------- #
def test_rmse_error_hand_made_cases():
    T_gt = make_transform(rotation_z(0.7), [1.0, -2.0, 0.5])
    info = np.diag([4.0, 1, 1, 1, 1, 9.0])
    # translation error 0.1 along x (in the gt frame): e = [0.1, 0, 0, 0, 0, 0] -> p = 4 * 0.01 / 4
    assert rmse_error(T_gt @ make_transform(np.eye(3), [0.1, 0, 0]), T_gt, info) == pytest.approx(0.01)
    # rotation by theta about z: q = (cos t/2, 0, 0, sin t/2) -> p = 9 sin^2(t/2) / 4
    theta = 0.2
    assert rmse_error(T_gt @ make_transform(rotation_z(theta), [0, 0, 0]), T_gt, info) == pytest.approx(
        9 * math.sin(theta / 2) ** 2 / 4)
    # cross term: info[0, 5] couples x translation with the quaternion's z part
    coupled = info.copy()
    coupled[0, 5] = coupled[5, 0] = 0.5
    D = make_transform(rotation_z(theta), [0.1, 0, 0])
    s = math.sin(theta / 2)
    assert rmse_error(T_gt @ D, T_gt, coupled) == pytest.approx((4 * 0.01 + 2 * 0.5 * 0.1 * s + 9 * s * s) / 4)
    # w >= 0 convention: a rotation of -0.2 rad gives the vector part -sin(0.1), so the cross term flips sign
    D_neg = make_transform(rotation_z(2 * math.pi - theta), [0.1, 0, 0])
    assert rmse_error(T_gt @ D_neg, T_gt, coupled) == pytest.approx((4 * 0.01 - 2 * 0.5 * 0.1 * s + 9 * s * s) / 4)


def test_rmse_recall_per_scene_mean():
    records = [
        {"scene": "a", "i": 0, "j": 2, "rmse_p": 0.01},      # hit
        {"scene": "a", "i": 0, "j": 3, "rmse_p": 0.05},      # miss (> 0.04)
        {"scene": "a", "i": 1, "j": 2, "rmse_p": 9.0},       # consecutive: left out
        {"scene": "a", "i": 0, "j": 4, "rmse_p": 0.04},      # hit (<= 0.2 ** 2)
        {"scene": "a", "i": 3, "j": 5, "rmse_p": None},      # crashed: miss
        {"scene": "b", "i": 0, "j": 5, "rmse_p": 0.0},       # hit
    ]
    recall = rmse_recall(records)
    assert recall["per_scene"] == {"a": 0.5, "b": 1.0}
    assert recall["recall"] == pytest.approx(0.75) and recall["pairs"] == 5
    assert rmse_recall([{"scene": "a", "i": 0, "j": 1, "rmse_p": 0.0}]) is None


def test_registration_errors_and_success():
    T_gt = make_transform(rotation_z(0.3), [1.0, 0, 0])
    T_est = make_transform(rotation_z(0.3 + math.radians(10)), [1.0, 0.25, 0])
    rte, rre = registration_errors(T_est, T_gt)
    assert rte == pytest.approx(0.25) and rre == pytest.approx(10.0)
    assert is_success(rte, rre, (0.3, 15.0)) and not is_success(rte, rre, (0.25, 15.0))
    assert not is_success(rte, rre, (0.3, 9.99)) and not is_success(0.1, 2.0, (0.3, 2.0))  # strict


# --------------------------------------------------------------------------- #
# KITTI
# --------------------------------------------------------------------------- #
def write_kitti(root: Path, seq: int, poses: np.ndarray, Tr: np.ndarray) -> None:
    seq_dir = root / "sequences" / f"{seq:02d}"
    (seq_dir / "velodyne").mkdir(parents=True)
    for k in range(len(poses)):
        np.hstack([tiny_cloud(k, 8), np.ones((8, 1))]).astype("<f4").tofile(seq_dir / "velodyne" / f"{k:06d}.bin")
    (root / "poses").mkdir(exist_ok=True)
    np.savetxt(root / "poses" / f"{seq:02d}.txt", poses[:, :3, :4].reshape(-1, 12), fmt="%.12e")
    projection = " ".join(["0.000000000000e+00"] * 12)
    (seq_dir / "calib.txt").write_text("".join(f"P{k}: {projection}\n" for k in range(4))
                                       + "Tr: " + " ".join(f"{v:.12e}" for v in Tr[:3].reshape(-1)) + "\n")


def test_fcgf_pair_rule():
    positions = np.zeros((8, 3))
    positions[:, 0] = 4.0 * np.arange(8)
    # from 0: first frame > 10 m is 3 (12 m) -> pair (0, 2); from 3: (3, 5); from 6: nothing within reach
    assert fcgf_pairs(positions, range(8), 10.0) == [(0, 2), (3, 5)]
    assert fcgf_pairs(positions, range(8), 10.0, window=3) == []  # 12 m is outside a 3-frame window
    assert fcgf_pairs(positions, [0, 1, 2, 4], 10.0) == [(0, 2)]  # frame 3 has no scan: the walk stops


def test_distance_range_pairs():
    positions = np.zeros((8, 3))
    positions[:, 0] = 4.0 * np.arange(8)
    assert distance_range_pairs(positions, range(8), 10.0, math.inf) == [(0, 3), (4, 7)]
    assert distance_range_pairs(positions, range(8), 7.0, 9.0) == [(0, 2), (3, 5)]
    assert distance_range_pairs(positions, range(8), 10.0, math.inf, window=2) == []


def test_kitti_layout_pairs_and_velodyne_frame_gt(tmp_path):
    rng = np.random.default_rng(4)
    Tr = make_transform(random_rotation(rng), [0.1, -0.2, 0.3])  # cam0_T_velo
    poses = np.stack([make_transform(rotation_z(0.05 * k), [4.0 * k, 0.0, 0.0]) for k in range(8)])
    write_kitti(tmp_path, 9, poses, Tr)
    data = get_dataset("kitti", root=tmp_path, sequences="9")
    assert [p.case_id for p in data] == ["09/000000_000002", "09/000003_000005"]
    pair = data[1]
    assert pair.thresholds == (2.0, 5.0) and pair.meta["distance"] == pytest.approx(8.0)
    assert isinstance(pair.source, CloudFile) and pair.source.path.name == "000003.bin"
    # a world point seen from both scans' Velodyne frames
    X = np.array([[3.0, 4.0, 5.0], [-1.0, 2.0, 0.5]])
    p_source = transform_points(invert_transform(poses[3] @ Tr), X)
    p_target = transform_points(invert_transform(poses[5] @ Tr), X)
    np.testing.assert_allclose(transform_points(pair.T_target_source_gt, p_source), p_target, atol=1e-9)
    np.testing.assert_allclose(load_cloud(pair.source), tiny_cloud(3, 8), atol=1e-6)


def test_kitti_drops_the_pair_fcgf_removes(tmp_path):
    x = np.concatenate([11.0 * np.arange(16), 165 + 0.2 * np.arange(1, 44), [200.0, 200.1]])
    poses = np.stack([make_transform(np.eye(3), [v, 0, 0]) for v in x])
    assert fcgf_pairs(poses[:, :3, 3], range(len(poses)), 10.0) == [(15, 58)]
    write_kitti(tmp_path, 8, poses, np.eye(4))
    assert len(get_dataset("kitti", root=tmp_path, sequences=[8])) == 0


def test_kitti_missing_calibration(tmp_path):
    write_kitti(tmp_path, 10, np.stack([np.eye(4)] * 3), np.eye(4))
    (tmp_path / "sequences" / "10" / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(InputFileError, match="no 'Tr:' line"):
        get_dataset("kitti", root=tmp_path, sequences=[10])


# --------------------------------------------------------------------------- #
# ETH, ModelNet40, LiDAR sequences
# --------------------------------------------------------------------------- #
def test_eth_layout(tmp_path):
    scene = tmp_path / "gazebo_summer"
    scene.mkdir()
    for k in range(3):
        write_points(scene / f"Hokuyo_{k}.ply", tiny_cloud(k))
    T = make_transform(rotation_z(0.1), [0.5, 0, 0])
    (scene / "gt.log").write_text(log_entry((0, 2, 3), T) + log_entry((1, 2, 3), np.eye(4)))
    data = get_dataset("eth", root=tmp_path)
    assert [p.case_id for p in data] == ["gazebo_summer/2_0", "gazebo_summer/2_1"]
    assert data[0].source == scene / "Hokuyo_2.ply" and data[0].target == scene / "Hokuyo_0.ply"
    assert data[0].thresholds == (0.3, 2.0) and data[0].domain == "eth"
    np.testing.assert_allclose(data[0].T_target_source_gt, T, atol=1e-11)


def test_modelnet_processed_pairs_layout(tmp_path):
    Ts = [make_transform(rotation_z(0.1 * k), [0, 0, 0.1 * k]) for k in range(2)]
    for k in range(2):
        folder = tmp_path / f"pair_{k:03d}"
        folder.mkdir()
        write_points(folder / "source.ply", tiny_cloud(k))
        write_points(folder / "target.ply", transform_points(Ts[k], tiny_cloud(k)))
    (tmp_path / "gt.log").write_text("".join(log_entry((k, k, 2), Ts[k]) for k in range(2)))
    data = get_dataset("modelnet40", root=tmp_path)
    assert [p.case_id for p in data] == ["pair_000", "pair_001"]
    assert data[1].source == tmp_path / "pair_001" / "source.ply" and data[1].thresholds == (0.1, 15.0)
    np.testing.assert_allclose(data[1].T_target_source_gt, Ts[1], atol=1e-11)


def test_modelnet_objects_layout_moves_a_copy(tmp_path):
    for category, name in (("airplane", "airplane_0627"), ("bed", "bed_0516"), ("car", "car_0001")):
        (tmp_path / category).mkdir()
        write_points(tmp_path / category / f"{name}.ply", tiny_cloud(len(name)))
    data = get_dataset("modelnet40", root=tmp_path, seed=3, categories="airplane,bed")
    assert [p.case_id for p in data] == ["airplane/airplane_0627", "bed/bed_0516"]
    pair = data[0]
    source, target = load_cloud(pair.source), load_cloud(pair.target)
    np.testing.assert_allclose(target, transform_points(pair.T_target_source_gt, source), atol=1e-9)
    pose = invert_transform(pair.T_target_source_gt)
    assert np.all(np.abs(pose[:3, 3]) <= 0.5)
    again = get_dataset("modelnet40", root=tmp_path, seed=3, categories=["airplane", "bed"])
    np.testing.assert_array_equal(again[0].T_target_source_gt, pair.T_target_source_gt)


def write_sequence(folder: Path, scan_dir: str, suffix: str, xs, columns: int = 3, pose_name="poses_kitti.txt"):
    (folder / scan_dir).mkdir(parents=True)
    for k, _ in enumerate(xs):
        points = tiny_cloud(k, 8)
        if suffix == ".bin":
            np.hstack([points, np.ones((8, columns - 3))]).astype("<f4").tofile(folder / scan_dir / f"{k:06d}.bin")
        else:
            write_points(folder / scan_dir / f"{k:06d}{suffix}", points)
    poses = np.stack([make_transform(rotation_z(0.1 * k), [x, 0, 0]) for k, x in enumerate(xs)])
    np.savetxt(folder / pose_name, poses[:, :3, :4].reshape(-1, 12), fmt="%.12e")
    return poses


def test_lidar_sequence_layouts(tmp_path):
    xs = [0, 4, 8, 12, 16, 20, 24, 28]
    poses = write_sequence(tmp_path / "tiers_indoor06" / "os0_128", "scans", ".pcd", xs)
    write_sequence(tmp_path / "wod" / "sequences" / "2601205676330128831", "scans", ".bin", xs, columns=3,
                   pose_name="poses.txt")
    write_sequence(tmp_path / "kaist" / "Aeva", "velodyne", ".bin", xs, columns=4, pose_name="poses.txt")
    data = get_dataset("lidar", root=tmp_path, min_distance=10.0)
    ids = [p.case_id for p in data]
    assert ids == ["kaist/Aeva/000000_000003", "kaist/Aeva/000004_000007",
                   "tiers_indoor06/os0_128/000000_000003", "tiers_indoor06/os0_128/000004_000007",
                   "wod/sequences/2601205676330128831/000000_000003",
                   "wod/sequences/2601205676330128831/000004_000007"]
    by_id = {p.case_id: p for p in data}
    tiers = by_id["tiers_indoor06/os0_128/000004_000007"]
    np.testing.assert_allclose(tiers.T_target_source_gt, invert_transform(poses[7]) @ poses[4], atol=1e-9)
    assert tiers.thresholds == (2.0, 5.0) and tiers.meta["distance"] == pytest.approx(12.0)
    # processed WOD bins are float32 x, y, z; KAIST velodyne bins x, y, z, intensity
    np.testing.assert_allclose(load_cloud(by_id["wod/sequences/2601205676330128831/000004_000007"].source),
                               tiny_cloud(4, 8), atol=1e-6)
    np.testing.assert_allclose(load_cloud(by_id["kaist/Aeva/000000_000003"].target), tiny_cloud(3, 8), atol=1e-6)
    # aliases carry BUFFER-X's selection: TIERS, the FCGF rule with 2 m
    write_sequence(tmp_path / "tiers" / "tiers_indoor08" / "vel16", "scans", ".pcd", [0, 1, 2, 3, 4, 5, 6, 7])
    tiers_only = get_dataset("tiers", root=tmp_path / "tiers")
    assert [p.case_id for p in tiers_only] == ["tiers_indoor08/vel16/000000_000002",
                                               "tiers_indoor08/vel16/000003_000005"]
    assert {p.domain for p in tiers_only} == {"tiers"}


def test_lidar_sequence_needs_one_pose_per_scan(tmp_path):
    write_sequence(tmp_path, "scans", ".pcd", [0, 4, 8])
    np.savetxt(tmp_path / "poses_kitti.txt", np.eye(4)[:3].reshape(1, 12))
    with pytest.raises(InputFileError, match="1 poses for scans up to number 2"):
        get_dataset("lidar", root=tmp_path)


def test_registries():
    with pytest.raises(ConfigError, match="unknown dataset 'nope'"):
        get_dataset("nope", root=".")
    with pytest.raises(ConfigError, match="unknown method 'nope'"):
        get_method("nope")

    @register_dataset("test-mini")
    class Mini(ListDataset):
        def __init__(self, root):
            super().__init__([synthetic_pair()])

    assert len(get_dataset("test-mini", root="x")) == 1


def test_peer_voxel_resolution():
    assert resolve_peer_voxel("3dmatch", np.zeros((3, 3))) == (0.05, "table")
    assert resolve_peer_voxel("kitti", np.zeros((3, 3))) == (0.3, "table")
    assert resolve_peer_voxel("kitti", np.zeros((3, 3)), override=0.2) == (0.2, "override")
    box = np.array([[0, 0, 0], [3.0, 4.0, 0]])  # diagonal 5
    assert resolve_peer_voxel("unknown-domain", box) == (FALLBACK_VOXEL_SHARE * 5.0, "extent")
    assert PEER_VOXEL_BY_DOMAIN["3dlomatch"] == 0.05
    with pytest.raises(ConfigError, match="positive"):
        resolve_peer_voxel("kitti", box, override=0.0)


# --------------------------------------------------------------------------- #
# the loop
# --------------------------------------------------------------------------- #
@pytest.mark.slow  # ~6 s: spawned workers
def test_peers_run_in_workers_and_resume(tmp_path):
    dataset = ListDataset([synthetic_pair("box0", 0)])
    out = tmp_path / "res"
    outcome = run_benchmark(dataset, ["fpfh-ransac", "fpfh-fgr", "kiss-matcher", "teaser"], out, workers=1,
                            peer_voxel=0.1, timeout=120, console=quiet_console())
    header, rows = read_csv_rows(out / "results.csv")
    assert tuple(header) == CSV_COLUMNS
    assert [(r["case_id"], r["method"]) for r in rows] == [("box0", "fpfh-ransac"), ("box0", "fpfh-fgr"),
                                                            ("box0", "kiss-matcher")]
    for r in rows:
        assert r["success"] == "1" and r["error"] == ""
        assert float(r["rte"]) < 0.3 and float(r["rre"]) < 15 and float(r["seconds"]) > 0 and int(r["num_inliers"]) > 0
    assert outcome.ran == 3 and "teaser" in outcome.skipped
    details = [json.loads(line) for line in (out / "details.jsonl").read_text().splitlines()]
    assert [d["voxel_size"] for d in details] == [0.1] * 3 and {d["voxel_from"] for d in details} == {"override"}
    config = json.loads((out / "config.json").read_text())
    assert config["peer_voxel"] == 0.1 and config["workers"] == 1 and config["timeout_enforced"] is True
    assert "teaserpp_python" in config["skipped_methods"]["teaser"]

    again = run_benchmark(dataset, ["fpfh-ransac", "fpfh-fgr", "kiss-matcher"], out, workers=1, peer_voxel=0.1,
                          console=quiet_console())
    assert again.ran == 0 and read_csv_rows(out / "results.csv")[1] == rows

    with pytest.raises(ConfigError, match="other seed"):
        run_benchmark(dataset, ["fpfh-ransac"], out, workers=1, peer_voxel=0.1, seed=1, console=quiet_console())


@pytest.mark.slow  # ~9 s: a worker crash, a death and a timeout
def test_crash_death_and_timeout_are_recorded(tmp_path, monkeypatch):
    plugin = write_plugin(tmp_path, monkeypatch, "bench_plugin_workers")
    no_gt = Pair("nogt", "synthetic", tiny_cloud(0), tiny_cloud(1), None, (0.3, 15.0), {})
    dataset = ListDataset([synthetic_pair("box0"), no_gt])
    out = tmp_path / "res"
    outcome = run_benchmark(dataset, ["boom", "dies", "identity", "sleepy"], out, workers=1, timeout=4,
                            plugins=[plugin], limit=1, console=quiet_console())
    rows = {r["method"]: r for r in read_results_csv(out / "results.csv")}
    assert rows["boom"]["error"] == "ValueError: kaput" and rows["boom"]["success"] == "0"
    assert rows["boom"]["seconds"] == "" and rows["boom"]["rte"] == ""
    assert rows["dies"]["error"].startswith("worker process died: BrokenProcessPool")
    assert rows["identity"]["error"] == "" and rows["identity"]["success"] == "0" and rows["identity"]["num_inliers"] == "7"
    assert rows["sleepy"]["error"] == "timeout: no result after 4 s" and rows["sleepy"]["success"] == "0"
    assert outcome.ran == 4 and len(outcome.rows) == 4
    summary = json.loads((out / "summary.json").read_text())
    assert {(g["method"], g["errors"], g["success_rate"]) for g in summary["groups"]} == {
        ("boom", 1, 0.0), ("dies", 1, 0.0), ("identity", 0, 0.0), ("sleepy", 1, 0.0)}
    # a pair without ground truth: success / rte / rre empty, in this process (workers=0)
    inline = run_benchmark(ListDataset([no_gt]), ["identity", "quits"], tmp_path / "inline", workers=0,
                           plugins=[plugin], console=quiet_console())
    assert inline.rows == [{"case_id": "nogt", "domain": "synthetic", "method": "identity", "success": "",
                            "success_sym": "", "rte": "", "rre": "", "seconds": inline.rows[0]["seconds"], "num_inliers": "7",
                            "error": ""},
                           {"case_id": "nogt", "domain": "synthetic", "method": "quits", "success": "", "success_sym": "",
                            "rte": "", "rre": "", "seconds": "", "num_inliers": "", "error": "SystemExit: 4"}]
    detail = json.loads((tmp_path / "inline" / "details.jsonl").read_text().splitlines()[0])
    assert detail["extra"] == {"note": 1.5} and detail["T_target_source"] == np.eye(4).tolist()


def test_interrupted_csv_is_resumed(tmp_path, monkeypatch):
    plugin = write_plugin(tmp_path, monkeypatch, "bench_plugin_resume")
    dataset = ListDataset([synthetic_pair(f"box{k}", k) for k in range(3)])
    out = tmp_path / "res"
    run_benchmark(dataset, ["identity"], out, workers=0, plugins=[plugin], console=quiet_console())
    lines = (out / "results.csv").read_text().splitlines()
    (out / "results.csv").write_text("\n".join(lines[:-1]) + "\nbox2,synth")  # last row cut mid-line
    again = run_benchmark(dataset, ["identity"], out, workers=0, plugins=[plugin], console=quiet_console())
    assert again.ran == 1
    assert [r["case_id"] for r in read_results_csv(out / "results.csv")] == ["box0", "box1", "box2"]
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ConfigError, match="not a results CSV"):
        read_results_csv(tmp_path / "other.csv")


def test_outputs_markdown_json_png(tmp_path, monkeypatch):
    plugin = write_plugin(tmp_path, monkeypatch, "bench_plugin_outputs")
    dataset = ListDataset([synthetic_pair("box0"), Pair("same", "other", tiny_cloud(0), tiny_cloud(0), np.eye(4),
                                                        (0.3, 15.0), {})])
    out = tmp_path / "res"
    outcome = run_benchmark(dataset, ["identity", "boom"], out, workers=0, plugins=[plugin], console=quiet_console())
    md = (out / "summary.md").read_text()
    assert "| domain | method | pairs | success % |" in md
    assert "| other | identity | 1 | 100.0 |" in md and "| synthetic | identity | 1 | 0.0 |" in md
    summary = json.loads((out / "summary.json").read_text())
    assert summary == outcome.summary
    overall = {m["method"]: m for m in summary["methods"]}
    assert overall["identity"]["success_rate"] == 0.5 and overall["identity"]["mean_rte"] == 0.0
    assert overall["boom"]["median_seconds"] is None and overall["boom"]["errors"] == 2
    for name in ("success_by_domain.png", "time_vs_success.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rmse_recall_end_to_end(tmp_path, monkeypatch):
    plugin = write_plugin(tmp_path, monkeypatch, "bench_plugin_recall")
    write_3dmatch_scene(tmp_path / "3dm", "scene", [((0, 2), np.eye(4)), ((0, 3), make_transform(np.eye(3), [1, 0, 0])),
                                                    ((0, 1), np.eye(4))], "{scene}")
    outcome = run_benchmark(get_dataset("3dmatch", root=tmp_path / "3dm"), ["identity"], tmp_path / "res",
                            workers=0, plugins=[plugin], console=quiet_console())
    group = outcome.summary["groups"][0]
    # (0, 2): identity is exact; (0, 3): 1 m off, p = 1 > 0.04; (0, 1) is consecutive and left out
    assert group["rmse_recall"] == 0.5 and group["rmse_recall_per_scene"] == {"scene": 0.5}
    assert "| 3dmatch | identity | 3 | 66.7 |" in (tmp_path / "res" / "summary.md").read_text()


def test_bufferx_methods_through_the_loop(tmp_path, monkeypatch):
    import bufferx.pipeline
    from bufferx.result import RegistrationResult

    seen = []

    class FakeBufferX:
        def __init__(self, config):
            self.config = config

        def load(self):
            return self

        def register(self, source, target, seed=0):
            seen.append((self.config.to_dict() == bufferx.get_preset("lite").to_dict(), seed, len(source)))
            return RegistrationResult(T_target_source=np.eye(4), success=False, num_inliers=3, inlier_ratio=0.1,
                                      num_correspondences=30, voxel_size=0.05, radii={}, mode="lrf",
                                      scales_used=(), solver="kiss", timings={"total": 0.5},
                                      warnings=("untrained",), failure_reason="too few inliers")

    monkeypatch.setattr(bufferx.pipeline, "BufferX", FakeBufferX)
    outcome = run_benchmark(ListDataset([synthetic_pair()]), ["bufferx", "bufferx-lite"], tmp_path / "res",
                            workers=0, seed=5, console=quiet_console())
    assert seen == [(False, 5, 2000), (True, 5, 2000)]
    assert [(r["method"], r["success"], r["num_inliers"], r["error"]) for r in outcome.rows] == [
        ("bufferx", "0", "3", ""), ("bufferx-lite", "0", "3", "")]
    detail = json.loads((tmp_path / "res" / "details.jsonl").read_text().splitlines()[0])
    assert detail["extra"]["claimed_success"] is False and detail["extra"]["failure_reason"] == "too few inliers"
    assert detail["voxel_size"] is None


def test_teaser_adapter_with_a_stand_in_module(tmp_path, monkeypatch):
    import types

    from bufferx.geometry import kabsch

    fake = types.ModuleType("teaserpp_python")

    class Solver:
        class Params:
            pass

        ROTATION_ESTIMATION_ALGORITHM = types.SimpleNamespace(GNC_TLS="gnc-tls")

        def __init__(self, params):
            assert params.noise_bound == 0.1 and params.rotation_estimation_algorithm == "gnc-tls"

        def solve(self, src, dst):
            assert src.shape[0] == 3 and src.shape == dst.shape
            T = kabsch(src.T, dst.T)
            self.solution = types.SimpleNamespace(rotation=T[:3, :3], translation=T[:3, 3])

        def getSolution(self):
            return self.solution

    fake.RobustRegistrationSolver = Solver
    monkeypatch.setitem(sys.modules, "teaserpp_python", fake)
    method = get_method("teaser")
    method.prepare()
    pair = synthetic_pair()
    output = method.run(pair.source, pair.target, voxel_size=0.1, seed=0)
    assert output.extra["matches"] > 100 and output.num_inliers is None
    assert isinstance(output, MethodOutput) and output.T_target_source.shape == (4, 4)


def test_benchmark_command_through_typer(tmp_path):
    import typer
    from typer.testing import CliRunner

    from bufferx.tools.commands.benchmark import benchmark_command, main

    source = box_scene(np.random.default_rng(0))
    T = make_transform(rotation_z(0.4), [0.2, 0.1, 0.0])
    write_points(tmp_path / "s.ply", source)
    write_points(tmp_path / "t.ply", transform_points(T, source))
    numbers = " ".join(f"{v:.12g}" for v in T.reshape(-1))
    (tmp_path / "pairs.csv").write_text(PAIRS_HEADER + f"p0,indoor_rgbd_3dmatch,s.ply,t.ply,{numbers},exact,0.3,15,\n")
    app = typer.Typer()
    app.command()(benchmark_command)
    out = tmp_path / "res"
    result = CliRunner().invoke(app, ["pairs", str(tmp_path / "pairs.csv"), "--methods", "fpfh-ransac",
                                      "--out", str(out), "--workers", "0", "--peer-voxel", "0.1", "--json"])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout.strip().splitlines()[-1])
    assert payload["ran"] == 1 and payload["groups"][0]["method"] == "fpfh-ransac"
    assert payload["groups"][0]["success_rate"] == 1.0
    assert read_results_csv(out / "results.csv")[0]["success"] == "1"
    assert main(["nope", "x", "--out", str(tmp_path / "bad")]) == 2
