"""``bufferx.align(scans)`` / ``bufferx align SCAN... --out DIR``: many scans into one frame.

The steps, each resumable from ``out`` (a rerun redoes nothing that finished):

1. Set-wide settings (``DIR/settings.json``): every scan is read once for its shape; the voxel size is
   the median of the scans' own voxel sizes (ALGORITHM 1.1), the patch radii come from the median-size
   scan, the mode (LRF / gravity) is gravity only if every scan is disc-like and level. These are
   pinned in the configuration of every pair, and clouds are registered in their own frames
   (``input.subtract_offset`` off), so a scan's features depend on the scan alone and the feature
   cache can reuse them in every pair the scan is in, as source or as target.
2. Candidate pairs (``candidates.py``): all pairs up to 12 scans; neighbours in order plus loop
   candidates near in the first-pass poses for longer sequences; O(N) pairs.
3. Pairwise registration with one loaded model (``BufferX(config, feature_cache=FeatureCache())``),
   in this process, in ``workers`` processes or on Ray actors; each finished pair is a row of
   ``DIR/edges.csv``, rewritten atomically. Features are per process: with W workers a scan's
   features are computed once in every worker that gets one of its pairs (at most W times); pairs
   go to workers in contiguous chunks of the scan order to keep that near once.
4. The pose graph (``graph.py``): confidence-weighted edges, cycle check, robust optimisation.
5. Optional ``refine="icp"``: GICP (``bufferx.refinement.refine_icp``) on every used edge from the
   graph's relative pose, then the graph again.
6. Outputs (``outputs.py``).

Memory: the loaded scans are an LRU of ``k + 3`` scans for sequences (all scans up to 12), the
feature cache holds ``scales x`` that many scans (about 27 MB per scan and scale at 1,500
keypoints), the map keeps each scan voxel-downsampled.
"""
from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from ...config import BufferXConfig, resolve_config
from ...errors import BufferXError, ConfigError, InputFileError
from ...geometry import invert_transform, transform_points
from . import candidates as cand
from .graph import Edge, GraphSettings, solve_graph
from .outputs import edge_row, parse_matrix
from .scans import ScanRef, ScanStore, scan_refs

__all__ = ["AlignmentResult", "align"]

SETTINGS_VERSION = 1


@dataclass
class AlignmentResult:
    """What ``align`` found. ``poses``: {scan index: T_world_scan (4, 4)} (world = the reference scan's
    frame; maps the scan's points into it), only for aligned scans; ``unaligned``: scans that join no
    used edge to the reference; ``edges``: every registered (or given) pair, with ``used`` / ``reason``."""

    names: list[str]
    poses: dict[int, np.ndarray]
    edges: list[Edge]
    reference: int
    unaligned: list[int]
    settings: dict[str, Any]
    out: Path | None = None
    registrations: dict[str, int] = field(default_factory=dict)
    feature_cache: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    backend: str = ""
    triangles: dict[str, int] = field(default_factory=dict)

    def pose(self, scan: int | str) -> np.ndarray | None:
        """T_world_scan of a scan (index or name), None when unaligned."""
        index = self.names.index(scan) if isinstance(scan, str) else int(scan)
        return self.poses.get(index)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scans": self.names,
            "reference": self.names[self.reference],
            "aligned": len(self.poses),
            "unaligned": [self.names[i] for i in self.unaligned],
            "poses": {self.names[i]: T.tolist() for i, T in sorted(self.poses.items())},
            "edges": {"total": len(self.edges), "used": sum(e.used for e in self.edges),
                      "rejected": [{"source": self.names[e.source], "target": self.names[e.target],
                                    "confidence": round(e.confidence, 4), "reason": e.reason}
                                   for e in self.edges if not e.used]},
            "registrations": self.registrations,
            "feature_cache": self.feature_cache,
            "graph_backend": self.backend,
            "triangles": self.triangles,
            "settings": self.settings,
            "timings": {k: round(v, 3) for k, v in self.timings.items()},
            "out": str(self.out) if self.out else None,
        }


