"""Multi-scan alignment (``bufferx.align``) on real scan sets, against chained pairwise registration and
Open3D's multiway registration (pose graph + ``global_optimization``) fed by FPFH + RANSAC.

    python benchmarks/align_sets.py --set bunny --method bufferx      [--preset lite] [--out runs/align_sets]
    python benchmarks/align_sets.py --set bunny --method o3d-multiway
    python benchmarks/align_sets.py --set bunny --method false-edge   (after --method bufferx: its edges.csv)
    python benchmarks/align_sets.py --set kitti07 --method regraph    (after --method bufferx: its edges.csv
                                                                       through the current graph code)
    python benchmarks/align_sets.py --report                          (the tables of BENCHMARKS.md)

One set and one method per process (the machine is shared): each writes ``OUT/SET/METHOD.json``; bufferx
resumes from ``OUT/SET/align`` (a rerun redoes no finished pair), the Open3D peer from ``OUT/SET/o3d_pairs.json``.

Sets (../shared/data/clouds):

* ``bunny``: the 10 Stanford bunny scans, each moved by a random rigid motion (seeded: uniform rotation,
  translation up to 0.2 m). Ground truth: no bun.conf in ../shared, so the 6 ring scans (bun000 ... bun315)
  take theirs from the pairs.csv ring (bun000 -> bun045 -> ... -> bun315, themselves from bun.conf); chin,
  ear_back, top2 and top3 are aligned too but have no ground truth (their pose is compared between methods).
  Thresholds (objects): 15 deg and 5 % of the object's bounding-box diagonal.
* ``redkitchen``: the 3DMatch 7-scenes-redkitchen fragments with pairs.csv ground truth: cloud_bin_0, 1
  and 4 (rows 1 -> 0, 4 -> 0, 4 -> 1). Thresholds (RGB-D): 0.3 m, 15 deg.
* ``redkitchen6``: fragments 0, 1, 4 (as above), 6 (geotr_demo, 2.5 cm voxelised), 21 and 34 (predator, the
  OverlapPredator demo pair). ../shared has no ground truth for 6, 21, 34: it comes from the benchmark's
  3DMatch and 3DLoMatch gt.log of 7-scenes-redkitchen (put in runs/redkitchen6/gt/, see ``redkitchen6_set``),
  chained from fragment 0 (0-1, 0-4, 0-6 3DMatch; 0-34 3DLoMatch; 6-21 3DMatch). Thresholds (RGB-D).
* ``kitti07``: the 5 KITTI 07 frames of gtsam_points_kitti07 (frames 10, 25, 41, 56, 71). Reference poses:
  data/kitti_07_dump/graph.txt of the gtsam_points repository (koide3/gtsam_points, the poses its tests
  use; ``v_i tx ty tz qx qy qz qw``), checked here by the overlap they give. Thresholds (LiDAR): 2 m, 5 deg.

Pose error of a scan (both poses in the reference scan's frame): rotation error (deg) and the distance
between where the two poses put the scan's centre. "Chained pairwise": scan i registered to scan i - 1,
composed along the order (the same registrations, read from the alignment's edges). The Open3D peer
registers the same candidate pairs with FPFH + RANSAC at the oracle voxel (``PEER_VOXEL_BY_DOMAIN``),
builds the pose graph of Open3D's multiway tutorial (odometry edges i -> i + 1 certain, the others
uncertain, information from ``get_information_matrix_from_point_clouds``) and runs
``global_optimization`` (Levenberg-Marquardt, LineProcess option: edge_prune_threshold 0.25).
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CLOUDS = DATA / "clouds"
SETS = ("bunny", "redkitchen", "kitti07", "redkitchen6")
METHODS = ("bufferx", "o3d-multiway", "false-edge", "regraph")
# (rotation deg, translation in metres or, objects, as a share of the diagonal)
THRESHOLDS = {"bunny": (15.0, None, 0.05), "redkitchen": (15.0, 0.3, None), "kitti07": (5.0, 2.0, None),
              "redkitchen6": (15.0, 0.3, None)}
DOMAIN = {"bunny": "object_scan", "redkitchen": "indoor_rgbd_3dmatch", "kitti07": "kitti",
          "redkitchen6": "indoor_rgbd_3dmatch"}
# koide3/gtsam_points data/kitti_07_dump/graph.txt: v_i tx ty tz qx qy qz qw (T_world_frame)
KITTI07_GRAPH = """\
v0 1.24762 0.168291 0.0144288 0.000325552 -0.00262572 0.0660858 0.99781
v1 4.09276 1.80848 0.0655343 -0.0124515 -0.00518686 0.334845 0.942176
v2 5.65774 7.0865 0.0499107 -0.00773032 0.00280663 0.695894 0.718097
v3 4.85603 15.8836 -0.00717185 -0.0100508 0.00183565 0.738787 0.673862
v4 3.84648 27.7398 -0.110073 -0.0151641 0.00483516 0.73443 0.678498
"""


# --------------------------------------------------------------------------- the sets
def _pairs_gt() -> dict[tuple[str, str], np.ndarray]:
    out = {}
    with (DATA / "pairs.csv").open() as handle:
        for row in csv.DictReader(handle):
            if row["T_target_source"].strip():
                out[(row["source"], row["target"])] = np.array([float(v) for v in row["T_target_source"].split()]).reshape(4, 4)
    return out


def bunny_set(seed: int):
    from bufferx.geometry import make_transform, random_rotation
    from bufferx.io import read_points

    gt = _pairs_gt()
    ring = ["bun000", "bun045", "bun090", "bun180", "bun270", "bun315"]
    others = ["chin", "ear_back", "top2", "top3"]
    base = "clouds/stanford_bunny_scans/"
    poses = {"bun000": np.eye(4)}  # T_bun000_scan
    for a, b in zip(ring, ring[1:]):  # pairs.csv: a -> b, T_b_a; so T_0_b = T_0_a @ inv(T_b_a)
        poses[b] = poses[a] @ np.linalg.inv(gt[(base + a + ".ply", base + b + ".ply")])
    rng = np.random.default_rng(seed)
    scans, truth, names = [], [], []
    for name in ring + others:
        points = read_points(CLOUDS / "stanford_bunny_scans" / f"{name}.ply")
        M = make_transform(random_rotation(rng), rng.uniform(-0.2, 0.2, 3))  # moved: x' = M x
        scans.append(points @ M[:3, :3].T + M[:3, 3])
        truth.append(poses[name] @ np.linalg.inv(M) if name in poses else None)
        names.append(name)
    return names, scans, truth


def redkitchen_set(seed: int):
    from bufferx.io import read_points

    gt = _pairs_gt()
    files = ["clouds/teaser_fpfh/cloud_bin_0.ply", "clouds/smoothnet_demo/cloud_bin_1.ply", "clouds/teaser_fpfh/cloud_bin_4.ply"]
    truth = [np.eye(4), gt[(files[1], files[0])], gt[(files[2], files[0])]]
    return [Path(f).stem for f in files], [read_points(DATA / f) for f in files], truth


def kitti07_set(seed: int):
    from scipy.spatial.transform import Rotation

    from bufferx.geometry import make_transform
    from bufferx.io import read_points

    files = sorted((CLOUDS / "gtsam_points_kitti07").glob("*_points.ply"))
    truth = []
    for line in KITTI07_GRAPH.splitlines():
        v = [float(x) for x in line.split()[1:]]
        truth.append(make_transform(Rotation.from_quat(v[3:]).as_matrix(), v[:3]))
    return [f.stem for f in files], [read_points(f) for f in files], truth


REDKITCHEN6 = {0: "teaser_fpfh/cloud_bin_0.ply", 1: "smoothnet_demo/cloud_bin_1.ply", 4: "teaser_fpfh/cloud_bin_4.ply",
               6: "geotr_demo/src_cloud_bin_6.ply", 21: "predator/cloud_bin_21.ply", 34: "predator/cloud_bin_34.ply"}
# where --gt-log looks by default: the 3DMatch and 3DLoMatch gt.log of 7-scenes-redkitchen (not in ../shared)
GT_LOG_DIR = ROOT / "runs" / "redkitchen6" / "gt"


def read_gt_log(path: Path) -> dict[tuple[int, int], np.ndarray]:
    """3DMatch gt.log: "i j n" then 4 rows of T_i_j (maps fragment j into fragment i's frame; its 0 1 entry is
    pairs.csv's rgbd_3dm_redkitchen_1_to_0)."""
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    out = {}
    for k in range(0, len(lines) - 4, 5):
        i, j = int(lines[k][0]), int(lines[k][1])
        T = np.array([[float(v) for v in row] for row in lines[k + 1: k + 5]])
        U, _, Vt = np.linalg.svd(T[:3, :3])  # the files' rotations are orthonormal to ~1e-5 only: 0.3-2 deg of
        T[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt  # arccos noise in the RRE, so project
        out[(i, j)] = T
    return out


def redkitchen6_set(seed: int):
    """Fragments 0, 1, 4, 6, 21, 34 of 7-scenes-redkitchen; ground truth chained from 0 over the 3DMatch and
    3DLoMatch gt.log (GT_LOG_DIR/3DMatch_gt.log, 3DLoMatch_gt.log: the files of the benchmark, e.g. as copied in
    OverlapPredator's configs/benchmarks/*/7-scenes-redkitchen/)."""
    from bufferx.io import read_points

    logs = {}
    for name in ("3DMatch_gt.log", "3DLoMatch_gt.log"):
        if (GT_LOG_DIR / name).exists():
            logs.update(read_gt_log(GT_LOG_DIR / name))
    ids = list(REDKITCHEN6)
    poses = {0: np.eye(4)}  # T_0_fragment, breadth-first over the gt.log pairs among these fragments
    while True:
        grown = False
        for (i, j), T in logs.items():
            if i in ids and j in ids and (i in poses) != (j in poses):
                if i in poses:
                    poses[j] = poses[i] @ T
                else:
                    poses[i] = poses[j] @ np.linalg.inv(T)
                grown = True
        if not grown:
            break
    truth = [poses.get(i) for i in ids]
    return [f"cloud_bin_{i}" for i in ids], [read_points(CLOUDS / REDKITCHEN6[i]) for i in ids], truth


LOADERS = {"bunny": bunny_set, "redkitchen": redkitchen_set, "kitti07": kitti07_set, "redkitchen6": redkitchen6_set}


def gt_overlap(scans, truth, voxel: float) -> list[float]:
    """Median nearest-neighbour distance of scan i (under the ground truth) to scan 0: a check of the reference."""
    from scipy.spatial import cKDTree

    from bufferx.sampling import voxel_downsample

    ref = voxel_downsample(scans[0] @ truth[0][:3, :3].T + truth[0][:3, 3], voxel)
    tree = cKDTree(ref)
    out = []
    for points, T in zip(scans, truth):
        if T is None:
            out.append(None)
            continue
        d, _ = tree.query(voxel_downsample(points @ T[:3, :3].T + T[:3, 3], voxel))
        out.append(round(float(np.median(d)), 4))
    return out


# --------------------------------------------------------------------------- scoring
def pose_errors(T_est, T_gt, points):
    """(rotation deg, centre position error) of a pose."""
    from bufferx.geometry import rotation_error_deg

    c = points.mean(axis=0)
    shift = np.linalg.norm((T_est[:3, :3] @ c + T_est[:3, 3]) - (T_gt[:3, :3] @ c + T_gt[:3, 3]))
    return rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]), float(shift)


