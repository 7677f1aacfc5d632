"""bufferx align: multi-scan alignment (tools/align), its outputs, resume, bags, and the simulated scan sets."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bufferx.feature_cache import cloud_fingerprint
from bufferx.geometry import invert_transform, make_transform, random_rotation, transform_errors
from bufferx.tools.align import Edge, GraphSettings, align
from bufferx.tools.align.graph import solve_graph
from bufferx.tools.align.outputs import read_edges_csv, read_map_ply, read_poses_csv

pytest.importorskip("open3d")  # the simulator

ROT_TOL_DEG = 3.0


@pytest.fixture(scope="module")
def scan_set():
    from bufferx.synth.scan_sets import make_scan_set

    return make_scan_set(0, "object", 4, resolution=0.5)


def _diag(scan_set) -> float:
    return float(np.linalg.norm(np.ptp(scan_set.scans[0], axis=0)))


def _check_poses(result, scan_set, rot_tol=ROT_TOL_DEG, share=0.05):
    gt = scan_set.relative_poses(result.reference)
    assert not result.unaligned
    for i, T in result.poses.items():
        rte, rre = transform_errors(T, gt[i])
        assert rre < rot_tol and rte < share * _diag(scan_set), (i, rte, rre)


class Oracle:
    """A pipeline stand-in: the exact relative pose (plus a little noise), found by the scans' fingerprints."""

    feature_cache = None

    def __init__(self, scan_set, noise_deg=0.2, seed=0, confidence=0.95, skip=()):
        self.poses = scan_set.relative_poses(0)
        self.index = {cloud_fingerprint(s): k for k, s in enumerate(scan_set.scans)}
        self.rng = np.random.default_rng(seed)
        self.noise, self.confidence, self.skip = noise_deg, confidence, set(skip)
        self.calls = 0

    def register(self, source, target, seed=0):
        self.calls += 1
        i, j = self.index[cloud_fingerprint(np.asarray(source))], self.index[cloud_fingerprint(np.asarray(target))]
        T = invert_transform(self.poses[j]) @ self.poses[i]
        axis = self.rng.normal(size=3)
        from scipy.spatial.transform import Rotation

        wobble = Rotation.from_rotvec(np.radians(self.noise) * axis / np.linalg.norm(axis)).as_matrix()
        T = make_transform(wobble, self.rng.normal(0, 1e-4, 3)) @ T
        conf = 0.02 if (i in self.skip or j in self.skip) else self.confidence
        return SimpleNamespace(T_target_source=T, confidence=conf, success=conf > 0.5, num_inliers=100,
                               failure_reason=None if conf > 0.5 else "low overlap")


# --------------------------------------------------------------------------- graph and candidates
def test_candidates_rule_is_linear_for_sequences():
    from bufferx.tools.align.candidates import first_pass_pairs, loop_pairs

    assert len(first_pass_pairs(12)) == 66
    seq = first_pass_pairs(40, neighbours=2)
    assert len(seq) == 39 + 38 and all(0 < s - t <= 2 for s, t in seq)
    centres = {i: np.array([np.cos(i / 40 * 2 * np.pi), np.sin(i / 40 * 2 * np.pi), 0.0]) * 10 for i in range(40)}
    loops = loop_pairs(40, centres, set(seq), neighbours=2, loop_radius=3.5)
    assert (39, 0) in loops or (38, 0) in loops  # the loop closes
    assert len(loops) <= 40


def test_false_confident_edge_moves_no_pose(scan_set):
    oracle = Oracle(scan_set)
    wrong = make_transform(random_rotation(np.random.default_rng(3)), np.array([0.05, -0.02, 0.03]))
    result = align(scan_set.scans, pipeline=oracle, extra_edges=[(3, 0, wrong, 0.99)], write_map=False)
    _check_poses(result, scan_set)
    given = [e for e in result.edges if e.origin == "given"]
    assert len(given) == 1 and not given[0].used and "cycle" in given[0].reason
    assert sum(e.used for e in result.edges) == 6