# --------------------------------------------------------------------------- #
# 1. set-wide settings
# --------------------------------------------------------------------------- #
def set_settings(store: ScanStore, cfg: BufferXConfig, seed: int) -> dict[str, Any]:
    """Voxel, radii, mode shared by all pairs, plus each scan's centre and bounding-box diagonal."""
    from ... import bootstrap as B
    from ...sampling import voxel_downsample

    bcfg = cfg.bootstrap
    rng = np.random.default_rng([seed, 7])
    voxels, modes, centres, diagonals, counts = [], [], [], [], []
    shapes = []
    for i in range(len(store)):
        points = store.load(i)
        shape = B.analyse_shape(points, bcfg.sample_ratio, rng, name=store.refs[i].name)
        shapes.append(shape)
        voxels.append(B.voxel_size_from_shape(shape, bcfg))
        modes.append(B.choose_mode(shape, shape, bcfg))
        centres.append(points.mean(axis=0).tolist())
        diagonals.append(float(np.linalg.norm(np.ptp(points, axis=0))))
        counts.append(len(points))
    voxel = float(bcfg.voxel_size) if bcfg.voxel_size is not None else float(np.median(voxels))
    if bcfg.radii is not None:
        radii = [float(r) for r in bcfg.radii]
    else:
        median_scan = int(np.argsort(counts)[len(counts) // 2])
        dense = voxel_downsample(store.load(median_scan), voxel)
        free = B.estimate_radii(dense, bcfg.scale_shares_percent, bcfg.radius_queries, rng, min_neighbours=1,
                                count_sample=bcfg.radius_sample_points)
        cap = B.radius_cap(bcfg, voxel)
        radii = [float(r if cap is None else min(r, cap)) for r in free]
    mode = "gravity" if all(m == "gravity" for m in modes) else "lrf"
    return {"version": SETTINGS_VERSION, "voxel_size": voxel, "radii": radii, "mode": mode, "seed": seed,
            "scan_voxels": voxels, "centres": centres, "diagonals": diagonals, "num_points": counts,
            "median_diagonal": float(np.median(diagonals))}


def pair_config(cfg: BufferXConfig, settings: dict[str, Any]) -> BufferXConfig:
    return cfg.replace(input={"subtract_offset": False},
                       bootstrap={"voxel_size": settings["voxel_size"], "radii": tuple(settings["radii"]),
                                  "gravity_aligned": settings["mode"] == "gravity"})


# --------------------------------------------------------------------------- #
# 3. registering pairs
# --------------------------------------------------------------------------- #
def _pipeline(cfg: BufferXConfig, cache_entries: int):
    from ...feature_cache import FeatureCache
    from ...pipeline import BufferX

    return BufferX(cfg, feature_cache=FeatureCache(max_entries=max(1, cache_entries))).load()


def register_pair(pipeline: Any, store: ScanStore, source: int, target: int, seed: int) -> dict[str, str]:
    """One registration -> an edges.csv row without the names (any exception becomes the row's error)."""
    start = time.perf_counter()
    try:
        result = pipeline.register(store.load(source), store.load(target), seed=seed)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - a failed pair is a row, never the end of the run
        message = str(exc) if isinstance(exc, BufferXError) else f"{type(exc).__name__}: {exc}"
        return {"status": "error", "seconds": f"{time.perf_counter() - start:.3f}", "confidence": "0",
                "success": "0", "error": " ".join(message.split())}
    from .outputs import format_matrix

    return {"status": "ok", "T_target_source": format_matrix(result.T_target_source),
            "confidence": f"{result.confidence:.6f}", "success": "1" if result.success else "0",
            "num_inliers": str(int(result.num_inliers)), "seconds": f"{time.perf_counter() - start:.3f}",
            "origin": "registered", "reason": result.failure_reason or ""}


_WORKER: dict[str, Any] = {}


def _init_worker(cfg_dict: dict, refs: list[ScanRef], seed: int, cache_entries: int, max_loaded: int,
                 threads: int) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    cfg = BufferXConfig.from_dict(cfg_dict)
    _WORKER.update(pipeline=_pipeline(cfg, cache_entries), store=ScanStore(refs, max_loaded), seed=seed)


def _run_chunk(pairs: list[tuple[int, int]]) -> tuple[int, list[tuple[int, int, dict]], dict]:
    pipeline, store = _WORKER["pipeline"], _WORKER["store"]
    rows = [(s, t, register_pair(pipeline, store, s, t, _WORKER["seed"])) for s, t in pairs]
    return os.getpid(), rows, pipeline.feature_cache.stats()


class _RayWorker:  # a Ray actor: one pipeline and one feature cache per actor
    def __init__(self, *args) -> None:
        _init_worker(*args)

    def run(self, pairs):
        return _run_chunk(pairs)


def _chunks(pairs: list[tuple[int, int]], workers: int) -> list[list[tuple[int, int]]]:
    size = max(1, math.ceil(len(pairs) / (3 * max(1, workers))))
    return [pairs[k:k + size] for k in range(0, len(pairs), size)]


def run_pairs(pairs: list[tuple[int, int]], *, cfg: BufferXConfig, store: ScanStore, seed: int, workers: int,
              ray: str | None, cache_entries: int, on_row: Callable[[int, int, dict], None],
              pipeline_holder: dict) -> dict[int, dict]:
    """Register ``pairs`` (source, target) and hand every row to ``on_row`` as it (or its chunk) finishes.

    Returns the feature-cache stats per process ({pid: stats}; pid 0 = this process).
    """
    stats: dict[int, dict] = {}
    if not pairs:
        return stats
    if workers <= 0 and not ray:
        if "pipeline" not in pipeline_holder:
            pipeline_holder["pipeline"] = _pipeline(cfg, cache_entries)
        pipeline = pipeline_holder["pipeline"]
        for s, t in pairs:
            on_row(s, t, register_pair(pipeline, store, s, t, seed))
        cache = getattr(pipeline, "feature_cache", None)
        stats[0] = cache.stats() if cache is not None else {}
        return stats
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    args = (cfg.to_dict(), [_portable(r) for r in store.refs], seed, cache_entries, store.max_loaded, threads)
    chunks = _chunks(pairs, workers)
    if ray:
        return _run_ray(ray, chunks, args, workers, threads, on_row)
    import multiprocessing

    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_init_worker, initargs=args) as pool:
        pending = {pool.submit(_run_chunk, chunk) for chunk in chunks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                pid, rows, cache = future.result()
                stats[pid] = cache
                for s, t, row in rows:
                    on_row(s, t, row)
    return stats


def _portable(ref: ScanRef) -> ScanRef:
    """In-memory scans travel validated (an open3d cloud does not pickle)."""
    if ref.array is None or isinstance(ref.array, np.ndarray):
        return ref
    from .scans import _validated

    return ScanRef(ref.name, array=np.array(_validated(ref.array, ref.name)), stamp=ref.stamp)


def _run_ray(address: str, chunks, args, workers: int, threads: int, on_row) -> dict[int, dict]:
    from ...errors import require

    ray = require("ray", "ray", "align --ray")
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False)
        except Exception as exc:  # noqa: BLE001
            raise ConfigError(f"--ray {address}: cannot start or reach a Ray cluster: {exc}") from None
    stats: dict[int, dict] = {}
    try:
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        actor = ray.remote(num_cpus=threads)(_RayWorker)
        actors = [actor.remote(*args) for _ in range(max(1, count))]
        queue = list(chunks)
        running = {}
        for a in actors:
            if queue:
                running[a.run.remote(queue.pop(0))] = a
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                a = running.pop(ref)
                pid, rows, cache = ray.get(ref)
                stats[pid] = cache
                for s, t, row in rows:
                    on_row(s, t, row)
                if queue:
                    running[a.run.remote(queue.pop(0))] = a
    finally:
        if started_here:
            ray.shutdown()
    return stats


# --------------------------------------------------------------------------- #
# edges from rows
# --------------------------------------------------------------------------- #
def _edge_from_row(row: dict, s: int, t: int, where: str) -> Edge:
    if row.get("status") != "ok":
        return Edge(s, t, np.full((4, 4), np.nan), 0.0, success=False, used=False,
                    reason=f"error: {row.get('error', '')}", origin=row.get("origin") or "registered")
    T = parse_matrix(row.get("T_target_source", ""), where)
    return Edge(s, t, T, float(row.get("confidence") or 0.0), success=row.get("success") == "1",
                origin=row.get("origin") or "registered", reason=row.get("reason", ""))


def _given_edges(extra: Iterable[Any], names: list[str]) -> list[Edge]:
    out = []
    for e in extra:
        if isinstance(e, Edge):
            out.append(Edge(e.source, e.target, np.asarray(e.T_target_source, float), e.confidence, origin="given"))
            continue
        s, t, T, c = e  # (source, target, T_target_source, confidence); scans by index or name
        s = names.index(s) if isinstance(s, str) else int(s)
        t = names.index(t) if isinstance(t, str) else int(t)
        out.append(Edge(s, t, np.asarray(T, dtype=np.float64), float(c), origin="given"))
    return out


# --------------------------------------------------------------------------- #
# the verb
# --------------------------------------------------------------------------- #
def align(
    scans: Sequence[Any],
    *,
    out: str | os.PathLike | None = None,
    preset: str = "default",
    config: BufferXConfig | None = None,
    seed: int = 0,
    weights: str | None = None,
    device: str = "auto",
    reference: int | str = 0,
    topic: str | None = None,
    every: int = 1,
    names: Sequence[str] | None = None,
    refine: str | None = None,
    workers: int = 0,
    ray: str | None = None,
    all_pairs_max: int = cand.ALL_PAIRS_MAX,
    neighbours: int = 2,
    max_loops_per_scan: int = 2,
    loop_radius: float | None = None,
    graph: GraphSettings | None = None,
    extra_edges: Iterable[Any] = (),
    feature_cache_entries: int | None = None,
    map_voxel: float | None = None,
    write_map: bool = True,
    write_html: bool = True,
    kitti: str | os.PathLike | None = None,
    tum: str | os.PathLike | None = None,
    progress: bool = False,
    pipeline: Any = None,
) -> AlignmentResult:
    """Align ``scans`` (paths, arrays, open3d clouds; a ROS bag with ``topic``) into one frame.

    Returns ``AlignmentResult`` with ``poses[i] = T_world_scan`` (the reference scan's frame is the
    world). ``out``: a folder for the outputs (``outputs.py``) and the resumable ``edges.csv``; None
    writes nothing. ``refine="icp"``: GICP on the graph's edges, then the graph again (Open3D).
    ``workers`` processes or ``ray`` (an address, "local" for a fresh local cluster) register the
    pairs; features are then reused per process only. ``extra_edges``: known edges (source, target,
    T_target_source, confidence) added to the graph and judged like the registered ones.
    ``pipeline``: a ready ``BufferX`` (or anything with ``register(source, target, seed=)`` returning
    ``T_target_source``, ``confidence``, ``success``) used in this process instead of one built here.
    Candidate pairs and their cost: ``bufferx.tools.align.candidates``.
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    refs = scan_refs(scans, topic=topic, every=every, names=names)
    n = len(refs)
    name_list = [r.name for r in refs]
    ref_index = _reference_index(reference, name_list)
    if refine not in (None, "none", "icp"):
        raise ConfigError(f"align: refine must be 'icp' or 'none', got {refine!r}")
    sequence = n > all_pairs_max
    max_loaded = n if not sequence else neighbours + 3
    store = ScanStore(refs, max_loaded=max_loaded)
    if any(r.bag for r in refs):
        store.preload_bag(range(n))  # one pass over each bag; bag scans then stay in memory
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        _refuse_inputs_inside(out_dir, refs)

    base_cfg = resolve_config(preset, config, weights=weights, device=device)
    settings = _load_or_make_settings(out_dir, store, base_cfg, seed, name_list, preset)
    timings["settings"] = time.perf_counter() - t0
    cfg = pair_config(base_cfg, settings)
    num_scales = len(cfg.scales)
    cache_entries = feature_cache_entries or num_scales * (n if not sequence else neighbours + 3)

    from .outputs import read_edges_csv, write_edges_csv

    edges_path = out_dir / "edges.csv" if out_dir else None
    rows: dict[tuple[str, str], dict[str, str]] = {}
    for row in (read_edges_csv(edges_path) if edges_path else []):
        # finished pairs are kept; a pair that ended in an error is tried again
        if row.get("origin", "registered") != "given" and row.get("status") == "ok":
            rows[(row["source"], row["target"])] = row
    previously = len(rows)
    ran = 0
    if pipeline is not None and (workers > 0 or ray):
        raise ConfigError("align: a given pipeline runs in this process only; leave workers / ray unset")
    holder: dict[str, Any] = {} if pipeline is None else {"pipeline": pipeline}
    cache_stats: dict[int, dict] = {}

    def on_row(s: int, t: int, row: dict) -> None:
        nonlocal ran
        row.update(source=name_list[s], target=name_list[t])
        rows[(name_list[s], name_list[t])] = row
        ran += 1
        if edges_path:
            write_edges_csv(edges_path, list(rows.values()))
        advance(f"{name_list[s]} -> {name_list[t]}")

    def register(pairs: list[tuple[int, int]]) -> None:
        todo = [p for p in pairs if (name_list[p[0]], name_list[p[1]]) not in rows]
        if not todo:
            return
        bar.add(len(todo))
        stats = run_pairs(todo, cfg=cfg, store=store, seed=seed, workers=workers, ray=ray,
                          cache_entries=cache_entries, on_row=on_row, pipeline_holder=holder)
        cache_stats.update(stats)

    gsettings = (graph or GraphSettings()).resolved(settings["median_diagonal"])
    given = _given_edges(extra_edges, name_list)

    def edges_now() -> list[Edge]:
        index = {name: k for k, name in enumerate(name_list)}
        out_edges = [_edge_from_row(row, index[s], index[t], f"{edges_path}: {s} -> {t}")
                     for (s, t), row in rows.items() if s in index and t in index]
        return out_edges + given

    bar = _Progress(progress)
    advance = bar.advance
    with bar:
        t1 = time.perf_counter()
        first = cand.first_pass_pairs(n, all_pairs_max=all_pairs_max, neighbours=neighbours)
        register(first)
        if sequence:
            solution = solve_graph(n, edges_now(), ref_index, gsettings)
            centres = cand.scan_centres(solution.poses, [np.asarray(c) for c in settings["centres"]])
            radius = loop_radius if loop_radius is not None else 0.5 * settings["median_diagonal"]
            loops = cand.loop_pairs(n, centres, set(rows_keys_as_indices(rows, name_list)), neighbours=neighbours,
                                    loop_radius=radius, max_loops_per_scan=max_loops_per_scan)
            register(loops)
        timings["register"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    solution = solve_graph(n, edges_now(), ref_index, gsettings)
    timings["graph"] = time.perf_counter() - t2
    if refine == "icp":
        t3 = time.perf_counter()
        refined = _refine_edges(solution, store, cfg, settings["voxel_size"])
        solution = solve_graph(n, refined, ref_index, gsettings)
        timings["refine"] = time.perf_counter() - t3

    result = AlignmentResult(
        names=name_list, poses=solution.poses, edges=solution.edges, reference=ref_index,
        unaligned=solution.unaligned, settings={k: v for k, v in settings.items() if k not in ("centres",)},
        out=out_dir, registrations={"pairs": len(rows), "ran": ran, "resumed": previously, "workers": workers},
        feature_cache=_sum_stats(cache_stats), backend=solution.backend, triangles=solution.triangles)
    if out_dir is not None:
        t4 = time.perf_counter()
        _write_outputs(result, store, out_dir, rows, map_voxel or settings["voxel_size"], write_map, write_html,
                       kitti, tum)
        timings["outputs"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    result.timings = timings
    if out_dir is not None:
        from ...io import atomic_write

        atomic_write(out_dir / "summary.json", json.dumps(result.to_dict(), indent=1))
    return result


def rows_keys_as_indices(rows: dict, names: list[str]) -> list[tuple[int, int]]:
    index = {name: k for k, name in enumerate(names)}
    return [(index[s], index[t]) for s, t in rows if s in index and t in index]


def _sum_stats(stats: dict[int, dict]) -> dict[str, int]:
    total: dict[str, int] = {}
    for s in stats.values():
        for k, v in s.items():
            total[k] = total.get(k, 0) + int(v)
    if stats:
        total["processes"] = len(stats)
    return total


def _reference_index(reference: int | str, names: list[str]) -> int:
    if isinstance(reference, str) and not reference.lstrip("-").isdigit():
        if reference not in names:
            raise ConfigError(f"--reference {reference!r} is not one of the scans ({', '.join(names[:5])}, ...)")
        return names.index(reference)
    index = int(reference)
    if not 0 <= index < len(names):
        raise ConfigError(f"--reference {index} is out of range: {len(names)} scans")
    return index


def _refuse_inputs_inside(out_dir: Path, refs: list[ScanRef]) -> None:
    outputs = {(out_dir / f).resolve() for f in ("poses.csv", "edges.csv", "map.ply", "align.html", "summary.json",
                                                 "settings.json")}
    for r in refs:
        path = r.path or (r.bag[0] if r.bag else None)
        if path and Path(path).resolve() in outputs:
            raise ConfigError(f"--out {out_dir}: refusing to overwrite the input {path}")


def _load_or_make_settings(out_dir: Path | None, store: ScanStore, cfg: BufferXConfig, seed: int,
                           names: list[str], preset: str) -> dict[str, Any]:
    from ...io import atomic_write

    path = out_dir / "settings.json" if out_dir else None
    fingerprint = {"names": names, "seed": seed, "bootstrap": cfg.bootstrap.__dict__.__repr__()}
    if path is not None and path.exists():
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputFileError(f"{path}: cannot read it to resume: {exc}") from None
        if saved.get("fingerprint") == fingerprint and saved.get("version") == SETTINGS_VERSION:
            return saved
        raise ConfigError(f"{out_dir}: holds an alignment of other scans or settings (settings.json differs); "
                          "choose another --out or delete that folder")
    settings = set_settings(store, cfg, seed)
    settings["fingerprint"] = fingerprint
    settings["preset"] = preset
    if path is not None:
        atomic_write(path, json.dumps(settings, indent=1))
    return settings


# --------------------------------------------------------------------------- #
# 5. ICP on the graph's edges
# --------------------------------------------------------------------------- #
def _refine_edges(solution, store: ScanStore, cfg: BufferXConfig, voxel: float) -> list[Edge]:
    from dataclasses import replace

    from ...refinement import refine_icp
    from ...sampling import voxel_downsample

    poses = solution.poses
    out = []
    for e in solution.edges:
        if not (e.used and e.source in poses and e.target in poses):
            out.append(e)
            continue
        T_init = invert_transform(poses[e.target]) @ poses[e.source]
        icp = refine_icp(voxel_downsample(store.load(e.source), voxel), voxel_downsample(store.load(e.target), voxel),
                         T_init, voxel, cfg.refine)
        out.append(replace(e, T_target_source=icp.T_target_source, reason="used (GICP-refined)" if icp.accepted
                           else e.reason))
    return out


# --------------------------------------------------------------------------- #
# 6. outputs
# --------------------------------------------------------------------------- #
def _write_outputs(result: AlignmentResult, store: ScanStore, out_dir: Path, rows: dict, map_voxel: float,
                   write_map: bool, write_html: bool, kitti, tum) -> None:
    from .outputs import viewer_page, voxel_first, write_edges_csv, write_kitti, write_map_ply, write_poses_csv, \
        write_tum

    names = result.names
    final_rows = []
    for e in result.edges:
        key = (names[e.source], names[e.target])
        extra = {k: v for k, v in rows.get(key, {}).items() if k in ("status", "num_inliers", "seconds", "error")}
        if e.origin == "given":
            extra["status"] = "ok"
        row = edge_row(e, names, extra)
        if not np.isfinite(np.asarray(e.T_target_source, dtype=float)).all():
            row["T_target_source"] = ""
        final_rows.append(row)
    write_edges_csv(out_dir / "edges.csv", final_rows)
    write_poses_csv(out_dir / "poses.csv", names, result.poses)
    if kitti:
        write_kitti(Path(kitti), result.poses)
    if tum:
        write_tum(Path(tum), result.poses, {i: r.stamp for i, r in enumerate(store.refs) if r.stamp is not None})
    if write_map or write_html:
        pts, labels, per_scan = [], [], []
        for i in sorted(result.poses):
            world = transform_points(result.poses[i], store.load(i))
            down, _ = voxel_first(world, np.zeros(len(world), dtype=np.int32), map_voxel)
            pts.append(down)
            labels.append(np.full(len(down), i, dtype=np.int32))
            per_scan.append((names[i], down))
        points = np.concatenate(pts) if pts else np.zeros((0, 3))
        label = np.concatenate(labels) if labels else np.zeros(0, dtype=np.int32)
        if write_map:
            merged, merged_label = voxel_first(points, label, map_voxel)
            write_map_ply(out_dir / "map.ply", merged, merged_label)
        if write_html:
            from ...io import atomic_write

            title = f"bufferx align: {len(result.poses)} of {len(names)} scans in {names[result.reference]}'s frame"
            atomic_write(out_dir / "align.html", viewer_page(per_scan, title=title))


class _Progress:
    """A rich progress bar on stderr whose total grows as candidate pairs are added; a no-op when off."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._progress = None

    def __enter__(self) -> "_Progress":
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
                TimeRemainingColumn

            self._progress = Progress(TextColumn("align"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                      TimeRemainingColumn(), TextColumn("{task.description}"),
                                      console=Console(stderr=True))
            self._progress.__enter__()
            self._task = self._progress.add_task("", total=0)
        return self

    def add(self, count: int) -> None:
        if self._progress is not None:
            total = self._progress.tasks[0].total or 0
            self._progress.update(self._task, total=total + count)

    def advance(self, label: str) -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=1, description=label)

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