def diagonal_of(scans, truth) -> float:
    world = [points @ T[:3, :3].T + T[:3, 3] for points, T in zip(scans, truth) if T is not None]
    return float(np.linalg.norm(np.ptp(np.concatenate(world or scans), axis=0)))


def score(set_name, names, scans, truth, poses: dict[int, np.ndarray]) -> dict:
    """Per-scan errors of ``poses`` (reference scan 0's frame) against the ground truth."""
    rot_tol, metres, share = THRESHOLDS[set_name]
    diagonal = diagonal_of(scans, truth)
    tol = metres if metres is not None else share * diagonal
    rows = []
    for i, name in enumerate(names):
        row = {"scan": name, "aligned": i in poses}
        if truth[i] is not None and poses.get(i) is not None:
            rot, shift = pose_errors(poses[i], np.linalg.inv(truth[0]) @ truth[i], scans[i])
            row.update(rre_deg=round(rot, 3), centre_err=round(shift, 4), centre_err_share=round(shift / diagonal, 4),
                       ok=bool(rot <= rot_tol and shift <= tol))
        rows.append(row)
    _surface_check(rows, scans, truth, poses, 0.01 * diagonal)
    with_gt = [r for r in rows if truth[names.index(r["scan"])] is not None]
    return {"diagonal": round(diagonal, 4), "tolerance": {"rot_deg": rot_tol, "translation": round(tol, 4)},
            "with_gt": len(with_gt), "ok": sum(bool(r.get("ok")) for r in with_gt),
            "max_rre_deg": max((r["rre_deg"] for r in with_gt if "rre_deg" in r), default=None),
            "max_centre_err": max((r["centre_err"] for r in with_gt if "centre_err" in r), default=None),
            "per_scan": rows}


