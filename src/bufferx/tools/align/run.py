"""``bufferx.align(scans)`` / ``bufferx align SCAN... --out DIR``: many scans into one frame.

The steps, each resumable from ``out`` (a rerun redoes nothing that finished):

1. Set-wide settings (``settings.py``, ``DIR/settings.json``): one voxel, one set of radii, one mode
   for every pair, clouds in their own frames, so the feature cache reuses a scan's features.
2. Candidate pairs (``candidates.py``): all pairs up to 12 scans; neighbours in order plus loop
   candidates near in the first-pass poses for longer sequences; O(N) pairs.
3. Pairwise registration (``registration.py``): one loaded model in this process, in ``workers``
   processes or on Ray actors; each finished pair is a row of ``DIR/edges.csv`` (``edge_rows.py``).
4. The pose graph (``graph.py``): confidence-weighted edges, cycle check (its ties between edges that
   attach one scan broken, when the scans clearly say so, by ``verify.py``), robust optimisation.
5. Optional ``refine="icp"``: GICP (``bufferx.refinement.refine_icp``) on every used edge from the
   graph's relative pose, then the graph again.
6. Outputs (``outputs.py``).

Memory: the loaded scans are an LRU of ``k + 3`` scans for sequences (all scans up to 12), the
feature cache holds ``scales x`` that many scans (about 27 MB per scan and scale at 1,500
keypoints), the map keeps each scan voxel-downsampled.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ...config import BufferXConfig, resolve_config
from ...errors import ConfigError
from ...geometry import invert_transform, transform_points
from . import candidates as cand
from .edge_rows import EdgeRows, final_rows, given_edges
from .graph import Edge, GraphSettings, solve_graph
from ..execution import sum_per_process
from ..progress import ProgressBar
from .registration import run_pairs
from .scans import ScanRef, ScanStore, scan_refs
from .settings import load_or_make_settings, pair_config

__all__ = ["AlignmentResult", "align"]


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
    sequence: dict[str, int] | None = None  # sequence=True: what the sequence's judgement did (sequence.py)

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
            "sequence": self.sequence,
            "settings": self.settings,
            "timings": {k: round(v, 3) for k, v in self.timings.items()},
            "out": str(self.out) if self.out else None,
        }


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
    sequence: bool = False,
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
    T_target_source, confidence) added to the graph and judged like the registered ones. ``sequence``: the scans
    are a trajectory in order; consecutive edges judge the others before the graph (``sequence.py``).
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
    long_set = n > all_pairs_max
    max_loaded = n if not long_set else neighbours + 3
    store = ScanStore(refs, max_loaded=max_loaded)
    if any(r.bag for r in refs):
        store.preload_bag(range(n))  # one pass over each bag; bag scans then stay in memory
    out_dir = Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        _refuse_inputs_inside(out_dir, refs)

    base_cfg = resolve_config(preset, config, weights=weights, device=device)
    settings = load_or_make_settings(out_dir, store, base_cfg, seed, name_list, preset if config is None else None)
    timings["settings"] = time.perf_counter() - t0
    cfg = pair_config(base_cfg, settings)
    num_scales = len(cfg.scales)
    cache_entries = feature_cache_entries or num_scales * (n if not long_set else neighbours + 3)

    if pipeline is not None and (workers > 0 or ray):
        raise ConfigError("align: a given pipeline runs in this process only; leave workers / ray unset")
    book = EdgeRows(name_list, out_dir / "edges.csv" if out_dir else None)
    holder: dict[str, Any] = {} if pipeline is None else {"pipeline": pipeline}
    cache_stats: dict[int, dict] = {}
    bar = ProgressBar("align", progress)

    def on_row(s: int, t: int, row: dict) -> None:
        book.add(s, t, row)
        bar.advance(f"{name_list[s]} -> {name_list[t]}")

    def register(pairs: list[tuple[int, int]]) -> None:
        todo = book.todo(pairs)
        if todo:
            bar.add(len(todo))
            cache_stats.update(run_pairs(todo, cfg=cfg, store=store, seed=seed, workers=workers, ray=ray,
                                         cache_entries=cache_entries, on_row=on_row, pipeline_holder=holder))

    gsettings = (graph or GraphSettings()).resolved(settings["median_diagonal"])
    given = given_edges(extra_edges, name_list)
    ties = _tie_breaker(n, store, gsettings, settings["voxel_size"])
    sequence_counts: dict[str, int] = {}

    def solve(edges: list[Edge]):
        if not sequence:
            return solve_graph(n, edges, ref_index, gsettings, ties)
        from .sequence import solve_sequence

        solved, counts = solve_sequence(n, edges, ref_index, gsettings, ties, short_span=neighbours,
                                        shift_per_step=gsettings.sequence_shift_voxels * settings["voxel_size"])
        sequence_counts.update(counts.to_dict())
        return solved
    with bar:
        t1 = time.perf_counter()
        register(cand.first_pass_pairs(n, all_pairs_max=all_pairs_max, neighbours=neighbours))
        if long_set:
            solution = solve(book.edges() + given)
            centres = cand.scan_centres(solution.poses, [np.asarray(c) for c in settings["centres"]])
            radius = loop_radius if loop_radius is not None else 0.5 * settings["median_diagonal"]
            loops = cand.loop_pairs(n, centres, book.done_pairs(), neighbours=neighbours, loop_radius=radius,
                                    max_loops_per_scan=max_loops_per_scan)
            # in scan order (target, then source), not nearest first: a scan's features are then still in the
            # cache (an LRU of k + 3 scans) for its next pair
            register(sorted(loops, key=lambda pair: (pair[1], pair[0])))
        timings["register"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    solution = solve(book.edges() + given)
    timings["graph"] = time.perf_counter() - t2
    if refine == "icp":
        t3 = time.perf_counter()
        refined = _refine_edges(solution, store, cfg, settings["voxel_size"])
        solution = solve(refined)
        timings["refine"] = time.perf_counter() - t3

    result = AlignmentResult(
        names=name_list, poses=solution.poses, edges=solution.edges, reference=ref_index,
        unaligned=solution.unaligned, settings={k: v for k, v in settings.items() if k not in ("centres",)},
        out=out_dir, registrations={"pairs": len(book), "ran": book.ran, "resumed": book.resumed, "workers": workers},
        feature_cache=sum_per_process(cache_stats), backend=solution.backend, triangles=solution.triangles,
        sequence=sequence_counts if sequence else None)
    if out_dir is not None:
        t4 = time.perf_counter()
        _write_outputs(result, store, out_dir, book.rows, map_voxel or settings["voxel_size"], write_map, write_html,
                       kitti, tum)
        timings["outputs"] = time.perf_counter() - t4
    timings["total"] = time.perf_counter() - t0
    result.timings = timings
    if out_dir is not None:
        from ...io import atomic_write

        atomic_write(out_dir / "summary.json", json.dumps(result.to_dict(), indent=1))
    return result


def _tie_breaker(n: int, store: ScanStore, gsettings: GraphSettings, voxel: float):
    """The cycle check's map tie breaker (``verify.py``), None without Open3D or with ``tie_map_ratio`` 0."""
    if not gsettings.tie_map_ratio > 0:
        return None
    import importlib.util

    if importlib.util.find_spec("open3d") is None:
        return None
    from .verify import MapTieBreaker

    return MapTieBreaker(n, store.load, gsettings, voxel)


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
    from .outputs import HTML_POINTS_PER_SCAN, HTML_POINTS_TOTAL, VoxelMap, voxel_first, write_edges_csv, \
        write_kitti, write_map_ply, write_poses_csv, write_tum

    names = result.names
    write_edges_csv(out_dir / "edges.csv", final_rows(result.edges, names, rows))
    write_poses_csv(out_dir / "poses.csv", names, result.poses)
    if kitti:
        write_kitti(Path(kitti), result.poses)
    if tum:
        write_tum(Path(tum), result.poses, {i: r.stamp for i, r in enumerate(store.refs) if r.stamp is not None})
    if write_map or write_html:
        # one scan in memory at a time, the map merged in batches, the page's points capped in all: memory that
        # does not grow with the number of scans (beyond the map itself)
        html_cap = max(1_000, min(HTML_POINTS_PER_SCAN, HTML_POINTS_TOTAL // max(1, len(result.poses))))
        rng = np.random.default_rng(0)
        voxel_map, per_scan = VoxelMap(map_voxel), []
        for i in sorted(result.poses):
            world = transform_points(result.poses[i], store.load(i))
            down, _ = voxel_first(world, np.zeros(len(world), dtype=np.int32), map_voxel)
            if write_map:
                voxel_map.add(down, i)
            if write_html:
                keep = np.sort(rng.choice(len(down), html_cap, replace=False)) if len(down) > html_cap else slice(None)
                per_scan.append((names[i], down[keep]))
        if write_map:
            write_map_ply(out_dir / "map.ply", *voxel_map.result())
        if write_html:
            from ..viewer import short_labels, write_clouds_viewer

            reference = short_labels(names)[result.reference]  # the page labels scans by file name, as this
            title = f"bufferx align: {len(result.poses)} of {len(names)} scans in {reference}'s frame"
            write_clouds_viewer(out_dir / "align.html", per_scan, title=title, max_points_per_cloud=html_cap,
                                frame=f"the reference scan {names[result.reference]}'s frame")

