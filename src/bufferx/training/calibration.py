"""Fit the calibrated success / confidence model (the package's data/confidence.json) on simulated pairs.

    bufferx calibrate                 # resume, fit, write the JSON, print Markdown
    bufferx calibrate --fresh         # start over (after the pipeline changed)
    bufferx calibrate --fit-only      # refit on the records collected so far

The command is tools/commands/calibrate.py; everything it does is ``calibrate(CalibrationOptions(...))``.

1. Simulated pairs (bufferx.synth, all six kinds cycling) from seeds disjoint from the training
   seeds (0-499), the demo pair (11) and the simulated test set (``--seed 2026``): a calibration
   split (fit + threshold) and a held-out split (evaluation only). Every ``--negative-every``-th
   block of six cases (one per kind) has NO overlap at all, alternately
   - ``cross_scene``: the source of one simulated scene against the target of another scene of the
     same kind, and
   - ``disjoint``: one pair's source cut to the points farther than ``DISJOINT_GAP`` overlap radii
     from every target point under the ground truth (same scene, no common surface; a cross-scene
     case instead when fewer than MIN_POINTS source points are left).
   Right: RTE < tau_t and RRE < tau_r with the pair's thresholds; for the object kind the RTE is taken
   at the source's centroid (see register_record). Cross-scene negatives are never right; a disjoint one only when its pose is within the pair's
   thresholds of the ground truth, which still holds for the cut clouds (rare: there is no common
   surface to align).
2. BufferX with each preset (``--presets default,lite``) on every case, and on the shared real
   pairs (``--shared``, evaluation only, never fitted on) and on real pairs without overlap (each shared
   pair's source against the target of a pair of another domain; also evaluation only).
3. One record per (case, preset) appended to ``OUT/records.jsonl`` (checkpoint / resume): the
   result's evidence, RTE / RRE against the ground truth and whether the pose is right. Records
   carry a hash of the preset's configuration; a changed preset makes its records stale (redone).
4. A sign-constrained logistic regression (numpy + scipy L-BFGS-B) on the calibration records of
   all presets together (the agreement's rotation / shift thresholds picked from a small grid by
   cross-validated log loss); the threshold is the lowest one with precision >= ``--precision`` on
   the calibration split (floor 0.5; ``--cv-threshold``: with 5-fold cross-validated probabilities too).
5. ``--model-out`` (default: the package's data/confidence.json, ``confidence.MODEL_PATH``) written
   atomically with the coefficients, threshold and the fit report; the confusion matrices returned as
   Markdown (the command prints them) and written to ``OUT/report.md``.

Use ``--workers 1`` on a 2-core machine. ``--max-minutes`` stops collecting cleanly (then fits on what
there is); rerunning continues.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from ..confidence import MODEL_PATH
from ..errors import BufferXError, ConfigError

DEFAULT_OUT = Path("runs") / "confidence"  # relative to the working directory (runs/ is gitignored)
DEFAULT_SHARED = str(Path("..") / "shared" / "data" / "pairs.csv")  # the shared real pairs, from the repository root
DEFAULT_MODEL = MODEL_PATH

# base seeds of the splits: case i uses case_seed(base, i) (bufferx.synth.pairs), like `bufferx synth`
SPLIT_SEEDS = {"calibration": 61, "heldout": 62}
OTHER_SCENE_OFFSET = 1000  # the other scene of a cross-scene negative: case_seed(base + 1000, i)
TEST_SET_SEED = 2026
TRAINING_SEEDS = range(0, 500)
DEMO_SEED = 11
DISJOINT_GAP = 4.0  # overlap radii (2 voxels each) between the cut source and the target

# feature -> sign constraint of its coefficient (+1: confidence grows with it, -1: falls, 0: free)
FEATURE_SIGNS = {
    "log_inliers": +1,
    "inlier_ratio": +1,
    "log_consensus": +1,
    "consensus_ratio": +1,
    "margin": -1,
    "overlap": +1,
    "agreement": +1,
    "single_scale": 0,
    "rival_support": -1,
    "rival_overlap": -1,
    "distinct_rival_support": -1,
    "distinct_rival_overlap": -1,
    "rival_advantage": -1,
    "log_verify_rotation": -1,
    "log_constraint": +1,
    "lrf_mode": 0,
}
# inlier_ratio, consensus_ratio, single_scale and (since the verification) margin and log_inliers fit to ~0
# and do not change the operating point; interactions with lrf_mode and squares did not either (measured)
# the rival's support counts only while the verification leaves it a different pose (distinct_rival_support): on fresh
# calibration records the cross-validated log loss fell 0.273 -> 0.246 against rival_support; zeroing the pulled
# rival's overlap too (distinct_rival_overlap) flagged one more wrong held-out object pose (BENCHMARKS.md)
DEFAULT_FEATURES = ("log_consensus", "overlap", "agreement", "distinct_rival_support", "rival_overlap",
                    "log_verify_rotation", "log_constraint", "lrf_mode")
AGREEMENT_ROTATION_GRID = (3.0, 5.0, 10.0, 15.0, 25.0)  # degrees
AGREEMENT_SHIFT_GRID = (3.0, 5.0, 10.0, 20.0, 40.0)  # voxels
L2 = 1e-2  # ridge on the standardised coefficients (mean loss + L2 / 2 |w|^2)
FOLDS = 5


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class CalibrationOptions:
    """What ``bufferx calibrate`` does (its options, one field each)."""

    out: Path = DEFAULT_OUT  # records.jsonl and report.md go here
    calibration_pairs: int = 204
    heldout_pairs: int = 84
    negative_every: int = 4  # every k-th block of six cases has no overlap (4: 25 %)
    presets: tuple[str, ...] = ("default", "lite")
    shared: str = DEFAULT_SHARED  # real pairs CSV for evaluation ('' = none)
    workers: int = 1
    max_minutes: float | None = None
    fresh: bool = False  # set the old records aside and start over
    fit_only: bool = False  # no new registrations
    no_fit: bool = False  # collect only
    no_write: bool = False  # do not write the model JSON
    any_config: bool = False  # fit on records of any preset configuration
    model_out: Path = DEFAULT_MODEL
    precision: float = 0.99
    cv_threshold: bool = False  # the threshold must also give the precision with cross-validated probabilities
    l2: float = L2
    features: tuple[str, ...] = DEFAULT_FEATURES
    agreement_rotation_deg: float | None = None  # None: chosen from a grid by cross-validation
    agreement_shift_voxels: float | None = None

    def __post_init__(self) -> None:
        unknown = [f for f in self.features if f not in FEATURE_SIGNS]
        if unknown:
            raise ConfigError(f"unknown features {unknown}; choose from {sorted(FEATURE_SIGNS)}")
        if not self.presets:
            raise ConfigError("no presets to calibrate")


@dataclass
class Calibration:
    """What a run did: where its records are, the fitted model (None with ``no_fit``) and its Markdown report."""

    records_path: Path
    model: dict | None = None
    report: str | None = None
    collection_seconds: float = 0.0
    written: list[Path] = field(default_factory=list)


# --------------------------------------------------------------------------- #
# cases
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Case:
    split: str
    index: int
    kind: str
    negative: str | None  # None, "cross_scene", "disjoint"
    seed: int
    other_seed: int

    @property
    def case_id(self) -> str:
        return f"{self.split}_{self.index:04d}_{self.kind}_{self.negative or 'overlap'}"


def synthetic_cases(split: str, n: int, negative_every: int) -> list[Case]:
    from ..synth.pairs import PAIR_KINDS, case_seed

    base = SPLIT_SEEDS[split]
    cases = []
    forbidden = set(TRAINING_SEEDS) | {DEMO_SEED} | {case_seed(TEST_SET_SEED, i) for i in range(2000)}
    for i in range(n):
        kind = PAIR_KINDS[i % len(PAIR_KINDS)]
        negative = None
        block = i // len(PAIR_KINDS)  # every negative_every-th block of six cases (all kinds) has no overlap
        if negative_every > 0 and block % negative_every == negative_every - 1:
            negative = ("cross_scene", "disjoint")[(i + block // negative_every) % 2]
        seed, other = case_seed(base, i), case_seed(base + OTHER_SCENE_OFFSET, i)
        if seed in forbidden or other in forbidden:
            raise BufferXError(f"seed collision with the training / test seeds at {split} case {i}")
        cases.append(Case(split, i, kind, negative, seed, other))
    return cases


def build_case(case: Case):
    """-> (source, target, T_gt or None, thresholds, info dict)."""
    from scipy.spatial import cKDTree

    from ..geometry import transform_points
    from ..synth.pairs import MIN_POINTS, make_pair, success_thresholds

    pair = make_pair(case.seed, case.kind)
    info: dict[str, Any] = {"overlap_gt": float(pair.overlap), "negative": case.negative}
    if case.negative is None:
        return pair.source, pair.target, pair.T_target_source, success_thresholds(pair), info
    if case.negative == "disjoint":
        mapped = transform_points(pair.T_target_source, pair.source)
        gap = DISJOINT_GAP * float(pair.meta["overlap_radius"])
        distance, _ = cKDTree(pair.target).query(mapped, k=1, distance_upper_bound=gap)
        keep = ~np.isfinite(distance)
        if keep.sum() >= MIN_POINTS:
            # the ground truth still holds: a pose within the thresholds of it is right (walls run on past the
            # gap), anything else is wrong
            info.update(overlap_gt=0.0, kept_source_points=int(keep.sum()))
            return pair.source[keep], pair.target, pair.T_target_source, success_thresholds(pair), info
        info["negative"] = "cross_scene"  # too little source left off the target: use another scene
        info["disjoint_fallback"] = True
    other = make_pair(case.other_seed, case.kind)
    info["overlap_gt"] = 0.0
    return pair.source, other.target, None, success_thresholds(other), info


# --------------------------------------------------------------------------- #
# registration records
# --------------------------------------------------------------------------- #
def config_hash(preset: str) -> str:
    from ..config import get_preset

    return hashlib.sha1(get_preset(preset).to_json().encode()).hexdigest()[:12]


_PIPELINES: dict[str, Any] = {}


def pipeline(preset: str):
    from ..config import get_preset
    from ..pipeline import BufferX

    if preset not in _PIPELINES:
        _PIPELINES[preset] = BufferX(get_preset(preset)).load()
    return _PIPELINES[preset]


def register_record(source, target, T_gt, thresholds, preset: str, base: dict) -> dict:
    from ..datasets.thresholds import is_success

    start = time.perf_counter()
    try:
        result = pipeline(preset).register(source, target, seed=0)
    except Exception as exc:  # noqa: BLE001 - record and go on
        return {**base, "preset": preset, "config": config_hash(preset), "error": f"{type(exc).__name__}: {exc}",
                "seconds": time.perf_counter() - start}
    seconds = time.perf_counter() - start
    centroid = np.asarray(source, dtype=np.float64).mean(axis=0)

    def judged(T_est: np.ndarray) -> dict:
        """Whether T_est (4, 4) is right ("correct"; False without a ground truth) and its errors."""
        if T_gt is None:
            return {"correct": False, "rte": None, "rte_centroid": None, "rre_deg": None}
        rte, rre = registration_errors(T_est, T_gt)
        # the translation error at the source's centroid (frames centred on the clouds): the object protocol's
        # intent; simulated object scans sit 0.6-0.9 m from their frame origin (the scanner), where a 1 deg
        # rotation error alone moves the origin by more than the 5 %-of-diagonal threshold
        rte_centroid = float(np.linalg.norm((T_est[:3, :3] - T_gt[:3, :3]) @ centroid + T_est[:3, 3] - T_gt[:3, 3]))
        correct = is_success(rte_centroid if base.get("kind") == "object" else rte, rre, thresholds)
        return {"correct": bool(correct), "rte": rte, "rte_centroid": rte_centroid, "rre_deg": rre}

    # the steps the flag judged on the way (the screen, the first scale of the early exit): what a model of the
    # early exit is fitted on; their pose is the one before the verification (ScaleTrace.T_target_source)
    steps = [{"scale": step.scale, "cascade": step.cascade, "exited": step.exited, "confidence": step.confidence,
              "evidence": step.evidence.to_dict(), **judged(step.T_target_source)}
             for step in result.trace if step.evidence is not None and step.T_target_source is not None]
    return {
        **base,
        "preset": preset,
        "config": config_hash(preset),
        "evidence": result.evidence.to_dict(),
        **judged(result.T_target_source),
        "steps": steps,
        "thresholds": list(thresholds),
        "pipeline_success": bool(result.success),
        "pipeline_confidence": float(result.confidence),
        "mode": result.mode,
        "T_target_source": [[float(v) for v in row] for row in result.T_target_source],
        "scales_used": list(result.scales_used),
        "voxel_size": result.voxel_size,
        "num_points": result.num_points,
        "seconds": seconds,
    }


def registration_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RTE in cloud units, RRE in degrees) of an estimate against the ground truth (as bench.metrics)."""
    from ..geometry import transform_errors

    return transform_errors(np.asarray(T_est, dtype=np.float64), np.asarray(T_gt, dtype=np.float64))