def _surface_check(rows, scans, truth, poses, close: float) -> None:
    """Scans without ground truth: how near their points land to the ground-truth scans' surface (median
    nearest-neighbour distance, and the share within ``close`` = 1 % of the diagonal)."""
    from scipy.spatial import cKDTree

    from bufferx.sampling import voxel_downsample

    known = [voxel_downsample(p @ T[:3, :3].T + T[:3, 3], close / 5) for p, T in
             ((scans[i], np.linalg.inv(truth[0]) @ truth[i]) for i in range(len(scans)) if truth[i] is not None)]
    tree = cKDTree(np.concatenate(known))
    for i, row in enumerate(rows):
        if truth[i] is None and poses.get(i) is not None:
            T = poses[i]
            d, _ = tree.query(voxel_downsample(scans[i], close / 5) @ T[:3, :3].T + T[:3, 3])
            row.update(surface_median_nn=round(float(np.median(d)), 5), surface_share_close=round(float(np.mean(d < close)), 3))


def chained(edges, n):
    """Poses from scan i -> i - 1 edges composed along the order (None after a missing or failed link)."""
    by_pair = {(e.source, e.target): e for e in edges if e.origin == "registered"}
    poses = {0: np.eye(4)}
    for i in range(1, n):
        e = by_pair.get((i, i - 1))
        if e is None or i - 1 not in poses or not np.isfinite(e.T_target_source).all():
            break
        poses[i] = poses[i - 1] @ e.T_target_source
    return poses


