"""Simulated pairs at different scales: a photogrammetry-like source against a metric scan (``bufferx synth
--scaled``; docs/ALGORITHM.md section 19.5).

A pair of ``pairs.make_pair`` (kinds ``SCALED_KINDS``, taking turns) gives the scene and the target scan as
they are. The source becomes what structure-from-motion or a splat reconstruction would give of the part of
the scene the source sensor saw: area-uniform dense samples of the scene's surface within ``SEEN_REACH`` of
that scan's points (so the same partial view, at another density), Gaussian noise of ``NOISE_SHARE`` of the
view's RMS radius, ``FLOATER_SHARE`` of floaters spread over its bounding box, then scaled by s (log-uniform
in [1 / MAX_SCALE, MAX_SCALE]: SfM units are arbitrary). The ground truth is the similarity
``T_target_source = [R / s | t]`` (the source in its own units); the CSV keeps its rigid part in
``T_target_source`` (which every pairs reader checks to be rigid) and ``1 / s`` in a ``scale`` column.

The existing kinds' outputs are untouched: the base pair is drawn by ``make_pair`` with its own seed, the
photogrammetry stage draws from its own stream.
"""
from __future__ import annotations

import csv
import json
from io import StringIO
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..geometry import invert_transform, make_transform, random_rotation, transform_points
from .pairs import CSV_COLUMNS, MAX_POINTS, SyntheticPair, case_seed, make_pair, pair_scene, sample_surface, \
    success_thresholds

SCALED_KINDS = ("object", "rgbd", "indoor_lidar")
MAX_SCALE = 4.0
SEEN_REACH_SPACINGS = 3.0  # the seen surface: within this many of the scan's median point spacings of a scan point
SAMPLES_PER_SQUARE_SPACING = 4.0  # photogrammetry is denser than the scan it replaces: 4 samples per spacing^2
MAX_SOURCE_POINTS = 60_000
NOISE_SHARE = 0.002  # noise sigma, a share of the view's RMS radius
FLOATER_SHARE = 0.01  # floaters, a share of the source's points


def make_scaled_pair(seed: int, index: int = 0, *, resolution: float = 1.0,
                     max_points: int = MAX_POINTS) -> tuple[SyntheticPair, float]:
    """The scaled pair number ``index`` of ``seed`` -> (pair with a rigid ``T_target_source`` of the metric
    source, s the factor the source was scaled by). The similarity ground truth maps the scaled source
    into the target: ``T_target_source @ diag(1/s, 1/s, 1/s, 1)``."""
    kind = SCALED_KINDS[index % len(SCALED_KINDS)]
    base = make_pair(case_seed(seed, index), kind, resolution=resolution, max_points=max_points)
    rng = np.random.default_rng([int(seed), int(index), 7])  # the photogrammetry stage's own stream
    scene = pair_scene(base)
    T_world_source = np.asarray(base.meta["T_world_source"])
    seen = transform_points(T_world_source, base.source)
    spacing = float(np.median(cKDTree(seen).query(seen, k=2)[0][:, 1]))
    area = float(scene.mesh.get_surface_area())
    count = int(min(8_000_000, SAMPLES_PER_SQUARE_SPACING * area / spacing ** 2))
    reach = SEEN_REACH_SPACINGS * spacing
    surface = _seen_surface(scene.mesh, seen, reach, count, rng)
    if len(surface) < 500:
        raise ConfigError(f"scaled pair {index} of seed {seed}: the seen surface has only {len(surface)} samples")
    if len(surface) > MAX_SOURCE_POINTS:
        surface = surface[np.sort(rng.choice(len(surface), size=MAX_SOURCE_POINTS, replace=False))]
    local = transform_points(invert_transform(T_world_source), surface)
    rms = float(np.sqrt(np.mean(np.sum((local - local.mean(axis=0)) ** 2, axis=1))))
    local = local + rng.normal(0.0, NOISE_SHARE * rms, local.shape)
    floaters = rng.uniform(local.min(axis=0), local.max(axis=0), (int(FLOATER_SHARE * len(local)), 3))
    local = np.concatenate([local, floaters])
    M = make_transform(random_rotation(rng), np.zeros(3))  # SfM frames have no gravity either
    scale = float(np.exp(rng.uniform(-np.log(MAX_SCALE), np.log(MAX_SCALE))))
    source = scale * transform_points(M, local)
    T_target_source = base.T_target_source @ invert_transform(M)  # rigid, for the metric (unscaled) source
    meta = {**base.meta, "scaled": {"scale": scale, "kind": kind, "spacing": spacing, "noise_share": NOISE_SHARE,
                                    "floater_share": FLOATER_SHARE, "source_points": int(len(source))}}
    return SyntheticPair(source, base.target, T_target_source, base.domain, base.overlap, meta), scale


def _seen_surface(mesh, seen: np.ndarray, reach: float, count: int, rng: np.random.Generator) -> np.ndarray:
    """Surface samples of ``mesh`` within ``reach`` of the points ``seen`` (world frame), drawn in chunks."""
    tree, kept = cKDTree(seen), []
    for start in range(0, count, 2_000_000):
        chunk = sample_surface(mesh, min(2_000_000, count - start), rng)
        kept.append(chunk[tree.query(chunk, k=1, distance_upper_bound=reach)[0] < reach])
    return np.concatenate(kept)


def write_scaled_pairs(out_dir: Path, n: int, seed: int = 0, *, resolution: float = 1.0) -> Path:
    """Write n scaled pairs as ``clouds/<case_id>/source.ply|target.ply`` plus ``pairs.csv`` (the shared columns
    and ``scale``: the ground-truth s of the similarity, 1 / the factor the source was scaled by). Resumable like
    ``pairs.write_pairs``. Returns the CSV path."""
    from ..io import atomic_write, write_points

    if n < 0:
        raise ConfigError(f"write_scaled_pairs n must be >= 0, got {n!r}")
    out_dir = Path(out_dir)
    rows = []
    for index in range(n):
        case_id = f"synth_scaled_s{seed}_{index:05d}_{SCALED_KINDS[index % len(SCALED_KINDS)]}"
        folder = out_dir / "clouds" / case_id
        record = folder / "case.json"
        if record.exists() and (folder / "source.ply").exists() and (folder / "target.ply").exists():
            rows.append(json.loads(record.read_text())["row"])
            continue
        pair, scale = make_scaled_pair(seed, index, resolution=resolution)
        folder.mkdir(parents=True, exist_ok=True)
        write_points(folder / "source.ply", pair.source, dtype=np.float64)
        write_points(folder / "target.ply", pair.target, dtype=np.float64)
        rte, rre = success_thresholds(pair)
        row = {"case_id": case_id, "domain": pair.domain, "source": f"clouds/{case_id}/source.ply",
               "target": f"clouds/{case_id}/target.ply",
               "T_target_source": " ".join(f"{v:.12g}" for v in pair.T_target_source.ravel()),
               "gt_kind": "synthetic_exact_scaled", "success_rte": f"{rte:.6g}", "success_rre_deg": f"{rre:g}",
               "note": f"photogrammetry-like source scaled by {scale:.6g} against a {pair.meta['target_sensor']}",
               "scale": f"{1.0 / scale:.12g}"}
        atomic_write(record, json.dumps({"row": row, "meta": pair.meta}))
        rows.append(row)
    csv_path = out_dir / "pairs.csv"
    buffer = StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS + ("scale",), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(csv_path, buffer.getvalue())
    return csv_path
