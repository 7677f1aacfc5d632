"""Tilted sensors: the gravity-mode guard on the shared LiDAR pairs (BENCHMARKS.md "Tilted sensors").

Every shared LiDAR pair (../shared/data/pairs.csv, domains *lidar*) with the source moved by a seeded
motion M about its own origin: "given" (none), "yaw" (a random yaw about z), "tilt<deg>" (a random yaw and
a tilt about a random horizontal axis). Ground truth after the motion: T_gt @ inv(M).

    python benchmarks/tilted_lidar.py                       # registrations: default and lite presets
    python benchmarks/tilted_lidar.py --presets lite --motions given,yaw,tilt10
    python benchmarks/tilted_lidar.py --up-only             # only the up-direction estimators, no networks

Per pair and motion: the mode, RRE (deg) / RTE (m), success; where the guard changed the mode, the same
with the guard off (``bootstrap.gravity_max_up_disagreement_deg = None``, the mode chosen before) too.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

import bufferx
from bufferx.bootstrap import analyse_shape, estimate_up, run_bootstrap, up_disagreement_deg
from bufferx.config import BootstrapConfig, get_preset
from bufferx.geometry import rotation_z, transform_errors
from bufferx.io import read_points

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def motion(name: str, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) rigid motion of the source: given / yaw / tilt<deg> (random yaw, then the tilt)."""
    M = np.eye(4)
    if name == "given":
        return M
    yaw = rotation_z(rng.uniform(0.0, 2 * math.pi))
    tilt = np.eye(3)
    if name.startswith("tilt"):
        tilt = axis_rotation(np.r_[rng.normal(size=2), 0.0], math.radians(float(name[4:])))
    M[:3, :3] = tilt @ yaw
    return M


PAIRS: str | None = None  # --pairs: comma list of substrings of case_id (None: all LiDAR pairs)


def lidar_pairs() -> list[dict]:
    rows = list(csv.DictReader(open(DATA / "pairs.csv", newline="")))
    rows = [r for r in rows if "lidar" in r["domain"]]
    if PAIRS:
        rows = [r for r in rows if any(p in r["case_id"] for p in PAIRS.split(","))]
    return rows