def _others_vs(poses_a: dict, poses_b: dict, names, scans, truth) -> list[dict]:
    """Scans without ground truth: how far two methods' poses are apart."""
    out = []
    for i, name in enumerate(names):
        if truth[i] is None and i in poses_a and i in poses_b:
            rot, shift = pose_errors(poses_a[i], poses_b[i], scans[i])
            out.append({"scan": name, "rre_deg": round(rot, 3), "centre_diff": round(shift, 4)})
    return out


# --------------------------------------------------------------------------- the methods
def run_bufferx(set_name, names, scans, truth, args) -> dict:
    from bufferx.tools.align import align

    start = time.perf_counter()
    result = align(scans, names=names, out=Path(args.out) / set_name / "align", preset=args.preset, seed=args.seed,
                   workers=args.workers, progress=False, write_html=False)
    seconds = time.perf_counter() - start
    pair_seconds = sum(float(e_row.get("seconds") or 0) for e_row in _edge_rows(Path(args.out) / set_name / "align"))
    chain = chained(result.edges, len(scans))
    out = {"method": "bufferx align", "preset": args.preset, "scans": len(scans), "seconds_this_run": round(seconds, 1),
           "pair_seconds": round(pair_seconds, 1), "seconds_per_scan": round(pair_seconds / len(scans), 1),
           "edges": len(result.edges), "edges_used": sum(e.used for e in result.edges),
           "rejected": [(names[e.source], names[e.target], e.reason) for e in result.edges if not e.used],
           "unaligned": [names[i] for i in result.unaligned], "feature_cache": result.feature_cache,
           "registrations": result.registrations, "backend": result.backend, "triangles": result.triangles,
           "align": score(set_name, names, scans, truth, result.poses),
           "chained": score(set_name, names, scans, truth, chain),
           "gt_overlap_median_nn": gt_overlap(scans, truth, 0.01 if set_name == "bunny" else 0.1)}
    out["poses"] = {names[i]: T.tolist() for i, T in result.poses.items()}
    return out