@pytest.mark.parametrize("backend", ["scipy", "gtsam"])
def test_graph_backends_robust(scan_set, backend):
    if backend == "gtsam":
        pytest.importorskip("gtsam")
    gt = scan_set.relative_poses(0)
    rng = np.random.default_rng(1)
    edges = []
    for i in range(4):
        for j in range(i):
            edges.append(Edge(i, j, invert_transform(gt[j]) @ gt[i], 0.9))
    # two scans with one confident wrong edge only in one direction of a triangle: no triangle can tell
    edges.append(Edge(3, 1, make_transform(random_rotation(rng), rng.normal(size=3) * 0.05), 0.8))
    settings = GraphSettings(backend=backend).resolved(_diag(scan_set))
    solution = solve_graph(4, edges, 0, settings)
    assert solution.backend == backend
    for i, T in solution.poses.items():
        rte, rre = transform_errors(T, gt[i])
        assert rre < 0.5 and rte < 1e-3


def test_scan_without_edges_is_reported_not_guessed(scan_set):
    result = align(scan_set.scans, pipeline=Oracle(scan_set, skip={2}), write_map=False)
    assert result.unaligned == [2] and result.pose(2) is None
    assert sorted(result.poses) == [0, 1, 3]
    assert all(not e.used and "low confidence" in e.reason for e in result.edges if 2 in (e.source, e.target))


def test_one_unit_for_the_set_and_the_voxel_found_in_metres(scan_set):
    """--units cm on the scans in cm: the voxel and radii of the scans in metres, pinned in metres in every pair."""
    from bufferx.config import get_preset
    from bufferx.tools.align.scans import ScanStore, scan_refs
    from bufferx.tools.align.settings import pair_config, set_settings

    from bufferx.inputs import prepare_pair

    cfg = get_preset("default")
    metres = set_settings(ScanStore(scan_refs(scan_set.scans)), cfg, 0)
    for units, factor in (("cm", 100.0), ("mm", 1000.0)):
        unit_cfg = cfg.replace(input={"units": units})
        scaled = set_settings(ScanStore(scan_refs([factor * s for s in scan_set.scans])), unit_cfg, 0)
        assert scaled["units"] == units and scaled["scale"] == 1.0 / factor and scaled["mode"] == metres["mode"]
        assert np.isclose(scaled["voxel_size"], factor * metres["voxel_size"], rtol=1e-9)
        assert np.allclose(scaled["radii"], [factor * r for r in metres["radii"]], rtol=1e-9)
        pinned, pinned_m = pair_config(unit_cfg, scaled), pair_config(cfg, metres)
        # metre scans under the default input.units "auto" (None before it): pinned to "m" (a metre pair as before)
        assert pinned.input.units == units and pinned_m.input.units == "m"
        assert np.isclose(pinned.bootstrap.voxel_size, pinned_m.bootstrap.voxel_size, rtol=1e-9)
        assert np.allclose(pinned.bootstrap.radii, pinned_m.bootstrap.radii, rtol=1e-9)
    # "auto": decided once for the set, by the rule a pair of these scans follows, and pinned in every pair
    auto_cfg = cfg.replace(input={"units": "auto"})
    in_mm = [1000.0 * s for s in scan_set.scans]
    auto = set_settings(ScanStore(scan_refs(in_mm)), auto_cfg, 0)
    pair_units = prepare_pair(in_mm[0], in_mm[1], auto_cfg.input, np.random.default_rng(0)).units
    assert auto["units"] == pair_units and pair_config(auto_cfg, auto).input.units == pair_units
    assert metres["units"] == "m" and metres["scale"] == 1.0 and pair_config(cfg, metres).bootstrap.voxel_size == \
        metres["voxel_size"]


