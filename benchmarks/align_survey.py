"""``bufferx align`` at survey length on a simulated set: make the set, align it, score it against the exact poses.

    python benchmarks/align_survey.py --n 60 [--kind street|loop|object] [--seed 0] [--preset lite]
        [--sequence] [--refine icp] [--workers 2 --ray local] [--out runs/align_survey] [--tag NAME]

Writes ``OUT/KIND{N}_s{SEED}`` (the set, from ``bufferx synth-set``) and ``.../align_TAG`` (the alignment; a
rerun resumes from its edges.csv, so an interrupted run loses at most the pairs in flight), then prints one
JSON line and writes it to ``.../align_TAG/survey.json``:

* ``wall_s``, ``pairs`` (registered), ``seconds_per_pair`` (wall / pairs run in this process; 0 pairs on a full
  resume), ``timings`` (align's own stages), ``peak_rss_gb`` (``/usr/bin/time -v``'s maximum resident set of
  the align process), ``tree_peak_rss_gb`` (the largest sum over the align process and all its descendants:
  worker processes, a local Ray cluster; sampled every 2 s),
  ``children_max_rss_gb`` (``resource.getrusage(RUSAGE_CHILDREN)``: the largest of this driver's children);
* accuracy: scans within ``--max-rotation-deg`` (5) / ``--max-translation`` (2 m) of the set's exact poses in
  scan 0's frame (a scan align left unaligned counts as outside), and the same for the poses chained along the
  consecutive edges (``chained``: scan i from scan i - 1's edge, the same registrations);
* ``loop``: for ``--kind loop``, the edge between the last scans and the first ones (found by the candidate
  search, used or not) and the last scan's error, aligned and chained (the drift the loop corrects).

The machine is shared: compare times only within one run of this script.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from bufferx.geometry import invert_transform  # noqa: E402
from bufferx.io import parse_transform_text  # noqa: E402
from bufferx.tools.align.outputs import read_edges_csv, read_poses_csv  # noqa: E402


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation) of T against T_true (both T_world_scan)."""
    E = invert_transform(T_true) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(angle), float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def _score(poses: dict[int, np.ndarray], truth: list[np.ndarray], max_rot: float, max_trans: float) -> dict:
    errs = {i: _errors(T, truth[i]) for i, T in poses.items()}
    within = [i for i, (r, t) in errs.items() if r <= max_rot and t <= max_trans]
    return {"within": len(within), "of": len(truth), "aligned": len(poses),
            "outside": sorted(set(range(len(truth))) - set(within)),
            "max_rotation_deg": round(max((r for r, _ in errs.values()), default=0.0), 3),
            "max_translation": round(max((t for _, t in errs.values()), default=0.0), 3)}