def run_synthetic_case(case: Case, presets: list[str]) -> list[dict]:
    start = time.perf_counter()
    base = {"split": case.split, "case_id": case.case_id, "kind": case.kind, "seed": case.seed}
    try:
        source, target, T_gt, thresholds, info = build_case(case)
    except Exception as exc:  # noqa: BLE001
        return [{**base, "preset": p, "config": config_hash(p), "error": f"simulation: {type(exc).__name__}: {exc}"}
                for p in presets]
    base.update(info, simulation_seconds=time.perf_counter() - start)
    return [register_record(source, target, T_gt, thresholds, p, base) for p in presets]


def run_shared_pair(pair, presets: list[str]) -> list[dict]:
    from ..datasets import load_cloud

    source, target = load_cloud(pair.source), load_cloud(pair.target)
    base = {"split": "shared", "case_id": pair.case_id, "kind": pair.domain, "negative": None}
    return [register_record(source, target, pair.T_target_source_gt, pair.thresholds, p, base) for p in presets]


def shared_negatives(dataset) -> list[tuple[Any, Any]]:
    """Real pairs without overlap: each pair's source against the target of the next pair (cyclic) of
    another domain (a different scene for sure); evaluation only, like the shared pairs."""
    pairs = [dataset[i] for i in range(len(dataset))]
    out = []
    for i, a in enumerate(pairs):
        for k in range(1, len(pairs)):
            b = pairs[(i + k) % len(pairs)]
            if b.domain != a.domain:
                out.append((a, b))
                break
    return out