def test_align_command_resolves_the_config_once_with_units(tmp_path, monkeypatch, capsys):
    import bufferx.tools.align
    from bufferx.tools.cli import main

    seen = {}

    def fake_align(scans, **kwargs):
        seen.update(kwargs)
        return SimpleNamespace(names=list(scans), to_dict=lambda: {"poses": {}, "aligned": 0})

    monkeypatch.setattr(bufferx.tools.align, "align", fake_align)
    assert main(["align", "a.ply", "b.ply", "--out", str(tmp_path), "--preset", "lite", "--units", "cm",
                 "--refine", "icp", "--device", "cpu", "--workers", "2", "--ray", "local", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"aligned": 0}
    assert "preset" not in seen and seen["config"].input.units == "cm"
    assert seen["config"].early_exit == __import__("bufferx").get_preset("lite").early_exit
    assert (seen["refine"], seen["device"], seen["workers"], seen["ray"]) == ("icp", "cpu", 2, "local")
    for bad in (["--units", "km"], ["--preset", "nope"], ["--refine", "gicp"], ["--workers", "-1"]):
        assert main(["align", "a.ply", "b.ply", "--out", str(tmp_path), *bad]) == 2
        assert bad[0] in capsys.readouterr().err


# --------------------------------------------------------------------------- outputs, resume, bags
def test_outputs_exist_parse_and_resume_redoes_nothing(scan_set, tmp_path):
    out = tmp_path / "run"
    oracle = Oracle(scan_set)
    result = align(scan_set.scans, out=out, pipeline=oracle, kitti=tmp_path / "k.txt", tum=tmp_path / "t.txt")
    assert oracle.calls == 6
    _check_poses(result, scan_set)
    poses = read_poses_csv(out / "poses.csv")
    assert list(poses) == result.names and np.allclose(poses[result.names[1]], result.poses[1])
    rows = read_edges_csv(out / "edges.csv")
    assert len(rows) == 6 and {r["used"] for r in rows} == {"1"}
    assert all(len(r["T_target_source"].split()) == 16 for r in rows)
    points, scan = read_map_ply(out / "map.ply")
    assert len(points) > 1000 and set(scan.tolist()) == {0, 1, 2, 3}
    page = (out / "align.html").read_text()
    assert page.count('type="checkbox"') == 0 and "scan_003" in page  # toggles are built by the page script
    assert "freeArea()" in page and page.count('type="application/octet-stream"') == 4  # the viewer's page, N clouds
    summary = json.loads((out / "summary.json").read_text())
    assert summary["aligned"] == 4 and summary["registrations"]["ran"] == 6
    assert len((tmp_path / "k.txt").read_text().splitlines()) == 4
    assert len((tmp_path / "t.txt").read_text().split("\n")[0].split()) == 8

    again = Oracle(scan_set)
    result2 = align(scan_set.scans, out=out, pipeline=again)
    assert again.calls == 0 and result2.registrations == {"pairs": 6, "ran": 0, "resumed": 6, "workers": 0}
    for i in range(4):
        assert np.allclose(result2.poses[i], result.poses[i], atol=1e-9)


def _write_bag(path: Path, scans, version: str) -> None:
    rosbags = pytest.importorskip("rosbags")
    del rosbags
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)

    def message(k, points, typestore=store):
        types = typestore.types
        PointCloud2, PointField = types["sensor_msgs/msg/PointCloud2"], types["sensor_msgs/msg/PointField"]
        Header, Time = types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"]
        fields = [PointField(name=a, offset=8 * n, datatype=8, count=1) for n, a in enumerate("xyz")]
        fields.append(PointField(name="intensity", offset=24, datatype=7, count=1))
        stamp = Time(sec=100 + k, nanosec=0)
        header = Header(seq=k, stamp=stamp, frame_id="lidar") if typestore is not store else \
            Header(stamp=stamp, frame_id="lidar")
        data = np.zeros(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "<f4")])
        data["x"], data["y"], data["z"] = points.T
        return PointCloud2(header=header, height=1,
                           width=len(points), fields=fields, is_bigendian=False, point_step=28,
                           row_step=28 * len(points), data=np.frombuffer(data.tobytes(), np.uint8), is_dense=True)

    if version == "ros1":
        from rosbags.rosbag1 import Writer

        store1 = get_typestore(Stores.ROS1_NOETIC)
        with Writer(path) as writer:
            conn = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store1)
            for k, points in enumerate(scans):
                msg = message(k, points, store1)
                writer.write(conn, (100 + k) * 10**9, store1.serialize_ros1(msg, conn.msgtype))
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if version == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=9, storage_plugin=plugin) as writer:
            conn = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
            writer.add_connection("/other", "std_msgs/msg/String", typestore=store)
            for k, points in enumerate(scans):
                writer.write(conn, (100 + k) * 10**9, store.serialize_cdr(message(k, points), conn.msgtype))