def _edge_rows(folder: Path) -> list[dict]:
    from bufferx.tools.align.outputs import read_edges_csv

    return read_edges_csv(folder / "edges.csv") if (folder / "edges.csv").exists() else []


def run_false_edge(set_name, names, scans, truth, args) -> dict:
    """The bufferx run's edges again (resumed, nothing registered) plus one confident wrong edge."""
    from bufferx.geometry import make_transform, random_rotation
    from bufferx.tools.align import align

    source_dir = Path(args.out) / set_name / "align"
    folder = Path(args.out) / set_name / "false_edge"
    folder.mkdir(parents=True, exist_ok=True)
    for f in ("settings.json", "edges.csv"):
        shutil.copy(source_dir / f, folder / f)
    rng = np.random.default_rng(args.seed + 99)
    s, t = len(names) - 1, 0  # the last scan onto the first, with confidence 0.99
    wrong = make_transform(random_rotation(rng), rng.normal(0, 0.3 * diagonal_of(scans, truth), 3))
    result = align(scans, names=names, out=folder, preset=args.preset, seed=args.seed, write_map=False,
                   write_html=False, extra_edges=[(s, t, wrong, 0.99)])
    given = [e for e in result.edges if e.origin == "given"][0]
    return {"method": "bufferx align + a false edge", "false_edge": [names[s], names[t]], "false_edge_used": given.used,
            "false_edge_reason": given.reason, "registrations": result.registrations,
            "align": score(set_name, names, scans, truth, result.poses)}


