"""The shipped ONNX encoders under other session settings: graph optimisation level and batch size.

    python benchmarks/investigations/onnx_session.py [--threads 2] [--repeats 7] [--patches 1536]

For ``weights/compact.onnx`` and ``weights/spinnet.onnx`` (random point features; the time does not depend on the
values), each setting's median seconds for ``--patches`` patches, the settings interleaved within each repeat:
``graph_optimization_level`` "all" (what ``nn.onnx_runtime.make_session`` sets: ORT's blocked NCHWc layout for the
convolutions), "extended" and "basic", all at 128 patches a call; then batch sizes 16-256 at "all". Prints the
largest output difference of each level against "all" too.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import onnxruntime as ort

from bufferx.nn.onnx_runtime import SHIPPED_ONNX

LEVELS = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL, "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
          "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC}
BATCHES = (16, 32, 64, 128, 256)


def session(path, level: str, threads: int) -> ort.InferenceSession:
    options = ort.SessionOptions()  # as make_session, the level aside
    options.graph_optimization_level = LEVELS[level]
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def timed(runs: dict[str, tuple[ort.InferenceSession, int]], x: np.ndarray, repeats: int) -> dict[str, float]:
    """{setting: (session, batch)} -> {setting: median seconds for all of x}, settings interleaved."""
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, (sess, batch) in runs.items():
            start = time.perf_counter()
            for i in range(0, len(x), batch):
                sess.run(None, {"features": x[i : i + batch]})
            seconds[name].append(time.perf_counter() - start)
    return {name: float(np.median(v)) for name, v in seconds.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--patches", type=int, default=1536)
    args = parser.parse_args()
    x = np.random.default_rng(0).random((args.patches, 420, 16), dtype=np.float32)
    for network in ("compact", "spinnet"):
        sessions = {level: session(SHIPPED_ONNX[network], level, args.threads) for level in LEVELS}
        reference = sessions["all"].run(None, {"features": x[:128]})
        for level, sess in sessions.items():
            diff = max(float(np.abs(a - b).max()) for a, b in zip(reference, sess.run(None, {"features": x[:128]})))
            print(f"{network} {level}: max |difference| to 'all' {diff:.1e}")
        levels = timed({level: (sess, 128) for level, sess in sessions.items()}, x, args.repeats)
        batches = timed({f"batch {b}": (sessions["all"], b) for b in BATCHES}, x, args.repeats)
        print(f"{network}, {args.patches} patches, {args.threads} threads: "
              + ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in {**levels, **batches}.items()))


if __name__ == "__main__":
    main()