@pytest.mark.parametrize("version", ["ros1", "sqlite3", "mcap"])
def test_bag_aligns_like_files(scan_set, tmp_path, version):
    from bufferx.io import write_points

    files = []
    for k, points in enumerate(scan_set.scans):
        files.append(str(write_points(tmp_path / f"scan_{k}.npy", points)))
    bag = tmp_path / ("scans.bag" if version == "ros1" else "scans_bag")
    _write_bag(bag, scan_set.scans, version)
    from_files = align(files, pipeline=Oracle(scan_set, seed=5), write_map=False)
    from_bag = align([str(bag)], topic="/points", pipeline=Oracle(scan_set, seed=5), out=tmp_path / "bag_out",
                     tum=tmp_path / "bag.tum")
    assert from_bag.names[1] == f"{bag}:/points@1"
    for i in range(4):
        assert np.allclose(from_bag.poses[i], from_files.poses[i], atol=1e-12)
    assert (tmp_path / "bag.tum").read_text().startswith("100.000000000 ")
    every = align([str(bag)], topic="/points", every=2, pipeline=Oracle(scan_set), write_map=False)
    assert every.names == [f"{bag}:/points@0", f"{bag}:/points@2"]


def test_bag_errors_are_one_line(tmp_path, scan_set):
    from bufferx.errors import InputFileError

    bag = tmp_path / "s.bag"
    _write_bag(bag, scan_set.scans[:2], "ros1")
    with pytest.raises(InputFileError, match="no topic '/nope'.*/points"):
        align([str(bag)], topic="/nope", pipeline=Oracle(scan_set))
    with pytest.raises(InputFileError, match="needs --topic"):
        align([str(bag)], pipeline=Oracle(scan_set))


# --------------------------------------------------------------------------- the real pipeline
def _small_config(tmp_path):
    from bufferx.config import get_preset

    # every scale on every pair, so the count of extractions is exact (400 keypoints: confidences too low to use).
    # Mini-SpinNet + CostNet, the network this set's poses were checked with: the lite preset's compact network
    # flips scan 1 of this near-symmetric simulated object by 179 deg (recorded in BENCHMARKS.md, "Compact
    # descriptor network"); what this test checks is align's bookkeeping and graph, not the network. Triple
    # hypotheses off, as when the poses were checked: with them the 2 -> 1 edge is right but finds a rival pose
    # with 76 % of its support on this near-symmetric object, so it is no longer flagged (0.86 against 0.87).
    cfg = get_preset("lite").replace(early_exit={"enabled": False},
                                     network={"architecture": "spinnet", "yaw_method": "costnet"},
                                     consensus={"triple_hypotheses": "off"})
    path = tmp_path / "cfg.json"
    path.write_text(cfg.to_json())
    return cfg, path