def load(row: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    src, tgt = (read_points(DATA / row[k]) for k in ("source", "target"))
    src, tgt = (c[np.all(np.isfinite(c), axis=1)] for c in (src, tgt))
    T = np.array([float(x) for x in row["T_target_source"].split()]).reshape(4, 4)
    return src, tgt, T


def moved(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return points @ M[:3, :3].T + M[:3, 3]


# ---- the up-direction estimators (--up-only) ------------------------------------------------------
def normals_up(points: np.ndarray, v3: np.ndarray, k: int = 12, queries: int = 3000, cone_deg: float = 25.0):
    """The alternative measured: the mean of the local normals (k-NN PCA on a strided sample) within
    cone_deg of the current up, sign-aligned, iterated 3 times from v3."""
    q = points[:: max(1, len(points) // queries)]
    _, idx = cKDTree(points).query(q, k=min(k, len(points)))
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]
    up = v3 if v3[2] >= 0 else -v3
    for _ in range(3):
        dots = normals @ up
        sel = np.abs(dots) > math.cos(math.radians(cone_deg))
        if sel.sum() < 10:
            break
        m = (normals[sel] * np.sign(dots[sel])[:, None]).sum(0)
        up = m / np.linalg.norm(m)
    return up


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def up_only(motions: list[str], seed: int) -> None:
    cfg = BootstrapConfig(radius_queries=50)
    print("per estimator: D = disagreement over all yaws (deg, up_disagreement_deg); "
          "err = angle(R_gt u_source, u_target) (deg, the estimator's consistency)")
    for row in lidar_pairs():
        src, tgt, T = load(row)
        boot = run_bootstrap(src, tgt, cfg, np.random.default_rng(0))
        rng = np.random.default_rng(seed)
        for name in motions:
            M = motion(name, rng)
            s_down = moved(boot.source_down, M)
            R_gt = T[:3, :3] @ M[:3, :3].T
            v3 = {"source": analyse_shape(s_down, 1.0, np.random.default_rng(0)).v3, "target": boot.shapes["target"].v3}
            ests = {
                "v3": {r: v if v[2] >= 0 else -v for r, v in v3.items()},
                "normals": {"source": normals_up(s_down, v3["source"]), "target": normals_up(boot.target_down, v3["target"])},
                "lowest": {"source": estimate_up(s_down, v3["source"]), "target": estimate_up(boot.target_down, v3["target"])},
            }
            cells = [f"{k}: D {up_disagreement_deg(u['source'], u['target']):5.2f} "
                     f"err {_angle(R_gt @ u['source'], u['target']):5.2f}" for k, u in ests.items()]
            print(f"{row['case_id']:52s} {name:7s} mode {boot.mode:7s} | " + " | ".join(cells), flush=True)


# ---- registrations --------------------------------------------------------------------------------
def register(src, tgt, preset: str, guard: bool, seed: int):
    cfg = get_preset(preset)
    if not guard:
        cfg = dataclasses.replace(cfg, bootstrap=dataclasses.replace(cfg.bootstrap, gravity_max_up_disagreement_deg=None))
    start = time.perf_counter()
    result = bufferx.register(src, tgt, config=cfg, seed=seed)
    return result, time.perf_counter() - start


def registrations(presets: list[str], motions: list[str], seed: int) -> None:
    print("| pair | motion | preset | mode | RRE (deg) | RTE (m) | success | ok vs GT | s | guard off: mode, RRE, RTE, success, ok |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in lidar_pairs():
        src, tgt, T = load(row)
        rng = np.random.default_rng(seed)
        for name in motions:
            M = motion(name, rng)
            s_moved = moved(src, M)
            T_gt = T @ np.linalg.inv(M)
            rre_max, rte_max = float(row["success_rre_deg"]), float(row["success_rte"])
            for preset in presets:
                result, secs = register(s_moved, tgt, preset, True, seed)
                rte, rre = transform_errors(result.T_target_source, T_gt)
                ok = rre <= rre_max and rte <= rte_max
                off = ""
                before = run_bootstrap_mode(s_moved, tgt, preset, seed)
                if before != result.mode:
                    r0, _ = register(s_moved, tgt, preset, False, seed)
                    rte0, rre0 = transform_errors(r0.T_target_source, T_gt)
                    ok0 = rre0 <= rre_max and rte0 <= rte_max
                    off = f"{r0.mode}, {rre0:.2f}, {rte0:.3f}, {r0.success}, {'yes' if ok0 else '**no**'}"
                print(f"| {row['case_id']} | {name} | {preset} | {result.mode} | {rre:.2f} | {rte:.3f} | "
                      f"{result.success} | {'yes' if ok else '**no**'} | {secs:.0f} | {off} |", flush=True)


def run_bootstrap_mode(src, tgt, preset: str, seed: int) -> str:
    """The mode the guard-off rule picks (the bootstrap alone, on the pipeline's stream)."""
    from bufferx.inputs import prepare_pair

    cfg = get_preset(preset)
    b = dataclasses.replace(cfg.bootstrap, gravity_max_up_disagreement_deg=None)
    rng = np.random.default_rng(seed)
    prepared = prepare_pair(src, tgt, cfg.input, rng)
    return run_bootstrap(prepared.source, prepared.target, b, rng).mode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default="default,lite")
    parser.add_argument("--motions", default=None, help="comma list of given, yaw, tilt<deg>")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs", default=None, help="comma list of substrings of case_id (default: all)")
    parser.add_argument("--up-only", action="store_true")
    args = parser.parse_args()
    global PAIRS
    PAIRS = args.pairs
    if args.up_only:
        up_only((args.motions or "given,yaw,yaw,tilt5,tilt5,tilt10,tilt10,tilt15,tilt15").split(","), args.seed)
        return
    registrations(args.presets.split(","), (args.motions or "given,yaw,tilt10").split(","), args.seed)


if __name__ == "__main__":
    sys.exit(main())