def run_o3d(set_name, names, scans, truth, args) -> dict:
    import open3d as o3d

    from bufferx.bench.methods import PEER_VOXEL_BY_DOMAIN, fpfh_features, get_method
    from bufferx.tools.align import candidates as cand

    voxel = PEER_VOXEL_BY_DOMAIN[DOMAIN[set_name]]
    reg = o3d.pipelines.registration
    peer = get_method("fpfh-ransac")
    folder = Path(args.out) / set_name
    folder.mkdir(parents=True, exist_ok=True)
    cache_path = folder / "o3d_pairs.json"
    done = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    n = len(scans)
    pairs = cand.first_pass_pairs(n)
    for s, t in pairs:  # (source, target), target earlier
        key = f"{s},{t}"
        if key in done:
            continue
        start = time.perf_counter()
        output = peer.run(scans[s], scans[t], voxel_size=voxel, seed=args.seed)
        done[key] = {"T": np.asarray(output.T_target_source).tolist(), "seconds": time.perf_counter() - start,
                     "fitness": output.extra.get("fitness")}
        cache_path.write_text(json.dumps(done))
    start = time.perf_counter()
    downs = [fpfh_features(p, voxel)[0] for p in scans]
    graph = reg.PoseGraph()
    odometry = np.eye(4)
    graph.nodes.append(reg.PoseGraphNode(odometry))
    distance = 1.5 * voxel
    for s, t in sorted(pairs, key=lambda p: (p[1], p[0])):
        T = np.array(done[f"{s},{t}"]["T"])  # T_t_s: in Open3D's tutorial terms source = t, target = s, T_s_t
        T_s_t = np.linalg.inv(T)
        info = reg.get_information_matrix_from_point_clouds(downs[t], downs[s], distance, T_s_t)
        if s == t + 1:
            odometry = T_s_t @ odometry
            graph.nodes.append(reg.PoseGraphNode(np.linalg.inv(odometry)))
            graph.edges.append(reg.PoseGraphEdge(t, s, T_s_t, info, uncertain=False))
        else:
            graph.edges.append(reg.PoseGraphEdge(t, s, T_s_t, info, uncertain=True))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=distance, edge_prune_threshold=0.25,
                                          reference_node=0)
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(), option)
    graph_seconds = time.perf_counter() - start
    poses = {i: np.asarray(graph.nodes[i].pose) for i in range(n)}  # T_0_i
    pair_seconds = sum(v["seconds"] for v in done.values())
    chain_edges = [_Link(s, t, np.array(done[f"{s},{t}"]["T"])) for s, t in pairs]
    return {"method": "Open3D multiway (FPFH + RANSAC, global_optimization LM + line process)", "voxel": voxel,
            "scans": n, "pairs": len(pairs), "pair_seconds": round(pair_seconds, 1),
            "graph_seconds": round(graph_seconds, 1), "seconds_per_scan": round((pair_seconds + graph_seconds) / n, 1),
            "align": score(set_name, names, scans, truth, poses),
            "chained": score(set_name, names, scans, truth, chained(chain_edges, n)),
            "poses": {names[i]: T.tolist() for i, T in poses.items()}}


class _Link:
    origin = "registered"

    def __init__(self, source, target, T):
        self.source, self.target, self.T_target_source = source, target, T


def run_regraph(set_name, names, scans, truth, args) -> dict:
    """The bufferx run's registrations (``OUT/SET/align/edges.csv``) through the current graph code, with the
    map tie breaker (``tools/align/verify.py``) as ``bufferx align`` uses it: registers nothing, so it needs
    no settings fingerprint of the tree that registered them."""
    from bufferx.tools.align.graph import Edge, GraphSettings, solve_graph
    from bufferx.tools.align.verify import MapTieBreaker

    folder = Path(args.out) / set_name / "align"
    settings = json.loads((folder / "settings.json").read_text())
    edges = []
    for row in _edge_rows(folder):
        T = row["T_target_source"]
        T = np.array([float(v) for v in T.split()]).reshape(4, 4) if isinstance(T, str) else np.asarray(T)
        edges.append(Edge(names.index(row["source"]), names.index(row["target"]), T, float(row["confidence"]),
                          success=str(row.get("success", "1")) in ("1", "True", "true")))
    gsettings = GraphSettings().resolved(settings["median_diagonal"])
    breaker = MapTieBreaker(len(scans), lambda i: scans[i], gsettings, settings["voxel_size"])
    start = time.perf_counter()
    solution = solve_graph(len(scans), edges, 0, gsettings, breaker)
    seconds = time.perf_counter() - start
    return {"method": "bufferx align (graph again on the saved registrations)", "graph_seconds": round(seconds, 1),
            "edges": len(solution.edges), "edges_used": sum(e.used for e in solution.edges),
            "rejected": [(names[e.source], names[e.target], e.reason) for e in solution.edges if not e.used],
            "kept_by_map": [(names[e.source], names[e.target], e.reason) for e in solution.edges
                            if "tie broken by the map" in e.reason],
            "tie_decisions": [{**d, "kept": [names[i] for i in d["kept"]] if d["kept"] else None}
                              for d in breaker.decisions],
            "unaligned": [names[i] for i in solution.unaligned], "triangles": solution.triangles,
            "align": score(set_name, names, scans, truth, solution.poses),
            "poses": {names[i]: T.tolist() for i, T in solution.poses.items()}}