@pytest.mark.slow
def test_real_scan_set_aligns_with_one_extraction_per_scan_and_scale(tmp_path):
    """The CLI on 3 simulated scans: every pose within thresholds, each scan's features computed once per scale."""
    from bufferx.io import write_points
    from bufferx.synth.scan_sets import make_scan_set
    from bufferx.tools.cli import main

    scan_set = make_scan_set(0, "object", 3, resolution=0.5, step_deg=30)

    _, config_path = _small_config(tmp_path)
    files = [str(write_points(tmp_path / f"scan_{k}.ply", s, dtype=np.float64)) for k, s in enumerate(scan_set.scans)]
    import contextlib
    import io as stringio

    stdout = stringio.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["align", *files, "--out", str(tmp_path / "out"), "--config", str(config_path), "--json",
                     "--no-progress"])
    assert code == 0
    summary = json.loads(stdout.getvalue())
    poses = read_poses_csv(tmp_path / "out" / "poses.csv")
    gt = scan_set.relative_poses(0)
    for k, name in enumerate(files):
        rte, rre = transform_errors(poses[name], gt[k])
        assert rre < 5.0 and rte < 0.05 * _diag(scan_set), (name, rte, rre)
    scales = 3
    assert summary["feature_cache"]["misses"] == len(files) * scales, summary["feature_cache"]


# --------------------------------------------------------------------------- workers and Ray
# Pairs registered in other processes must give the poses of one worker process: the same seed and the
# same pinned settings; only the thread count differs (torch reductions), so within 1e-3 deg and 1e-5 of
# the diagonal.
PARALLEL_ROT_TOL_DEG = 1e-3
PARALLEL_SHARE_TOL = 1e-5


@pytest.fixture(scope="module")
def small_real_run(tmp_path_factory):
    """3 simulated scans registered by the real lite pipeline in one worker process: (scan_set, cfg, result)."""
    from bufferx.synth.scan_sets import make_scan_set

    cfg, _ = _small_config(tmp_path_factory.mktemp("cfg"))
    scan_set = make_scan_set(0, "object", 3, resolution=0.5, step_deg=30)
    result = align(scan_set.scans, config=cfg, workers=1, write_map=False)
    return scan_set, cfg, result


def _same_poses(a, b, scan_set):
    assert sorted(a.poses) == sorted(b.poses) == [0, 1, 2]
    for i in a.poses:
        rte, rre = transform_errors(a.poses[i], b.poses[i])
        assert rre < PARALLEL_ROT_TOL_DEG and rte < PARALLEL_SHARE_TOL * _diag(scan_set), (i, rte, rre)


@pytest.mark.slow
def test_two_worker_processes_give_the_poses_of_one(small_real_run, tmp_path):
    scan_set, cfg, one = small_real_run
    two = align(scan_set.scans, config=cfg, workers=2, out=tmp_path / "w2", write_map=False, write_html=False)
    _same_poses(one, two, scan_set)
    assert one.registrations["pairs"] == two.registrations["ran"] == 3
    assert two.feature_cache["processes"] == 2  # 3 pairs in chunks of 1 over two processes
    assert len(read_edges_csv(tmp_path / "w2" / "edges.csv")) == 3


@pytest.mark.slow
def test_ray_local_cluster_gives_the_poses_of_one_worker(small_real_run):
    pytest.importorskip("ray")
    scan_set, cfg, one = small_real_run
    on_ray = align(scan_set.scans, config=cfg, ray="local", workers=2, write_map=False)
    _same_poses(one, on_ray, scan_set)
    assert on_ray.registrations["ran"] == 3 and on_ray.feature_cache["processes"] >= 1


def _disputed_scan_3(scan_set, wrong_confidence, right_confidence):
    """Scans 0-2 consistent; scan 3 hangs on a wrong 3 -> 0 and a right 3 -> 2 edge (one triangle, 2 -> 0 cleared)."""
    gt = scan_set.relative_poses(0)
    edges = [Edge(i, j, invert_transform(gt[j]) @ gt[i], 0.9) for i in range(3) for j in range(i)]
    wrong = make_transform(random_rotation(np.random.default_rng(4)), np.array([0.05, 0.0, 0.0])) @ gt[3]
    edges += [Edge(3, 0, wrong, wrong_confidence), Edge(3, 2, invert_transform(gt[2]) @ gt[3], right_confidence)]
    return gt, solve_graph(4, edges, 0, GraphSettings().resolved(_diag(scan_set)))