def run_shared_negative(item, presets: list[str]) -> list[dict]:
    from ..datasets import load_cloud

    a, b = item
    source, target = load_cloud(a.source), load_cloud(b.target)
    base = {"split": "shared", "case_id": f"{a.case_id}__against__{b.case_id}", "kind": a.domain, "negative": "cross_scene"}
    return [register_record(source, target, None, b.thresholds, p, base) for p in presets]


RUNNERS = {"synthetic": run_synthetic_case, "shared": run_shared_pair, "shared_negative": run_shared_negative}


def _worker_init(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _stale(record: dict) -> bool:
    """Records of an earlier version: disjoint negatives without their ground-truth errors, evidence without verification."""
    if "error" in record:
        return False
    return (record.get("negative") == "disjoint" and record.get("rte") is None) or "constraint" not in record["evidence"]


def read_records(path: Path) -> list[dict]:
    records = []
    if not path.exists():
        return records
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a crash
    return records


def append_records(path: Path, records: Iterable[dict]) -> None:
    """Append-only journal, synced per batch; read_records skips a line cut by a crash."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as fh:
        for record in records:
            fh.write(json.dumps(record, allow_nan=False) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def collect(options: CalibrationOptions, records_path: Path, log: Callable[[str], None] = _stderr) -> None:
    """Register every case not yet recorded under the current preset configurations, appending records
    to ``records_path`` as they finish (resumable: rerunning continues; ``max_minutes`` stops cleanly)."""
    presets = list(options.presets)
    hashes = {p: config_hash(p) for p in presets}
    done = {(r["split"], r["case_id"], r["preset"]) for r in read_records(records_path)
            if r.get("config") == hashes.get(r.get("preset")) and not _stale(r)}
    jobs: list[tuple[str, Any, list[str]]] = []
    for split, n in (("calibration", options.calibration_pairs), ("heldout", options.heldout_pairs)):
        for case in synthetic_cases(split, n, options.negative_every):
            missing = [p for p in presets if (split, case.case_id, p) not in done]
            if missing:
                jobs.append(("synthetic", case, missing))
    if options.shared and Path(options.shared).exists():
        from ..datasets import get_dataset

        dataset = get_dataset("pairs", root=str(options.shared))
        for i in range(len(dataset)):
            pair = dataset[i]
            missing = [p for p in presets if ("shared", pair.case_id, p) not in done]
            if missing:
                jobs.append(("shared", pair, missing))
        for a, b in shared_negatives(dataset):
            missing = [p for p in presets if ("shared", f"{a.case_id}__against__{b.case_id}", p) not in done]
            if missing:
                jobs.append(("shared_negative", (a, b), missing))
    elif options.shared:
        log(f"note: {options.shared} not found; no real-pair evaluation")
    log(f"{len(jobs)} cases to run ({len(done)} records done)")
    deadline = time.monotonic() + 60.0 * options.max_minutes if options.max_minutes else None

    def report(records: list[dict]) -> None:
        append_records(records_path, records)
        for r in records:
            ev = r.get("evidence") or {}
            log(f"{r['split']} {r['case_id']} {r['preset']}: "
                + (f"ERROR {r['error']}" if "error" in r else
                   f"{'right' if r['correct'] else 'wrong'} inliers {ev.get('num_inliers')} "
                   f"overlap {ev.get('overlap', 0) or 0:.2f} agree {ev.get('scale_agreement')} {r['seconds']:.1f}s"))

    if options.workers <= 1:
        for kind, item, missing in jobs:
            if deadline is not None and time.monotonic() > deadline:
                log("--max-minutes reached; stopping the collection (rerun to continue)")
                return
            report(RUNNERS[kind](item, missing))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, (os.cpu_count() or 1) // options.workers)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(options.workers, mp_context=context, initializer=_worker_init, initargs=(threads,)) as pool:
        futures = [pool.submit(RUNNERS[kind], item, missing)
                   for kind, item, missing in jobs]
        for future in as_completed(futures):
            report(future.result())
            if deadline is not None and time.monotonic() > deadline:
                log("--max-minutes reached; cancelling the rest (rerun to continue)")
                for f in futures:
                    f.cancel()
                break


# --------------------------------------------------------------------------- #
# the model
# --------------------------------------------------------------------------- #
def usable(records: list[dict], split: str, hashes: dict[str, str] | None) -> list[dict]:
    """Latest record per (case, preset) of this split, current configuration (any when hashes is None), no error."""
    latest: dict[tuple[str, str], dict] = {}
    for r in records:
        current = hashes is None or r.get("config") == hashes.get(r.get("preset"))
        if r.get("split") == split and "error" not in r and current and not _stale(r):
            latest[(r["case_id"], r["preset"])] = r
    return list(latest.values())


def feature_matrix(records: list[dict], features: tuple[str, ...], params: dict) -> np.ndarray:
    """Raw feature values (n, f); NaN where the evidence does not know one (imputed later)."""
    from ..confidence import FEATURES
    from ..evidence import Evidence

    X = np.full((len(records), len(features)), np.nan)
    for i, r in enumerate(records):
        e = Evidence.from_dict(r["evidence"])
        for k, name in enumerate(features):
            value = FEATURES[name][0](e, params)
            if value is not None and math.isfinite(value):
                X[i, k] = value
    return X


def imputed_design(records: list[dict], features: tuple[str, ...], params: dict) -> tuple[np.ndarray, np.ndarray]:
    """-> (the feature matrix (n, f) with each unknown value replaced by its column's mean, those means (f,))."""
    X_raw = feature_matrix(records, features, params)
    fill = np.array([np.nanmean(X_raw[:, k]) if np.isfinite(X_raw[:, k]).any() else 0.0 for k in range(len(features))])
    return impute(X_raw, fill), fill


def case_folds(records: list[dict]) -> np.ndarray:
    """(n,) cross-validation fold of each record, by case: the records of one case (both presets, its steps) stay
    in one fold."""
    fold_of = {c: i % FOLDS for i, c in enumerate(sorted({r["case_id"] for r in records}))}
    return np.array([fold_of[r["case_id"]] for r in records])


def cross_validated_probabilities(X: np.ndarray, y: np.ndarray, folds: np.ndarray, signs: list[int],
                                  l2: float = L2) -> np.ndarray:
    """(n,) each row's probability from the model fitted on the other folds (the base rate where a fold's training
    rows hold one outcome only)."""
    p_cv = np.full(len(y), float(y.mean()))
    for f in range(FOLDS):
        train, test = folds != f, folds == f
        if test.any() and len(set(y[train])) == 2:
            p_cv[test] = predict(X[test], *fit_logistic(X[train], y[train], signs, l2))
    return p_cv


def _loss(w: np.ndarray, Z: np.ndarray, y: np.ndarray, l2: float):
    logit = w[0] + Z @ w[1:]
    # mean log loss, stable: log(1 + e^-s) for s = +-logit
    s = np.where(y > 0, logit, -logit)
    loss = np.mean(np.logaddexp(0.0, -s)) + 0.5 * l2 * np.sum(w[1:] ** 2)
    p = 0.5 * (1.0 + np.tanh(0.5 * logit))
    g = (p - y) / len(y)
    grad = np.concatenate([[g.sum()], Z.T @ g + l2 * w[1:]])
    return loss, grad


def fit_logistic(X: np.ndarray, y: np.ndarray, signs: list[int], l2: float = L2):
    """-> (mean, scale, coef, intercept); X has no NaN (imputed)."""
    from scipy.optimize import minimize

    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    bounds = [(None, None)] + [((0.0, None) if s > 0 else (None, 0.0) if s < 0 else (None, None)) for s in signs]
    w0 = np.zeros(1 + X.shape[1])
    opt = minimize(_loss, w0, args=(Z, y.astype(np.float64), l2), jac=True, method="L-BFGS-B", bounds=bounds)
    return mean, scale, opt.x[1:], float(opt.x[0])


def impute(X: np.ndarray, values: np.ndarray) -> np.ndarray:
    X = X.copy()
    rows, cols = np.where(~np.isfinite(X))
    X[rows, cols] = values[cols]
    return X


def predict(X: np.ndarray, mean, scale, coef, intercept) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * (intercept + ((X - mean) / scale) @ coef)))