def _chained(n: int, edges: dict[tuple[int, int], np.ndarray]) -> dict[int, np.ndarray]:
    """Poses from the consecutive edges alone (scan i -> i - 1), as far as the chain reaches."""
    poses = {0: np.eye(4)}
    for i in range(1, n):
        if (i, i - 1) not in edges:
            break
        poses[i] = poses[i - 1] @ edges[(i, i - 1)]
    return poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, required=True)
    ap.add_argument("--kind", default="street")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--preset", default="lite")
    ap.add_argument("--sequence", action="store_true")
    ap.add_argument("--refine", default=None, help="icp: GICP on every used edge, then the graph again")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--ray", default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "align_survey")
    ap.add_argument("--tag", default=None, help="name of the alignment folder (default from the options)")
    ap.add_argument("--max-rotation-deg", type=float, default=5.0)
    ap.add_argument("--max-translation", type=float, default=2.0)
    ap.add_argument("--fresh", action="store_true", help="delete the alignment folder first (no resume)")
    args = ap.parse_args()

    bufferx = shutil.which("bufferx") or str(Path(sys.executable).with_name("bufferx"))
    set_dir = args.out / f"{args.kind}{args.n}_s{args.seed}"
    if not (set_dir / "poses.csv").exists():
        subprocess.run([bufferx, "synth-set", "--out", str(set_dir), "--n", str(args.n), "--kind", args.kind,
                        "--seed", str(args.seed)], check=True)
    tag = args.tag or "_".join([args.preset] + (["seq"] if args.sequence else [])
                               + ([args.refine] if args.refine else [])
                               + ([f"w{args.workers}"] if args.workers else []) + (["ray"] if args.ray else []))
    out = set_dir / f"align_{tag}"
    if args.fresh and out.exists():
        shutil.rmtree(out)
    scans = sorted(str(p) for p in (set_dir / "clouds").glob("scan_*.ply"))
    command = [bufferx, "align", *scans, "--preset", args.preset, "--out", str(out), "--json", "--no-progress"]
    if args.sequence:
        command.append("--sequence")
    if args.refine:
        command += ["--refine", args.refine]
    if args.workers:
        command += ["--workers", str(args.workers)]
    if args.ray:
        command += ["--ray", args.ray]
    timed = (["/usr/bin/time", "-v"] if Path("/usr/bin/time").exists() else []) + command
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(out / "align_stderr.log", "w") as stderr, open(out / "align_stdout.log", "w") as stdout:
        child = subprocess.Popen(timed, stdout=stdout, stderr=stderr, text=True)
        tree_peak = _sample_tree_rss(child)
    wall = time.perf_counter() - start
    proc = SimpleNamespace(returncode=child.returncode, stdout=(out / "align_stdout.log").read_text(),
                           stderr=(out / "align_stderr.log").read_text())
    if proc.returncode != 0:
        sys.exit(f"align failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    peak = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)

    truth_by_name = {Path(k).name: v for k, v in read_poses_csv(set_dir / "poses.csv").items()}
    names = [Path(s).name for s in scans]
    truth = [truth_by_name[n] for n in names]
    found = {names.index(Path(k).name): v for k, v in read_poses_csv(out / "poses.csv").items()}
    # the world is the reference scan's frame (scan 0 by default): the ground truth is in scan 0's frame too
    rows = read_edges_csv(out / "edges.csv")
    index = {Path(s).name: k for k, s in enumerate(scans)}
    edges = {(index[Path(r["source"]).name], index[Path(r["target"]).name]):
             parse_transform_text(r["T_target_source"], "edges.csv")
             for r in rows if r.get("T_target_source") and r.get("status", "ok") == "ok"}
    chained = _chained(len(scans), edges)
    report = {
        "set": set_dir.name, "tag": tag, "command": " ".join(["bufferx", "align", f"{set_dir}/clouds/*.ply",
                                                               *command[len(scans) + 2:]]),
        "wall_s": round(wall, 1), "pairs": summary["registrations"]["pairs"],
        "ran": summary["registrations"]["ran"], "resumed": summary["registrations"]["resumed"],
        "seconds_per_pair": round(wall / summary["registrations"]["ran"], 2) if summary["registrations"]["ran"] else 0,
        "timings": summary["timings"],
        "peak_rss_gb": round(int(peak.group(1)) / 1e6, 3) if peak else None,
        "children_max_rss_gb": round(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6, 3),
        "tree_peak_rss_gb": round(tree_peak / 1e9, 3),
        "edges_used": summary["edges"]["used"], "edges_total": summary["edges"]["total"],
        "accuracy": _score(found, truth, args.max_rotation_deg, args.max_translation),
        "chained": _score(chained, truth, args.max_rotation_deg, args.max_translation),
        "feature_cache": summary.get("feature_cache"), "sequence": summary.get("sequence"),
        "cpu": _cpu(), "load_avg": [round(v, 2) for v in os.getloadavg()],
    }
    if args.kind == "loop":
        report["loop"] = _loop_report(rows, index, len(scans), found, chained, truth)
    (out / "survey.json").write_text(json.dumps(report, indent=1))
    print(json.dumps(report))


def _loop_report(rows, index, n, found, chained, truth) -> dict:
    """The edges that close the loop (between the first and the last quarter of the scans) and the drift."""
    quarter = max(1, n // 4)
    closing = [{"source": Path(r["source"]).name, "target": Path(r["target"]).name, "used": r.get("used") == "1",
                "confidence": float(r.get("confidence") or 0), "reason": r.get("reason", "")}
               for r in rows if index[Path(r["source"]).name] >= n - quarter and index[Path(r["target"]).name] < quarter]
    last = n - 1
    return {"closing_edges": closing, "closing_used": sum(c["used"] for c in closing),
            "last_scan_error_aligned": _errors(found[last], truth[last]) if last in found else None,
            "last_scan_error_chained": _errors(chained[last], truth[last]) if last in chained else None}


def _sample_tree_rss(child: subprocess.Popen, every: float = 2.0) -> int:
    """Wait for ``child``; the largest sum of resident memory (bytes) of it and all its descendants (worker
    processes, a local Ray cluster's raylet and actors), sampled every ``every`` seconds."""
    try:
        import psutil
    except ImportError:
        child.wait()
        return 0
    peak = 0
    root = psutil.Process(child.pid)
    while child.poll() is None:
        total = 0
        try:
            for proc in [root, *root.children(recursive=True)]:
                try:
                    total += proc.memory_info().rss
                except psutil.Error:
                    pass
        except psutil.Error:
            pass
        peak = max(peak, total)
        time.sleep(every)
    return peak


def _cpu() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return re.search(r"Model name:\s*(.+)", out).group(1).strip()
    except Exception:  # noqa: BLE001 - the CPU's name is a label only
        return "unknown"


if __name__ == "__main__":
    main()