RUNNERS = {"bufferx": run_bufferx, "o3d-multiway": run_o3d, "false-edge": run_false_edge, "regraph": run_regraph}


# --------------------------------------------------------------------------- the report
def report(out: Path) -> str:
    lines = ["| set | method | scans with GT within thresholds | max RRE (deg) | max centre error | s / scan |",
             "|---|---|---|---|---|---|"]
    for set_name in SETS:
        for method, key in (("bufferx", "align"), ("bufferx", "chained"), ("o3d-multiway", "align"),
                            ("o3d-multiway", "chained"), ("false-edge", "align")):
            path = out / set_name / f"{method}.json"
            if not path.exists():
                continue
            r = json.loads(path.read_text())
            s = r[key]
            label = {"bufferx": "bufferx align", "o3d-multiway": "Open3D multiway (FPFH+RANSAC)",
                     "false-edge": "bufferx align + forced false edge"}[method]
            if key == "chained":
                label = "chained pairwise (" + ("bufferx" if method == "bufferx" else "FPFH+RANSAC") + ")"
            per = r.get("seconds_per_scan", "")
            lines.append(f"| {set_name} | {label} | {s['ok']} / {s['with_gt']} | {s['max_rre_deg']} | "
                         f"{s['max_centre_err']} | {per if key == 'align' else ''} |")
    for set_name in SETS:
        runs = {m: json.loads((out / set_name / f"{m}.json").read_text()) for m in ("bufferx", "o3d-multiway")
                if (out / set_name / f"{m}.json").exists()}
        if not runs:
            continue
        columns = [(m, k) for m in runs for k in ("align", "chained")]
        lines += ["", f"{set_name}: per scan, RRE deg / centre error (no GT: median distance to the GT scans' surface"
                  " and the share of points within 1 % of the diagonal)", "",
                  "| scan | " + " | ".join(f"{m} {k}" for m, k in columns) + " |", "|---" * (len(columns) + 1) + "|"]
        for i, row in enumerate(runs[next(iter(runs))]["align"]["per_scan"]):
            cells = []
            for m, k in columns:
                r = runs[m][k]["per_scan"][i]
                if "rre_deg" in r:
                    cells.append(f"{r['rre_deg']:.2f} / {r['centre_err']:.4f}" + ("" if r["ok"] else " (fail)"))
                elif "surface_median_nn" in r:
                    cells.append(f"{r['surface_median_nn']:.4f}, {r['surface_share_close']:.0%}")
                else:
                    cells.append("unaligned" if not r["aligned"] else "-")
            lines.append(f"| {row['scan']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    global DATA, CLOUDS
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", choices=SETS)
    parser.add_argument("--method", choices=METHODS, default="bufferx")
    parser.add_argument("--preset", default="lite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "runs" / "align_sets"))
    parser.add_argument("--data", default=str(DATA), help="the shared data folder (pairs.csv, clouds/)")
    parser.add_argument("--report", action="store_true", help="print the table of what OUT holds")
    args = parser.parse_args(argv)
    DATA, CLOUDS = Path(args.data), Path(args.data) / "clouds"
    if args.report:
        sys.stdout.write(report(Path(args.out)) + "\n")
        return 0
    if not args.set:
        parser.error("--set is required (or --report)")
    names, scans, truth = LOADERS[args.set](args.seed)
    if len(scans) < 2:
        parser.error(f"{args.set}: found {len(scans)} scans under {DATA}")
    summary = {"set": args.set, **RUNNERS[args.method](args.set, names, scans, truth, args)}
    path = Path(args.out) / args.set / f"{args.method}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=1))
    sys.stdout.write(json.dumps({k: v for k, v in summary.items() if k != "poses"}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