def choose_threshold(p_sets: list[np.ndarray], y: np.ndarray, valid: np.ndarray, target: float, floor: float = 0.5) -> float:
    """Lowest threshold (>= floor) whose claims are right at least ``target`` of the time in every one of
    ``p_sets`` (in-sample and cross-validated probabilities); 1 - 1e-9 when none."""
    candidates = np.unique(np.concatenate([p[valid] for p in p_sets]))
    for t in candidates[candidates >= floor]:
        ok = True
        for p in p_sets:
            claimed = (p >= t) & valid
            if claimed.sum() and y[claimed].mean() < target:
                ok = False
                break
        if ok:
            return float(t)
    return 1.0 - 1e-9


def confusion(pred: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    tp = int(np.sum(pred & y))
    fp = int(np.sum(pred & ~y))
    fn = int(np.sum(~pred & y))
    tn = int(np.sum(~pred & ~y))
    return {
        "tp": tp, "fp": fp, "fn": fn, "tn": tn,
        "precision": tp / (tp + fp) if tp + fp else None,
        "recall": tp / (tp + fn) if tp + fn else None,
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def confusion_markdown(title: str, rows: list[tuple[str, dict]]) -> str:
    lines = [f"**{title}**", "",
             "| decision | n | right & success (TP) | wrong & success (FP) | right & failure (FN) | wrong & failure (TN) | precision | recall |",
             "|---|---|---|---|---|---|---|---|"]
    for name, c in rows:
        n = c["tp"] + c["fp"] + c["fn"] + c["tn"]
        lines.append(f"| {name} | {n} | {c['tp']} | {c['fp']} | {c['fn']} | {c['tn']} | {_pct(c['precision'])} | {_pct(c['recall'])} |")
    return "\n".join(lines)


def old_rule(records: list[dict]) -> np.ndarray:
    """The uncalibrated rule the model replaces: a valid solver result with >= 10 inliers."""
    return np.array([bool(r["evidence"]["valid"]) and r["evidence"]["num_inliers"] >= 10 for r in records], dtype=bool)


def fit_and_report(options: CalibrationOptions, records_path: Path,
                   log: Callable[[str], None] = _stderr) -> tuple[dict, str]:
    """Fit the model on the calibration records, evaluate it on every split; write ``OUT/report.md`` and
    (unless ``no_write``) the model JSON at ``model_out``. -> (the model's dict, the Markdown report)."""
    from ..confidence import ConfidenceModel
    from ..evidence import Evidence

    records = [r for r in read_records(records_path) if r.get("preset") in options.presets]
    hashes = None if options.any_config else {p: config_hash(p) for p in options.presets}
    calib = usable(records, "calibration", hashes)
    if len(calib) < 20 or len({r["correct"] for r in calib}) < 2:
        raise BufferXError(f"only {len(calib)} usable calibration records (need >= 20 with both outcomes); collect more")
    features = tuple(options.features)
    signs = [FEATURE_SIGNS[f] for f in features]
    y = np.array([r["correct"] for r in calib], dtype=bool)
    valid = np.array([bool(r["evidence"]["valid"]) for r in calib], dtype=bool)
    cases = sorted({r["case_id"] for r in calib})
    folds = case_folds(calib)

    def design(params: dict) -> tuple[np.ndarray, np.ndarray]:
        return imputed_design(calib, features, params)

    def cross_validated(X: np.ndarray) -> np.ndarray:
        return cross_validated_probabilities(X, y, folds, signs, options.l2)

    def logloss(p, t):
        p = np.clip(p, 1e-9, 1 - 1e-9)
        return float(-np.mean(np.where(t, np.log(p), np.log(1 - p))))

    # the agreement's thresholds: given, or the pair with the best cross-validated log loss
    rotations = [options.agreement_rotation_deg] if options.agreement_rotation_deg else list(AGREEMENT_ROTATION_GRID)
    shifts = [options.agreement_shift_voxels] if options.agreement_shift_voxels else list(AGREEMENT_SHIFT_GRID)
    grid = []
    for rot in rotations:
        for shift in shifts:
            params = {"max_rotation_deg": float(rot), "max_shift_voxels": float(shift)}
            grid.append((logloss(cross_validated(design(params)[0]), y), params))
    grid.sort(key=lambda item: item[0])
    params = grid[0][1]
    if "agreement" in features and len(grid) > 1:
        log("agreement thresholds by cross-validated log loss: " + ", ".join(
            f"{g[1]['max_rotation_deg']:g} deg / {g[1]['max_shift_voxels']:g} vox: {g[0]:.4f}" for g in grid[:5]))

    X, fill = design(params)
    mean, scale, coef, intercept = fit_logistic(X, y, signs, options.l2)
    p_in = predict(X, mean, scale, coef, intercept)
    p_cv = cross_validated(X)
    # the brief: precision >= target on the calibration set (in-sample); --cv-threshold also asks it of the
    # cross-validated probabilities (more conservative: the tail of a few hundred records is coarse)
    threshold = choose_threshold([p_in, p_cv] if options.cv_threshold else [p_in], y, valid, options.precision)

    reference = {name: float(np.median(X[y, k])) for k, name in enumerate(features)} if y.any() else {}
    impute_values = {name: float(fill[k]) for k, name in enumerate(features)}

    model_meta: dict[str, Any] = {
        "fitted_by": "bufferx calibrate (bufferx.training.calibration)",
        "created": time.strftime("%Y-%m-%d %H:%M:%S"),
        "presets": {p: sorted({r["config"] for r in calib if r["preset"] == p}) for p in options.presets},
        "presets_now": {p: config_hash(p) for p in options.presets},
        "target_precision": options.precision,
        "l2": options.l2,
        "calibration": {"records": len(calib), "right": int(y.sum()), "cases": len(cases),
                        "negative_cases": len({r["case_id"] for r in calib if r.get("negative")}),
                        "log_loss": logloss(p_in, y), "log_loss_cv": logloss(p_cv, y),
                        "brier": float(np.mean((p_in - y) ** 2)), "brier_cv": float(np.mean((p_cv - y) ** 2))},
        "signs": dict(zip(features, signs)),
    }
    model = ConfidenceModel(features, mean, scale, coef, intercept, threshold, impute_values, reference, params, model_meta)

    # ---- evaluate on every split ------------------------------------------
    def decisions(rs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        probs = np.array([model.probability(Evidence.from_dict(r["evidence"])) for r in rs])
        ok = np.array([bool(r["evidence"]["valid"]) for r in rs], dtype=bool)
        truth = np.array([r["correct"] for r in rs], dtype=bool)
        return (probs >= threshold) & ok, truth, probs

    report: dict[str, Any] = {}
    markdown = []
    for split, title in (("calibration", "Calibration split (fitted on)"), ("heldout", "Held-out simulated split"),
                         ("shared", "Shared real pairs (evaluation only)")):
        rs = usable(records, split, hashes)
        if not rs:
            continue
        rows, entry = [], {}
        for preset in [None, *options.presets]:
            sub = [r for r in rs if preset is None or r["preset"] == preset]
            if not sub:
                continue
            pred, truth, _ = decisions(sub)
            name = "all presets" if preset is None else preset
            c_new, c_old = confusion(pred, truth), confusion(old_rule(sub), truth)
            rows += [(f"model, {name}", c_new), (f"old rule (>= 10 inliers), {name}", c_old)]
            entry[name] = {"model": c_new, "old_rule": c_old}
        if split == "calibration":
            c_cv = confusion((p_cv >= threshold) & valid, y)
            rows.insert(1, ("model, all presets, 5-fold cross-validated", c_cv))
            entry["cross_validated"] = c_cv
        negatives = len({r["case_id"] for r in rs if r.get("negative")})
        right = sum(1 for r in rs if r["correct"])
        markdown.append(confusion_markdown(
            f"{title}: {len(rs)} registrations ({len({r['case_id'] for r in rs})} cases, {negatives} of them without "
            f"overlap; {right} registrations gave a right pose)", rows))
        report[split] = entry
        if split != "shared":
            lines = ["", "| kind | registrations | right poses | model: success (right / wrong) | old rule: success (right / wrong) |",
                     "|---|---|---|---|---|"]
            pred_all, truth_all, _ = decisions(rs)
            old_all = old_rule(rs)
            for kind in sorted({r["kind"] for r in rs}):
                k = np.array([r["kind"] == kind for r in rs])
                lines.append(f"| {kind} | {int(k.sum())} | {int(truth_all[k].sum())} | "
                             f"{int((pred_all & truth_all & k).sum())} / {int((pred_all & ~truth_all & k).sum())} | "
                             f"{int((old_all & truth_all & k).sum())} / {int((old_all & ~truth_all & k).sum())} |")
            markdown.append("\n".join(lines))
        if split == "shared":
            lines = ["", "| pair | preset | right | confidence | success | failure reason |", "|---|---|---|---|---|---|"]
            for r in sorted(rs, key=lambda r: (r["case_id"], r["preset"])):
                e = Evidence.from_dict(r["evidence"])
                ok, conf, why = model.judge(e)
                lines.append(f"| {r['case_id']} | {r['preset']} | {'yes' if r['correct'] else 'no'} | {conf:.3f} | "
                             f"{'yes' if ok else 'no'} | {why or ''} |")
            markdown.append("\n".join(lines))

    # the trade-off at other thresholds (precision / recall per split, all presets)
    grid_t = sorted({0.5, 0.7, 0.8, 0.9, round(threshold, 3), 0.95, 0.98})
    trade = ["| threshold | " + " | ".join(f"{name}: precision / recall" for name in ("calibration", "held-out", "shared real"))
             + " |", "|---|---|---|---|"]
    split_data = {}
    for split in ("calibration", "heldout", "shared"):
        rs = usable(records, split, hashes)
        if rs:
            _, truth, probs = decisions(rs)
            split_data[split] = (truth, probs, np.array([bool(r["evidence"]["valid"]) for r in rs]))
    for t in grid_t:
        cells = []
        for split in ("calibration", "heldout", "shared"):
            if split not in split_data:
                cells.append("-")
                continue
            truth, probs, ok = split_data[split]
            c = confusion((probs >= t) & ok, truth)
            cells.append(f"{_pct(c['precision'])} / {_pct(c['recall'])} ({c['fp']} FP)")
        trade.append(f"| {t:.3f}{' (shipped)' if t == round(threshold, 3) else ''} | " + " | ".join(cells) + " |")
    markdown.append("\n".join(trade))

    seconds = sum(r.get("seconds", 0.0) + r.get("simulation_seconds", 0.0) / max(1, len(options.presets))
                  for r in records if hashes is None or r.get("config") == hashes.get(r.get("preset")))
    coef_lines = ["| feature | sign | coefficient (standardised) | mean | scale | typical on right poses |",
                  "|---|---|---|---|---|---|"]
    for k, name in enumerate(features):
        coef_lines.append(f"| {name} | {'+' if signs[k] > 0 else '-' if signs[k] < 0 else 'free'} | {coef[k]:+.3f} | "
                          f"{mean[k]:.4g} | {scale[k]:.4g} | {reference.get(name, float('nan')):.4g} |")
    coef_lines.append(f"| (intercept) | | {intercept:+.3f} | | | |")
    header = (f"Threshold **{threshold:.3f}** (lowest with precision >= {100 * options.precision:.0f} % on the calibration "
              f"split, {'in-sample and 5-fold cross-validated' if options.cv_threshold else 'in-sample'}); "
              f"log loss {model_meta['calibration']['log_loss']:.3f} "
              f"(cross-validated {model_meta['calibration']['log_loss_cv']:.3f}); about {seconds / 60:.0f} min of "
              "registration and simulation in all.")
    text = "\n\n".join([header, "\n".join(coef_lines), *markdown])
    model_meta["report"] = report
    model_meta["collection_seconds"] = seconds
    model = ConfidenceModel(features, mean, scale, coef, intercept, threshold, impute_values, reference, params, model_meta)
    from ..io import atomic_write

    if not options.no_write:
        atomic_write(options.model_out, json.dumps(model.to_dict(), indent=2, allow_nan=False) + "\n")
        log(f"wrote {options.model_out}")
    atomic_write(records_path.parent / "report.md", text + "\n")
    return model.to_dict(), text


def calibrate(options: CalibrationOptions = CalibrationOptions(), log: Callable[[str], None] = _stderr) -> Calibration:
    """Collect the records (resuming), then fit, write and report: the whole of ``bufferx calibrate``."""
    records_path = Path(options.out) / "records.jsonl"
    if options.fresh and records_path.exists():
        aside = records_path.with_name(f"records.{time.strftime('%Y%m%d-%H%M%S')}.jsonl")
        records_path.rename(aside)
        log(f"old records set aside as {aside}")
    start = time.perf_counter()
    if not options.fit_only:
        collect(options, records_path, log)
    run = Calibration(records_path, collection_seconds=time.perf_counter() - start)
    log(f"collection: {run.collection_seconds:.0f} s this run")
    if not options.no_fit:
        run.model, run.report = fit_and_report(options, records_path, log)
        if not options.no_write:
            run.written.append(Path(options.model_out))
    return run
