"""The networks on ONNX Runtime (nn/onnx_runtime.py) against torch: agreement, speed, start-up.

    python scripts/export_onnx.py --out /tmp/onnx
    python benchmarks/onnx_runtime.py --onnx /tmp/onnx --json /tmp/ort_native.json
    ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 python benchmarks/onnx_runtime.py --onnx /tmp/onnx --json /tmp/ort_avx2.json
    python benchmarks/onnx_runtime.py --onnx /tmp/onnx --startup     # import + model load, fresh processes

Patches: a shared 3DMatch pair (redkitchen fragment 4 -> 0) through ``inputs.prepare_pair`` and
``bootstrap.run_bootstrap`` as the pipeline does, 1,500 keypoints at the global radius
(``feature_cache.scale_patches``), source and target.

Agreement: ORT float32 vs the torch float32 inference copies (and torch bfloat16, the "auto" precision
where bf16 is native, for scale): max |difference| of descriptors and maps, and the share of the torch
float32 path's mutual nearest-neighbour matches that the other path finds too. CostNet: scores and
yaw index on those matches.

Speed: median of ``--repeats`` of ``encode`` on the 1,500 source patches (binning + network; the
binning is the same numba kernel for both) and of the network alone on precomputed point features,
torch and ORT interleaved, at each thread count (torch.set_num_threads and numba for torch; for ORT numba and
that many single-threaded runs of the batches side by side, as ``OnnxEncoder`` runs them). ORT has no switch that caps its kernels' ISA (its
MLAS kernels pick AVX-512 / AVX2 from cpuid); the AVX2 run caps torch only.

Measured (AMD EPYC, AVX-512 + AVX512-BF16, 2 shared cores, torch 2.13.0, onnxruntime 1.32.0; 1 thread,
median of 5, seconds per 1,500 patches, network alone in brackets):

    Mini-SpinNet   torch f32 0.74 (0.65)  torch bf16 0.44 (0.34)  ORT f32 0.85 (0.75)
    compact        torch f32 0.23 (0.14)  torch bf16 0.19 (0.10)  ORT f32 0.27 (0.18)
    CostNet 1,500 pairs: torch f32 1.34, bf16 0.63, ORT f32 1.93 (1.72 with the 2D tail of the current export)
    torch capped to AVX2: Mini-SpinNet 1.35 (1.24), compact 0.31 (0.20), CostNet 2.26; ORT unchanged
    start-up: import torch 0.63 s + models 0.04 s (fresh process 1.07 s); import onnxruntime 0.06 s +
    3 sessions 0.03 s (fresh process 0.12 s, torch not loaded)
    agreement: max |ORT - torch f32| 1.1e-6 (descriptors), 2.3e-6 (maps), 427 / 427 mutual matches identical
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import bufferx  # noqa: F401  (first: it sets OMP_WAIT_POLICY=PASSIVE before torch loads OpenMP, as register does)

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data" / "clouds" / "teaser_fpfh"
SOURCE, TARGET = SHARED / "cloud_bin_4.ply", SHARED / "cloud_bin_0.ply"


def build_patches(num_keypoints: int, seed: int = 0) -> dict:
    from bufferx.bootstrap import run_bootstrap
    from bufferx.config import BufferXConfig
    from bufferx.feature_cache import FeatureSettings, scale_patches
    from bufferx.inputs import prepare_pair
    from bufferx.nn.encoders import PatchBatch

    cfg = BufferXConfig()
    rng = np.random.default_rng(seed)
    prepared = prepare_pair(str(SOURCE), str(TARGET), cfg.input, rng)
    boot = run_bootstrap(prepared.source, prepared.target, cfg.bootstrap, rng, prepared.sensor_origin)
    out = {"radius": boot.radii["global"], "mode": boot.mode}
    for role, points in (("source", boot.source_down), ("target", boot.target_down)):
        view = boot.view_point(role, prepared.sensor_origin, cfg.bootstrap)
        settings = FeatureSettings(boot.mode, tuple(float(v) for v in view), seed, num_keypoints, False,
                                   cfg.patches.points_per_patch)
        keypoints, framed = scale_patches(points, settings, "global", boot.radii["global"],
                                          region=boot.keypoint_region(role))
        out[role] = PatchBatch(framed.offsets, keypoints, framed.frames, role)
    return out


def _median_time(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def run(onnx_dir: Path, threads_list: list[int], repeats: int, num_keypoints: int, batch_size: int,
        bf16: bool = True) -> dict:
    import numba
    import torch

    from bufferx.matching import mutual_nearest_neighbours
    from bufferx.nn.compact import InferenceCompactSpinNet
    from bufferx.nn.encoders import CostNetYaw, NetworkEncoder
    from bufferx.nn.inference import InferenceCostNet, InferenceSpinNet, bf16_supported, resolve_precision
    from bufferx.nn.onnx_runtime import OnnxCostNetYaw, OnnxEncoder, make_session
    from bufferx.nn.weights import load_compact, load_networks
    from bufferx.patches import spherical_point_features_array
    from bufferx.threads import side_by_side

    cpu = torch.device("cpu")
    patches = build_patches(num_keypoints)
    networks = load_networks(None, device="cpu")
    compact = load_compact(None, device="cpu")
    report: dict = {
        "env": {k: os.environ.get(k) for k in ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "OMP_WAIT_POLICY")},
        "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "bf16_native": bf16_supported(cpu), "auto_precision": str(resolve_precision("auto", cpu)),
        "patches": {"source": len(patches["source"].offsets), "target": len(patches["target"].offsets),
                    "radius": patches["radius"], "mode": patches["mode"]},
    }
    import onnxruntime

    report["onnxruntime"] = onnxruntime.__version__
    torch_nets = {
        ("spinnet", "float32"): InferenceSpinNet(networks.spinnet, torch.float32, cpu),
        ("spinnet", "bfloat16"): InferenceSpinNet(networks.spinnet, torch.bfloat16, cpu),
        ("compact", "float32"): InferenceCompactSpinNet(compact.net, torch.float32, cpu),
        ("compact", "bfloat16"): InferenceCompactSpinNet(compact.net, torch.bfloat16, cpu),
    }
    torch_enc = {k: NetworkEncoder(v, cpu, batch_size) for k, v in torch_nets.items()}

    # ---- agreement (2 threads)
    torch.set_num_threads(max(threads_list))
    agreement = {}
    for name in ("spinnet", "compact"):
        ort_enc = OnnxEncoder(onnx_dir / f"{name}.onnx", batch_size, threads=max(threads_list))
        ref = {role: torch_enc[(name, "float32")].encode(patches[role]) for role in ("source", "target")}
        ref_pairs = mutual_nearest_neighbours(ref["source"][0], ref["target"][0])
        ref_set = {tuple(p) for p in ref_pairs.tolist()}
        entry = {"mutual_matches_torch_f32": len(ref_pairs)}
        for label, encode in (("ort_f32", ort_enc.encode), ("torch_bf16", torch_enc[(name, "bfloat16")].encode)):
            got = {role: encode(patches[role]) for role in ("source", "target")}
            pairs = mutual_nearest_neighbours(got["source"][0], got["target"][0])
            same = len(ref_set & {tuple(p) for p in pairs.tolist()})
            entry[label] = {
                "max_abs_descriptor": float(max(np.abs(got[r][0] - ref[r][0]).max() for r in got)),
                "max_abs_map": float(max(np.abs(np.asarray(got[r][1]) - ref[r][1].numpy()).max() for r in got)),
                "mutual_matches": len(pairs),
                "identical_matches": same,
                "share_of_torch_f32_matches": same / max(1, len(ref_pairs)),
            }
        agreement[name] = entry
        if name == "spinnet":
            i, j = ref_pairs[:, 0], ref_pairs[:, 1]
            eqv_s, eqv_t = ref["source"][1][i], ref["target"][1][j]
    # CostNet on the torch float32 Mini-SpinNet matches
    cost_t = InferenceCostNet(networks.costnet, torch.float32, cpu)
    cost_ort = OnnxCostNetYaw(onnx_dir / "costnet.onnx", batch_size, "circular", threads=max(threads_list))
    with torch.inference_mode():
        scores_t = torch.cat([cost_t(eqv_s[k:k + batch_size], eqv_t[k:k + batch_size])
                              for k in range(0, len(eqv_s), batch_size)]).numpy()
    scores_o = cost_ort.scores(eqv_s.numpy(), eqv_t.numpy())
    yaw_t = CostNetYaw(cost_t, cpu, batch_size, "circular").yaw_index(eqv_s, eqv_t)
    yaw_o = cost_ort.yaw_index(eqv_s.numpy(), eqv_t.numpy())
    dyaw = np.abs((yaw_o - yaw_t + 10) % 20 - 10)
    agreement["costnet"] = {"pairs": len(eqv_s), "max_abs_score": float(np.abs(scores_o - scores_t).max()),
                            "max_score": float(np.abs(scores_t).max()), "max_abs_yaw_bins": float(dyaw.max())}
    report["agreement"] = agreement

    # ---- speed
    source = patches["source"]
    speed = {}
    for threads in threads_list:
        torch.set_num_threads(threads)
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        per = {}
        for name in ("spinnet", "compact"):
            ort_enc = OnnxEncoder(onnx_dir / f"{name}.onnx", batch_size, threads=threads)
            features = spherical_point_features_array(source.offsets, *ort_enc.point_layer())
            features_t = torch.from_numpy(features)
            runs = {
                "torch_f32": torch_enc[(name, "float32")],
                "torch_bf16": torch_enc[(name, "bfloat16")],
                "ort_f32": ort_enc,
            }
            if not bf16:
                del runs["torch_bf16"]

            def network_only(label):
                if label == "ort_f32":  # as its encode runs them: the batches side by side, one thread each
                    chunks = [features[k:k + batch_size] for k in range(0, len(features), batch_size)]
                    return lambda: side_by_side(ort_enc.from_point_features, chunks, threads)
                net = torch_nets[(name, label.split("_")[1].replace("f32", "float32").replace("bf16", "bfloat16"))]

                def call():
                    with torch.inference_mode():
                        for k in range(0, len(features_t), batch_size):
                            net.from_point_features(features_t[k:k + batch_size])
                return call

            timings = {label: {"encode": [], "network": []} for label in runs}
            for label, enc in runs.items():  # warm
                enc.encode(source)
                network_only(label)()
            for _ in range(repeats):  # interleaved, so load from other processes hits all alike
                for label, enc in runs.items():
                    timings[label]["encode"] += _median_time(lambda: enc.encode(source), 1)
                    timings[label]["network"] += _median_time(network_only(label), 1)
            per[name] = {label: {k: {"median_s": statistics.median(v), "all_s": [round(x, 4) for x in v]}
                                 for k, v in t.items()} for label, t in timings.items()}
        # CostNet on the matches, scaled to 1,500 pairs
        cost_ort = OnnxCostNetYaw(onnx_dir / "costnet.onnx", batch_size, "circular", threads=threads)
        reps = int(np.ceil(num_keypoints / len(eqv_s)))
        big_s, big_t = eqv_s.repeat(reps, 1, 1, 1)[:num_keypoints], eqv_t.repeat(reps, 1, 1, 1)[:num_keypoints]
        big_s_np, big_t_np = big_s.numpy(), big_t.numpy()
        cost_runs = {
            "torch_f32": CostNetYaw(cost_t, cpu, batch_size, "circular"),
            "torch_bf16": CostNetYaw(InferenceCostNet(networks.costnet, torch.bfloat16, cpu), cpu, batch_size, "circular"),
        }
        if not bf16:
            del cost_runs["torch_bf16"]
        timings = {label: [] for label in (*cost_runs, "ort_f32")}
        for label, est in cost_runs.items():
            est.yaw_index(big_s, big_t)
        cost_ort.yaw_index(big_s_np, big_t_np)
        for _ in range(repeats):
            for label, est in cost_runs.items():
                timings[label] += _median_time(lambda: est.yaw_index(big_s, big_t), 1)
            timings["ort_f32"] += _median_time(lambda: cost_ort.yaw_index(big_s_np, big_t_np), 1)
        per["costnet_1500_pairs"] = {label: {"median_s": statistics.median(v), "all_s": [round(x, 4) for x in v]}
                                     for label, v in timings.items()}
        speed[f"{threads}_threads"] = per
    report["speed"] = speed
    return report


_STARTUP = {
    "torch": (
        "import time; t0 = time.perf_counter(); import torch; t1 = time.perf_counter();"
        "from bufferx.nn.weights import load_networks, load_compact; from bufferx.nn.inference import InferenceSpinNet, "
        "InferenceCostNet; from bufferx.nn.compact import InferenceCompactSpinNet; t2 = time.perf_counter();"
        "n = load_networks(None, device='cpu'); c = load_compact(None, device='cpu');"
        "InferenceSpinNet(n.spinnet); InferenceCostNet(n.costnet); InferenceCompactSpinNet(c.net); t3 = time.perf_counter();"
        "print(t1 - t0, t2 - t1, t3 - t2)"
    ),
    "onnxruntime": (
        "import time, sys; t0 = time.perf_counter(); import onnxruntime; t1 = time.perf_counter();"
        "import types, bufferx; pkg = types.ModuleType('bufferx.nn'); pkg.__path__ = [{nn!r}];"
        "sys.modules['bufferx.nn'] = pkg; import bufferx.nn.onnx_runtime as m; t2 = time.perf_counter();"
        "[m.make_session({dir!r} + '/' + k + '.onnx') for k in ('spinnet', 'compact', 'costnet')]; t3 = time.perf_counter();"
        "print(t1 - t0, t2 - t1, t3 - t2, 'torch' in sys.modules)"
    ),
}


def startup(onnx_dir: Path, repeats: int) -> dict:
    """Fresh processes: import, module import, model load (seconds, median of ``repeats``).

    The ORT side imports nn/onnx_runtime.py with bufferx.nn stood in by an empty package (its
    __init__ imports torch today) to show what a torch-free process pays; ``import bufferx`` and
    make_session need no torch, and the child reports whether torch got loaded.
    """
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = {}
    for name, code in _STARTUP.items():
        code = code.format(nn=str(ROOT / "src" / "bufferx" / "nn"), dir=str(onnx_dir))
        rows = []
        for _ in range(repeats):
            start = time.perf_counter()
            text = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
            wall = time.perf_counter() - start
            rows.append([*text.split(), wall])
        out[name] = {"import_s": statistics.median(float(r[0]) for r in rows),
                     "module_import_s": statistics.median(float(r[1]) for r in rows),
                     "models_s": statistics.median(float(r[2]) for r in rows),
                     "process_wall_s": statistics.median(float(r[-1]) for r in rows)}
        if name == "onnxruntime":
            out[name]["torch_loaded"] = rows[0][3]
    for name, module in (("torch", "torch"), ("onnxruntime", "onnxruntime")):
        cumulative = []
        for _ in range(repeats):
            err = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {module}"], env=env,
                                 capture_output=True, text=True, check=True).stderr
            last = [line for line in err.splitlines() if line.rstrip().endswith(f"| {module}")][-1]
            cumulative.append(int(last.split("|")[1]) / 1e6)
        out[name]["importtime_cumulative_s"] = statistics.median(cumulative)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--onnx", type=Path, default=ROOT / "src" / "bufferx" / "weights")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--keypoints", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--startup", action="store_true", help="only the start-up figures")
    parser.add_argument("--no-bf16", action="store_true", help="time no torch bfloat16 (e.g. where it is not native)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.startup:
        report = startup(args.onnx, args.repeats)
    else:
        report = run(args.onnx, args.threads, args.repeats, args.keypoints, args.batch_size, not args.no_bf16)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
