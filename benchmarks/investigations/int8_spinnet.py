"""Mini-SpinNet with its convolutions in int8 (ONNX Runtime static quantisation): speed, fidelity, registrations.

    python benchmarks/investigations/int8_spinnet.py --out runs/int8                        # build, time, fidelity
    python benchmarks/investigations/int8_spinnet.py --out runs/int8 \
        --register runs/moved/seed0/pairs.csv --register runs/synth_test/pairs.csv          # + the default preset with it

Needs onnx and onnxruntime's quantisation tools (``pip install onnx``). Builds ``OUT/spinnet_int8.onnx`` from the
shipped ``weights/spinnet.onnx``: unsigned 8-bit activations, per-channel 8-bit weights, the first convolution
and the last three (the equivariant map, the attention pool) left float32, activation ranges from the 99.99th
percentile of the point features that the float32 encoder sees on simulated pairs of a training seed (every scale,
no early exit; never a test set). Then:

- speed: one batch of 128 patches through the float32 and the int8 session, interleaved, 2 threads, median;
- fidelity on the patches of the first ``--register`` CSV's first pair (evaluation only): descriptor cosine to
  the float32 model's, and the share of the float32 model's mutual nearest-neighbour matches the int8 one finds;
- with ``--register``: ``benchmarks/pose_snapshot.py``'s record of the default preset with the int8 file in
  place of the shipped one (``OUT/snapshot.json``; compare it with a float32 snapshot of the same CSVs).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bufferx.config import get_preset
from bufferx.datasets import PairsCsv, load_cloud
from bufferx.matching import mutual_nearest_neighbours
from bufferx.nn import onnx_runtime
from bufferx.pipeline import BufferX

CALIBRATION_SEED, CALIBRATION_PAIRS, CALIBRATION_PATCHES, PERCENTILE = 7, 6, 2048, 99.99


def recorded_features(csv: Path, pairs: int) -> list[np.ndarray]:
    """Per encoder call (one cloud at one scale, source before target), the (M, 420, 16) point features the float32
    Mini-SpinNet receives while the default preset registers the first ``pairs`` pairs of ``csv``, every scale."""
    calls: list[list[np.ndarray]] = []
    run_batch, encode = onnx_runtime.OnnxEncoder.from_point_features, onnx_runtime.OnnxEncoder.encode

    def recording_encode(self, batch):
        calls.append([])
        workers, self.threads = self.threads, 1  # one batch at a time: recorded in patch order
        try:
            return encode(self, batch)
        finally:
            self.threads = workers

    def recording_batch(self, features):
        if self.network == "spinnet":
            calls[-1].append(np.array(features, dtype=np.float32))
        return run_batch(self, features)

    config = get_preset("default").replace(network={"runtime": "onnx", "precision": "float32"},
                                           early_exit={"enabled": False, "cascade": False})
    onnx_runtime.OnnxEncoder.encode, onnx_runtime.OnnxEncoder.from_point_features = recording_encode, recording_batch
    try:
        dataset, pipeline = PairsCsv(csv), BufferX(config)
        for index in range(min(pairs, len(dataset))):
            pipeline.register(load_cloud(dataset[index].source), load_cloud(dataset[index].target))
    finally:
        onnx_runtime.OnnxEncoder.encode, onnx_runtime.OnnxEncoder.from_point_features = encode, run_batch
    return [np.concatenate(c) for c in calls if c]


def quantize(float_model: Path, out: Path, features: np.ndarray) -> list[str]:
    """``float_model`` -> ``out`` in int8 but its first and last three convolutions (-> their node names)."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Batches(CalibrationDataReader):
        def __init__(self, x: np.ndarray, size: int = 64):
            self.batches = iter([{"features": x[i : i + size]} for i in range(0, len(x), size)])

        def get_next(self):
            return next(self.batches, None)

    with tempfile.TemporaryDirectory() as folder:
        prepared = Path(folder) / "prepared.onnx"
        quant_pre_process(str(float_model), str(prepared), skip_symbolic_shape=True)
        convs = [node.name for node in onnx.load(str(prepared)).graph.node if node.op_type == "Conv"]
        kept_float = [convs[0], *convs[-3:]]
        quantize_static(str(prepared), str(out), Batches(features), quant_format=QuantFormat.QOperator,
                        op_types_to_quantize=["Conv"], nodes_to_exclude=kept_float, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QUInt8,
                        calibrate_method=CalibrationMethod.Percentile, extra_options={"CalibPercentile": PERCENTILE})
    return kept_float