def test_a_triangle_that_cannot_tell_which_edge_is_wrong_attaches_nothing(scan_set):
    """Confidences 0.95 (wrong) and 0.8 (right) do not decide: scan 3 is unaligned, not guessed."""
    _, solution = _disputed_scan_3(scan_set, 0.95, 0.8)
    assert solution.unaligned == [3]
    assert all("none of them is used" in e.reason for e in solution.edges if e.source == 3)
    assert sum(e.used for e in solution.edges) == 3


def test_the_map_breaks_a_tie_between_edges_that_attach_one_scan(scan_set):
    """The same undecided triangle, with the scans at hand (verify.MapTieBreaker): the right 3 -> 2 fits the
    other scans, the wrong 3 -> 0 does not, so 3 -> 2 is kept (GICP-polished) and scan 3 is aligned."""
    from bufferx.tools.align.verify import MapTieBreaker

    gt = scan_set.relative_poses(0)
    edges = [Edge(i, j, invert_transform(gt[j]) @ gt[i], 0.9) for i in range(3) for j in range(i)]
    wrong = make_transform(random_rotation(np.random.default_rng(4)), np.array([0.05, 0.0, 0.0])) @ gt[3]
    edges += [Edge(3, 0, wrong, 0.95), Edge(3, 2, invert_transform(gt[2]) @ gt[3], 0.8)]
    settings = GraphSettings().resolved(_diag(scan_set))
    from scipy.spatial import cKDTree

    spacing = float(np.median(cKDTree(scan_set.scans[0]).query(scan_set.scans[0], k=2)[0][:, 1]))
    breaker = MapTieBreaker(4, lambda i: scan_set.scans[i], settings, spacing)
    solution = solve_graph(4, edges, 0, settings, breaker)
    assert not solution.unaligned and solution.triangles["ties_broken_by_map"] == 1
    assert [e.used for e in solution.edges[-2:]] == [False, True]
    assert "tie broken by the map" in solution.edges[-1].reason
    rte, rre = transform_errors(solution.poses[3], gt[3])
    assert rre < 0.5 and rte < 0.01 * _diag(scan_set)
    off_settings = replace(settings, tie_map_ratio=0.0)
    off = solve_graph(4, edges, 0, off_settings, MapTieBreaker(4, lambda i: scan_set.scans[i], off_settings, spacing))
    assert off.unaligned == [3]


def test_equally_blamed_edges_the_clearly_less_confident_one_goes_alone(scan_set):
    """The wrong edge 35 times likelier the wrong one (confidence 0.35 against 0.95): it alone goes."""
    gt, solution = _disputed_scan_3(scan_set, 0.35, 0.95)
    assert not solution.unaligned
    assert [e.used for e in solution.edges[-2:]] == [False, True]
    rte, rre = transform_errors(solution.poses[3], gt[3])
    assert rre < 0.5 and rte < 1e-3


@pytest.mark.parametrize("version", ["ros1", "mcap"])
def test_a_bag_message_is_a_cloud_for_every_command(scan_set, tmp_path, version, capsys):
    from bufferx.io import read_points, write_points
    from bufferx.tools.cli import main

    bag = tmp_path / ("scans.bag" if version == "ros1" else "scans_bag")
    _write_bag(bag, scan_set.scans, version)
    name = f"{bag}:/points@2"
    np.testing.assert_array_equal(read_points(name), scan_set.scans[2])
    reports = []
    for cloud in (name, str(write_points(tmp_path / "scan_2.npy", scan_set.scans[2]))):
        assert main(["inspect", cloud, "--json"]) == 0
        reports.append(json.loads(capsys.readouterr().out))
    assert reports[0]["voxel_size"] == reports[1]["voxel_size"] and reports[0]["mode"] == reports[1]["mode"]
    assert main(["inspect", f"{bag}:/points@99"]) == 2
    assert "has no message 99" in capsys.readouterr().err