def mutual_matches(a: np.ndarray, b: np.ndarray) -> set[tuple[int, int]]:
    """The pipeline's mutual nearest neighbours of descriptors a (M, 32) and b (K, 32), as a set of index pairs."""
    return set(map(tuple, mutual_nearest_neighbours(a, b).tolist()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--register", action="append", default=[], type=Path, help="pairs CSV (repeatable)")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    model = args.out / "spinnet_int8.onnx"
    with tempfile.TemporaryDirectory() as folder:
        from bufferx.synth.pairs import write_pairs

        csv = write_pairs(Path(folder), CALIBRATION_PAIRS, seed=CALIBRATION_SEED, progress=False)
        pool = np.concatenate(recorded_features(csv, CALIBRATION_PAIRS))
    calibration = pool[np.random.default_rng(CALIBRATION_SEED).permutation(len(pool))[:CALIBRATION_PATCHES]]
    kept = quantize(onnx_runtime.SHIPPED_ONNX["spinnet"], model, calibration)
    print(f"{model}: {model.stat().st_size:,} bytes; float32 convolutions: {', '.join(kept)}")

    # one batch on a two-threaded session each: the setting of the timings (the pipeline's encoders run batches
    # side by side on single-threaded runs instead, nn.onnx_runtime.OnnxEncoder)
    exact = onnx_runtime.OnnxEncoder(onnx_runtime.SHIPPED_ONNX["spinnet"], threads=1,
                                     session=onnx_runtime.make_session(onnx_runtime.SHIPPED_ONNX["spinnet"], 2))
    int8 = onnx_runtime.OnnxEncoder(model, threads=1, session=onnx_runtime.make_session(model, 2))
    batch = calibration[:128]
    times: dict[str, list[float]] = {"float32": [], "int8": []}
    for _ in range(args.repeats):
        for name, encoder in (("float32", exact), ("int8", int8)):
            start = time.perf_counter()
            encoder.from_point_features(batch)
            times[name].append(time.perf_counter() - start)
    f32, i8 = (float(np.median(times[k])) for k in ("float32", "int8"))
    print(f"128 patches, 2 threads: float32 {1e3 * f32:.1f} ms, int8 {1e3 * i8:.1f} ms ({f32 / i8:.2f}x)")

    if args.register:
        calls = recorded_features(args.register[0], 1)
        cosines, kept_matches, matches = [], 0, 0
        for source, target in zip(calls[0::2], calls[1::2]):
            (ds, _), (dt, _) = exact.from_point_features(source), exact.from_point_features(target)
            (qs, _), (qt, _) = int8.from_point_features(source), int8.from_point_features(target)
            cosines.append(np.sum(ds * qs, axis=1))
            reference = mutual_matches(ds, dt)
            kept_matches += len(reference & mutual_matches(qs, qt))
            matches += len(reference)
        cosine = np.concatenate(cosines)
        print(f"fidelity on {args.register[0]}'s first pair: descriptor cosine median {np.median(cosine):.4f}, "
              f"5th percentile {np.percentile(cosine, 5):.4f}; float32 mutual matches kept {kept_matches / matches:.3f}")
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        import pose_snapshot

        onnx_runtime.SHIPPED_ONNX["spinnet"] = model
        pose_snapshot.record([str(c) for c in args.register], ["default"], args.out / "snapshot.json", 0)


if __name__ == "__main__":
    main()
