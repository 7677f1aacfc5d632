"""Reliability (issue 6): every input ends in a result or one clear error, a seed fixes the pose, nothing is lost.

The property tests run the real pipeline with a cheap stand-in for the two networks
(``IdentityOracle``: a keypoint's descriptor is its own position, so matching pairs up
points that coincide, and every equivariant map is the same, so every yaw is 0), one
scale and 16 keypoints: a registration then takes well under a second. The few runs with
the shipped weights go through the CLI in subprocesses and are marked slow.
"""
from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bufferx import BufferXConfig, get_preset
from bufferx.tools.cli import main as cli_main
from bufferx.errors import BufferXError, PointCloudError
from bufferx.geometry import make_transform, random_rotation, transform_errors, transform_points
from bufferx.inputs import as_points
from bufferx.io import read_points, read_transform, write_points
from bufferx.nn.encoders import CorrelationYaw
from bufferx.pipeline import BufferX
from oracles import FAST_CONFIG, IdentityOracle
from scenes import box_scene

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT / ".." / "shared" / "data"
REAL_PAIR = "rgbd_3dm_redkitchen_1_to_0"  # 3DMatch fragments: the lite preset registers them to ~0.4 deg
UTM_SHIFT = np.array([4.5e6, 5.2e6, 300.0])
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")

FUZZ = settings(max_examples=40, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --------------------------------------------------------------------------- #
# helpers
# --------------------------------------------------------------------------- #
def helpers_env(*folders: Path) -> dict[str, str]:
    """The environment of a child Python that imports the tests' helper modules (scenes, oracles) and ``folders``."""
    paths = [str(ROOT / "tests"), *map(str, folders), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


def fast_pipeline(config: BufferXConfig = FAST_CONFIG) -> BufferX:
    return BufferX(config, encoder=IdentityOracle(), yaw=CorrelationYaw())


@contextlib.contextmanager
def time_limit(seconds: float):
    """Turn a hang into a test failure (SIGALRM; the tests run in the main thread)."""

    def on_alarm(signum, frame):
        raise TimeoutError(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def assert_sane_result(result) -> None:
    """A result a caller can use as is: a rigid finite pose, a decision and, when negative, its reason."""
    T = result.T_target_source
    assert T.shape == (4, 4) and np.isfinite(T).all(), T
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert abs(np.linalg.det(R) - 1.0) < 1e-6
    assert isinstance(result.success, bool)
    assert result.success or (isinstance(result.failure_reason, str) and result.failure_reason)
    assert 0 <= result.num_inliers <= result.num_correspondences or result.num_correspondences == 0
    assert 0.0 <= result.confidence <= 1.0
    assert all(isinstance(w, str) and w for w in result.warnings)
    json.dumps(result.to_dict(), allow_nan=False)  # the CLI's --json object must be strict JSON


def run_cli_in_process(*args: str) -> tuple[int, str, str]:
    """``bufferx.tools.cli.main`` with stdout / stderr captured -> (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli_main(list(args))
    return code, out.getvalue(), err.getvalue()


def assert_one_line_error(code: int, out: str, err: str, names: str) -> None:
    lines = err.splitlines()
    assert code == 2, (code, err)
    assert len(lines) == 1 and lines[0].startswith("bufferx: error:"), err
    assert names in lines[0], lines[0]
    assert "Traceback" not in err and out == "", (err, out)


def file_fingerprint(path: Path) -> tuple[str, int, int]:
    stat = path.stat()
    return hashlib.sha256(path.read_bytes()).hexdigest(), stat.st_mtime_ns, stat.st_size


# --------------------------------------------------------------------------- #
# degenerate and extreme clouds through the API
# --------------------------------------------------------------------------- #
SHAPES = ("volume", "plane", "line", "one_point", "two_points", "duplicated", "clusters")
RELATIONS = ("independent", "identical", "rotated", "disjoint", "sparser_source")


def make_cloud(shape: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points in [-1, 1]^3 of one of ``SHAPES``."""
    if shape == "volume":
        return rng.uniform(-1, 1, (n, 3))
    if shape == "plane":
        return np.column_stack([rng.uniform(-1, 1, (n, 2)), np.zeros(n)])
    if shape == "line":
        return np.outer(rng.uniform(-1, 1, n), [1.0, 0.5, -0.25])
    if shape == "one_point":
        return np.tile(rng.uniform(-1, 1, 3), (n, 1))
    if shape == "two_points":
        return rng.uniform(-1, 1, (2, 3))[rng.integers(0, 2, n)]
    if shape == "duplicated":  # every point ten times
        return np.repeat(rng.uniform(-1, 1, (max(n // 10, 1), 3)), 10, axis=0)[:n]
    centres = rng.uniform(-1, 1, (4, 3))  # clusters: four blobs far apart relative to their size
    return centres[rng.integers(0, 4, n)] + rng.normal(0, 1e-3, (n, 3))


def make_pair(shape: str, relation: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    source = make_cloud(shape, n, rng)
    if relation == "identical":
        return source, source.copy()
    if relation == "rotated":
        return source, transform_points(make_transform(random_rotation(rng), rng.normal(0, 0.3, 3)), source)
    if relation == "disjoint":  # no overlap at all
        return source, make_cloud(shape, n, rng) + 100.0
    if relation == "sparser_source":  # mismatched densities
        return source[: max(n // 20, 1)], make_cloud(shape, n * 4, rng)
    return source, make_cloud(shape, n, rng)


CONFIGS = {
    "ransac_one_scale": FAST_CONFIG,
    "kiss_three_scales_early_exit": FAST_CONFIG.replace(
        scales=("global", "middle", "local"), solver={"name": "kiss"},
        early_exit={"enabled": True, "first_scale": "middle", "min_inliers": 10}),
}


@FUZZ
@given(shape=st.sampled_from(SHAPES), relation=st.sampled_from(RELATIONS), n=st.integers(1, 600),
       log_scale=st.floats(-4.0, 4.0), offset=st.sampled_from(["none", "utm", "1e7"]),
       nan_share=st.sampled_from([0.0, 0.1, 0.95]), config=st.sampled_from(sorted(CONFIGS)),
       seed=st.integers(0, 2**32 - 1))
def test_any_cloud_pair_ends_in_a_result_or_a_clear_error(shape, relation, n, log_scale, offset, nan_share, config,
                                                          seed):
    """Planes, lines, repeated points, 0.1 mm to 10 km extents, UTM-like frames: a result or a BufferXError."""
    rng = np.random.default_rng(seed)
    source, target = make_pair(shape, relation, n, rng)
    shift = {"none": np.zeros(3), "utm": UTM_SHIFT, "1e7": np.full(3, 1e7)}[offset]
    scale = 10.0**log_scale
    source, target = source * scale + shift, target * scale + shift
    source[rng.random(len(source)) < nan_share] = np.nan  # NaN rows: dropped, or too few points left
    try:
        with time_limit(60):
            result = fast_pipeline(CONFIGS[config]).register(source, target, seed=seed % 1000)
    except BufferXError as exc:
        assert str(exc) and "\n" not in str(exc)
        # what the input check refuses at the origin it must refuse: nothing to register
        if shape in ("line", "one_point", "two_points") and offset == "none":
            assert isinstance(exc, PointCloudError)
        return
    assert_sane_result(result)
    assert shape not in ("line", "one_point", "two_points") or offset != "none", "a degenerate cloud was accepted"


@pytest.mark.parametrize("shape", ["volume", "plane"])
def test_a_well_formed_cloud_always_gives_a_result(shape):
    """The counterpart of the above: ordinary clouds are never refused, at any scale or offset."""
    rng = np.random.default_rng(5)
    for log_scale in (-4, 0, 4):
        for shift in (np.zeros(3), UTM_SHIFT):
            source, target = make_pair(shape, "rotated", 400, rng)
            result = fast_pipeline().register(source * 10.0**log_scale + shift, target * 10.0**log_scale + shift)
            assert_sane_result(result)


@pytest.mark.parametrize("solver", ["ransac", "kiss"])
def test_identical_clouds_with_every_residual_zero_register_to_the_identity(solver):
    """100 points and 100 keypoints: both clouds keep every point, so every match is exact (zero residuals)."""
    cloud = np.random.default_rng(1).uniform(-1, 1, (100, 3))
    config = FAST_CONFIG.replace(keypoints={"num_keypoints": 100}, solver={"name": solver})
    result = fast_pipeline(config).register(cloud, cloud.copy())
    assert_sane_result(result)
    rte, rre = transform_errors(result.T_target_source, np.eye(4))
    assert rte < 1e-9 and rre < 1e-3 and result.success  # rre: arccos of a trace near 3 resolves ~1e-6 deg


def test_mismatched_densities_100_against_1_000_000_points():
    rng = np.random.default_rng(2)
    dense = box_scene(rng, 1_000_000)  # surfaces: the voxel grid thins them, as it does real scans
    sparse = dense[rng.choice(len(dense), 100, replace=False)]
    with time_limit(120):
        result = fast_pipeline().register(sparse, dense)
    assert_sane_result(result)
    assert result.num_points["source"] == 100 and result.num_points["target"] == 1_000_000


def test_read_only_inputs_are_accepted_and_left_alone(tmp_path):
    """Arrays the caller cannot write, and files: register copies, never writes back."""
    rng = np.random.default_rng(3)
    source = rng.uniform(-1, 1, (400, 3))
    source.setflags(write=False)
    target_path = write_points(tmp_path / "target.ply", rng.uniform(-1, 1, (400, 3)))
    os.chmod(target_path, 0o444)
    before_array, before_file = source.copy(), file_fingerprint(target_path)
    assert_sane_result(fast_pipeline().register(source, target_path))
    np.testing.assert_array_equal(source, before_array)
    assert file_fingerprint(target_path) == before_file


# --------------------------------------------------------------------------- #
# lying, truncated and garbage files
# --------------------------------------------------------------------------- #
def _ply_header(n: int, properties: str, fmt: str = "binary_little_endian") -> bytes:
    return f"ply\nformat {fmt} 1.0\nelement vertex {n}\n{properties}end_header\n".encode()


def _pcd_header(n: int, data: str, types: str = "F F F") -> bytes:
    return (f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE {types}\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"POINTS {n}\nDATA {data}\n").encode()


XYZ_FLOAT = "property float x\nproperty float y\nproperty float z\n"
XYZ_DOUBLE = "property double x\nproperty double y\nproperty double z\n"
GARBAGE = np.random.default_rng(0).integers(0, 256, 4096).astype(np.uint8).tobytes()

LYING_FILES = {
    # header promises a trillion points; a list property makes every item's size unknown
    "list_vertex_lies.ply": _ply_header(10**12, "property float x\nproperty list uchar float tags\n"
                                                "property float y\nproperty float z\n") + bytes(100),
    "ascii_lies.ply": _ply_header(1000, XYZ_FLOAT, "ascii") + b"1 2 3\n4 5 6\n",
    "wrong_type.ply": _ply_header(50, "property float x\nproperty float y\nproperty string z\n") + bytes(600),
    "huge_values.ply": _ply_header(100, XYZ_DOUBLE) + np.linspace(-1e200, 1e200, 300).tobytes(),  # finite, absurd
    "garbage.ply": b"ply\n" + GARBAGE,
    "binary_lies.pcd": _pcd_header(10**12, "binary") + bytes(120),
    "ascii_lies.pcd": _pcd_header(1000, "ascii") + b"1 2 3\n",
    "compressed_lies.pcd": _pcd_header(100, "binary_compressed") + struct.pack("<II", 4, 12) + b"\x03abcd",
    "wrong_type.pcd": _pcd_header(10, "binary", types="Q F F") + bytes(120),
    "garbage.pcd": GARBAGE,
    "garbled_header.npy": b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, 'shape': (10, 3" + bytes(40),
    "garbage.npz": b"PK\x03\x04" + GARBAGE,
    "garbage.xyz": GARBAGE,
    "odd_size.bin": bytes(100),
    "garbage.e57": b"ASTM-E57" + bytes(4000),  # libE57's message carries a multi-line debug dump
    "two_points.xyz": b"0 0 0\n1 1 1\n",
    "two_distinct_points_repeated.xyz": b"0 0 0\n1 2 3\n" * 50,
}


@pytest.mark.parametrize("name", sorted(LYING_FILES))
def test_lying_or_garbage_file_exits_2_with_one_line(tmp_path, name):
    if name.endswith(".e57"):
        pytest.importorskip("pye57")
    bad = tmp_path / name
    bad.write_bytes(LYING_FILES[name])
    good = write_points(tmp_path / "good.ply", np.random.default_rng(0).uniform(-1, 1, (500, 3)))
    with time_limit(60):
        assert_one_line_error(*run_cli_in_process("register", str(bad), str(good), "--json"), names=name)
        assert_one_line_error(*run_cli_in_process("register", str(good), str(bad)), names=name)


def test_a_file_behind_a_folder_we_may_not_enter_is_one_line(tmp_path, monkeypatch):
    """Path.exists raises PermissionError (not False) there; the tests run as root, so it is simulated."""
    good = write_points(tmp_path / "good.ply", np.random.default_rng(0).uniform(-1, 1, (500, 3)))

    def forbidden(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "exists", forbidden)
    assert_one_line_error(*run_cli_in_process("register", "locked/source.ply", str(good)), names="Permission denied")


@pytest.mark.parametrize("value, problem", [(1e300, r"coordinates reach 1e\+300, beyond the 1e\+15"),
                                            (np.inf, "finite points remain")])
def test_in_memory_clouds_with_absurd_coordinates_are_refused(value, problem):
    cloud = np.random.default_rng(0).uniform(-1, 1, (300, 3))
    cloud[:, 0] *= value  # every row: nothing sane is left to register
    with pytest.raises(PointCloudError, match=problem):
        fast_pipeline().register(cloud, np.random.default_rng(1).uniform(-1, 1, (300, 3)))


@pytest.mark.parametrize("strict, expected_code", [(True, 1), (False, 0)])
def test_strict_exits_1_exactly_when_the_registration_is_unsuccessful(tmp_path, monkeypatch, strict, expected_code):
    import bufferx.api
    from bufferx.result import RegistrationResult

    def unsuccessful(source, target, **kwargs):
        return RegistrationResult(T_target_source=np.eye(4), success=False, num_inliers=2, inlier_ratio=0.1,
                                  num_correspondences=20, voxel_size=0.05, radii={}, mode="lrf", scales_used=(),
                                  solver="kiss", timings={"total": 0.1}, failure_reason="only 2 inliers")

    monkeypatch.setattr(bufferx.api, "register", unsuccessful)
    cloud = write_points(tmp_path / "cloud.ply", np.random.default_rng(0).uniform(-1, 1, (100, 3)))
    code, out, err = run_cli_in_process("register", str(cloud), str(cloud), "--json", *(["--strict"] if strict else []))
    assert code == expected_code, err
    assert json.loads(out)["success"] is False and json.loads(out)["failure_reason"] == "only 2 inliers"


def _seed_files(folder: Path) -> dict[str, bytes]:
    """Valid files of every format the fuzzer then breaks: name -> bytes."""
    points = np.random.default_rng(7).uniform(-1, 1, (60, 3))
    files = {}
    for name, dtype in (("f.ply", "float32"), ("d.ply", "float64"), ("f.pcd", "float32"), ("d.npy", "float64"),
                        ("t.xyz", "float64")):
        files[name] = write_points(folder / name, points, dtype=dtype).read_bytes()
    ascii_ply = _ply_header(60, XYZ_FLOAT, "ascii") + "".join(f"{x} {y} {z}\n" for x, y, z in points).encode()
    files["a.ply"] = ascii_ply
    files["a.pcd"] = _pcd_header(60, "ascii") + "".join(f"{x} {y} {z}\n" for x, y, z in points).encode()
    raw = points.astype("<f4").T.tobytes()  # binary_compressed holds one block per field; literal runs only
    literals = b"".join(bytes([len(raw[k:k + 32]) - 1]) + raw[k:k + 32] for k in range(0, len(raw), 32))
    files["c.pcd"] = _pcd_header(60, "binary_compressed") + struct.pack("<II", len(literals), len(raw)) + literals
    files["k.bin"] = np.column_stack([points, np.ones(60)]).astype("<f4").tobytes()
    return files


@pytest.fixture(scope="module")
def seed_files(tmp_path_factory) -> dict[str, bytes]:
    return _seed_files(tmp_path_factory.mktemp("seeds"))


HEADER_LIES = (b"0", b"-1", b"3", b"59", b"61", b"1000000000000", b"4294967297", b"1e3", b"abc", b"")
WORD_SWAPS = ((b"float", b"double"), (b"float", b"uchar"), (b"binary_little_endian", b"binary_big_endian"),
              (b"binary_little_endian", b"ascii"), (b"ascii", b"binary"), (b"DATA binary", b"DATA ascii"),
              (b"F F F", b"I I I"), (b"F F F", b"U F F"), (b"SIZE 4 4 4", b"SIZE 8 8 8"), (b"x", b"q"),
              (b"end_header", b"end_headr"), (b"\n", b"\r\n"))
MUTATION = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
    st.tuples(st.just("set_byte"), st.floats(0.0, 1.0), st.integers(0, 255)),
    st.tuples(st.just("set_header_byte"), st.integers(0, 200), st.integers(0, 255)),
    st.tuples(st.just("insert"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=24)),
    st.tuples(st.just("delete"), st.floats(0.0, 1.0), st.integers(1, 64)),
    st.tuples(st.just("header_number"), st.sampled_from([b"vertex ", b"POINTS ", b"WIDTH ", b"COUNT "]),
              st.sampled_from(HEADER_LIES)),
    st.tuples(st.just("swap_word"), st.sampled_from(WORD_SWAPS)),
)


def mutate(data: bytes, mutations) -> bytes:
    for kind, *args in mutations:
        at = lambda fraction: int(fraction * len(data))  # noqa: E731 - a position inside the current bytes
        if kind == "truncate":
            data = data[: at(args[0])]
        elif kind in ("set_byte", "set_header_byte") and data:
            index = at(args[0]) if kind == "set_byte" else args[0]
            index = min(index, len(data) - 1)
            data = data[:index] + bytes([args[1]]) + data[index + 1 :]
        elif kind == "insert":
            data = data[: at(args[0])] + args[1] + data[at(args[0]) :]
        elif kind == "delete":
            data = data[: at(args[0])] + data[at(args[0]) + args[1] :]
        elif kind == "header_number" and args[0] in data:
            start = data.index(args[0]) + len(args[0])
            end = data.find(b"\n", start)
            data = data[:start] + args[1] + (data[end:] if end >= 0 else b"")
        elif kind == "swap_word":
            data = data.replace(args[0][0], args[0][1], 1)
    return data


@settings(FUZZ, max_examples=200)  # a few milliseconds each
@given(data=st.data())
def test_broken_files_give_points_or_one_clear_error(seed_files, tmp_path_factory, data):
    """Truncated, lying, byte-flipped files: (N, 3) float64 points or a one-line BufferXError, fast."""
    name = data.draw(st.sampled_from(sorted(seed_files)))
    broken = mutate(seed_files[name], data.draw(st.lists(MUTATION, min_size=1, max_size=4)))
    path = tmp_path_factory.mktemp("fuzz") / name
    path.write_bytes(broken)
    try:
        with time_limit(20):
            points = read_points(path)
            cloud = as_points(path, name="source")
    except BufferXError as exc:
        message = str(exc)
        assert str(path) in message and "\n" not in message, message
        return
    assert points.ndim == 2 and points.shape[1] == 3 and points.dtype == np.float64 and len(points) > 0
    assert np.isfinite(cloud.points).all() and len(cloud.points) >= 30


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_broken_files_through_the_cli_exit_0_or_2_with_one_line(seed_files, tmp_path_factory, data):
    """``bufferx inspect`` (input checks and bootstrap, no networks) on broken files."""
    name = data.draw(st.sampled_from(sorted(seed_files)))
    broken = mutate(seed_files[name], data.draw(st.lists(MUTATION, min_size=1, max_size=3)))
    path = tmp_path_factory.mktemp("fuzz_cli") / name
    path.write_bytes(broken)
    with time_limit(30):
        code, out, err = run_cli_in_process("inspect", str(path), "--json")
    if code == 0:
        report = json.loads(out)
        assert report["voxel_size"] > 0 and np.isfinite(report["voxel_size"])
    else:
        assert_one_line_error(code, out, err, names=name)


# --------------------------------------------------------------------------- #
# ten million points: a capped, memory-bounded result, not a crash
# --------------------------------------------------------------------------- #
PEAK_MEMORY_SCRIPT = textwrap.dedent("""
    import json, resource
    import numpy as np, torch
    from oracles import FAST_CONFIG, IdentityOracle
    from bufferx.nn.encoders import CorrelationYaw
    from bufferx.pipeline import BufferX
    from scenes import box_scene

    target = box_scene(np.random.default_rng(1), 20_000)
    result = BufferX(FAST_CONFIG, encoder=IdentityOracle(), yaw=CorrelationYaw()).register({big!r}, target)
    print(json.dumps({{"peak_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                      "warnings": result.warnings, "num_points": result.num_points,
                      "finite": bool(np.isfinite(result.T_target_source).all())}}))
""")


@pytest.mark.slow
def test_ten_million_points_are_capped_with_a_warning_and_bounded_memory(tmp_path):
    big = write_points(tmp_path / "big.ply", box_scene(np.random.default_rng(0), 10_000_000).astype(np.float32))
    script = PEAK_MEMORY_SCRIPT.format(big=str(big))
    proc = subprocess.run([sys.executable, "-c", script], env=helpers_env(), capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"peak memory {report['peak_bytes'] / 2**30:.2f} GiB for 10,000,000 points")
    assert report["peak_bytes"] < 4 * 2**30
    assert report["num_points"]["source"] == 10_000_000 and report["finite"]
    assert any("kept 2,000,000 of 10,000,000" in w for w in report["warnings"])


# --------------------------------------------------------------------------- #
# the "shown by" with the shipped weights (one subprocess per registration)
# --------------------------------------------------------------------------- #
def _ground_truth(case_id: str) -> tuple[dict[str, str], np.ndarray]:
    with open(SHARED / "pairs.csv", newline="") as handle:
        row = next(r for r in csv.DictReader(handle) if r["case_id"] == case_id)
    return row, np.array([float(v) for v in row["T_target_source"].split()]).reshape(4, 4)


class RealPairRuns:
    """CLI registrations of one real pair, each run once and kept for every test that needs it.

    The source is written with five NaN rows added (they must be dropped with a warning);
    the shifted copies add a UTM-like offset to both clouds (float64 PLY: float32 cannot hold it).
    The lite preset keeps each run to seconds; num_threads and the BLAS thread variables pin
    the thread count.
    """

    def __init__(self, folder: Path):
        self.folder = folder
        row, self.T_gt = _ground_truth(REAL_PAIR)
        self.success_rte, self.success_rre = float(row["success_rte"]), float(row["success_rre_deg"])
        source = read_points(SHARED / row["source"])
        self.target = (SHARED / row["target"]).resolve()
        nan_rows = np.full((5, 3), np.nan)
        with_nan = np.concatenate([source[:100], nan_rows, source[100:]])
        self.source = write_points(folder / "source_with_nan.ply", with_nan, dtype=np.float64)
        self.source_shifted = write_points(folder / "source_utm.ply", with_nan + UTM_SHIFT, dtype=np.float64)
        self.target_shifted = write_points(folder / "target_utm.ply", read_points(self.target) + UTM_SHIFT,
                                           dtype=np.float64)
        target_points = read_points(self.target)
        noise = np.random.default_rng(0).uniform(target_points.min(0), target_points.max(0), (20_000, 3))
        self.noise = write_points(folder / "noise.ply", noise)
        self.inputs = [self.source, self.target, self.source_shifted, self.target_shifted, self.noise]
        self.fingerprints = {p: file_fingerprint(p) for p in self.inputs}
        self._done: dict[str, tuple[subprocess.CompletedProcess, dict]] = {}

    def config_file(self, threads: int) -> Path:
        path = self.folder / f"lite_{threads}_threads.json"
        if not path.exists():
            cfg = get_preset("lite").replace(network={"num_threads": threads})
            path.write_text(cfg.to_json())
        return path

    def run(self, key: str, source: Path, target: Path, *, threads: int = 2, extra: tuple[str, ...] = ()):
        """-> (completed process, its JSON result); ``key`` names the run for reuse."""
        if key not in self._done:
            env = {**os.environ, **{var: str(threads) for var in THREAD_ENV_VARS}}
            args = ["register", str(source), str(target), "--json", "--seed", "7",
                    "--config", str(self.config_file(threads)), "-o", str(self.folder / f"{key}.txt"), *extra]
            proc = subprocess.run([sys.executable, "-m", "bufferx.tools.cli", *args], capture_output=True, text=True,
                                  timeout=900, env=env, cwd=self.folder)
            assert proc.returncode in (0, 1), proc.stderr[-3000:]
            self._done[key] = (proc, json.loads(proc.stdout))
        return self._done[key]

    def centred(self):
        return self.run("centred", self.source, self.target)


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory) -> RealPairRuns:
    if not (SHARED / "pairs.csv").is_file():
        pytest.skip("shared data absent")
    return RealPairRuns(tmp_path_factory.mktemp("real_pair"))


@pytest.mark.slow
def test_two_cli_runs_with_seed_7_print_the_same_transform(real_runs):
    proc_a, first = real_runs.centred()
    proc_b, second = real_runs.run("centred_again", real_runs.source, real_runs.target)
    assert first["T_target_source"] == second["T_target_source"]  # JSON floats round-trip: bit-identical
    T_a, T_b = read_transform(real_runs.folder / "centred.txt"), read_transform(real_runs.folder / "centred_again.txt")
    np.testing.assert_array_equal(T_a, T_b)
    np.testing.assert_array_equal(T_a, np.array(first["T_target_source"]))
    # the NaN rows were dropped with a warning, and the pose is right
    assert any("dropped 5 of" in w and "NaN" in w for w in first["warnings"]), first["warnings"]
    assert first["success"], first
    rte, rre = transform_errors(T_a, real_runs.T_gt)
    assert rte < real_runs.success_rte and rre < real_runs.success_rre, (rte, rre)


@pytest.mark.slow
def test_one_thread_against_two_changes_the_pose_at_most_within_tolerance(real_runs):
    """Thread counts may change float sums in the networks (and so flip a match); the pose stays put."""
    _, two = real_runs.centred()
    _, one = real_runs.run("one_thread", real_runs.source, real_runs.target, threads=1)
    T_one, T_two = np.array(one["T_target_source"]), np.array(two["T_target_source"])
    rte, rre = transform_errors(T_one, T_two)
    print(f"1 vs 2 threads: bit-identical {np.array_equal(T_one, T_two)}, RTE {rte:.2e} m, RRE {rre:.2e} deg")
    assert rte < 0.05 and rre < 1.0
    assert one["success"] == two["success"]


@pytest.mark.slow
def test_utm_offset_changes_the_relative_motion_by_under_5_cm_and_1_degree(real_runs):
    _, centred = real_runs.centred()
    _, shifted = real_runs.run("utm", real_runs.source_shifted, real_runs.target_shifted)
    # the pose between the shifted frames, brought back: S^-1 T S with S the shift
    S = make_transform(np.eye(3), UTM_SHIFT)
    T_back = np.linalg.inv(S) @ np.array(shifted["T_target_source"]) @ S
    rte, rre = transform_errors(T_back, np.array(centred["T_target_source"]))
    assert rte < 0.05 and rre < 1.0, (rte, rre)
    assert shifted["success"]


@pytest.mark.slow
def test_random_noise_against_a_real_scan_is_flagged_unsuccessful(real_runs):
    proc, result = real_runs.run("noise", real_runs.noise, real_runs.target, extra=("--strict",))
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert result["success"] is False and result["failure_reason"], result


@pytest.mark.slow
def test_registering_files_never_modifies_them(real_runs):
    real_runs.centred()
    real_runs.run("utm", real_runs.source_shifted, real_runs.target_shifted)
    for path, before in real_runs.fingerprints.items():
        assert file_fingerprint(path) == before, path


# --------------------------------------------------------------------------- #
# nothing lost: atomic writes, resumable benchmark
# --------------------------------------------------------------------------- #
# Calls that create or replace a file by path, and serialisers that may be handed a path.
PATH_WRITES = re.compile(r"\.write_text\(|\.write_bytes\(|mkstemp\(|os\.replace\(|\btmp\w*\.replace\("
                         r"|\bopen\([^)]*['\"][wax]|\.open\(\s*['\"][wax]")
SERIALISERS = re.compile(r"\b(savefig|torch\.save|np\.save|np\.savetxt|np\.savez\w*|json\.dump|\.to_csv)\(")
# (file, text of the line) allowed to write outside bufferx.io.atomic_write, and why
WRITE_EXCEPTIONS = {
    ("datasets/results_csv.py", 'file.open("a"'): "append-only journal (the benchmark's results.csv and "
                                                 "details.jsonl), rewritten atomically at the start and the end",
    ("training/calibration.py", 'path.open("a"'): "append-only journal (bufferx calibrate's records.jsonl, synced "
                                                  "per case; a line cut by a crash is skipped when read)",
    ("tools/outputs.py", "os.replace(staging, final)"): "moves files already written by atomic_write into place "
                                                        "together (a command's outputs: all or none)",
}


def test_every_file_writer_goes_through_the_one_atomic_helper():
    """A static audit: outside io.atomic_write itself, no code writes a file by path."""
    package = ROOT / "src" / "bufferx"
    offenders = []
    for path in sorted(package.rglob("*.py")):
        relative = path.relative_to(package).as_posix()
        allowed_lines = _atomic_write_lines(path) if relative == "io/atomic.py" else range(0)
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            code = line.split("#", 1)[0]
            writes_by_path = PATH_WRITES.search(code) or (
                SERIALISERS.search(code) and not re.search(r"\b(atomic_write|handle|buffer)\b", code))
            excepted = number in allowed_lines or any(f == relative and text in code for f, text in WRITE_EXCEPTIONS)
            if writes_by_path and not excepted:
                offenders.append(f"{relative}:{number}: {line.strip()}")
    assert not offenders, "writes that bypass bufferx.io.atomic_write:\n" + "\n".join(offenders)


def _atomic_write_lines(io_path: Path) -> range:
    """Line numbers of io.atomic_write, docstring included (the one place allowed to write by path)."""
    lines = io_path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines, start=1) if line.startswith("def atomic_write("))
    end = next(i for i, line in enumerate(lines[start:], start=start + 1) if line and not line[0].isspace())
    return range(start, end)


def _interrupt_before_the_rename(monkeypatch):
    """Make the next fsync raise KeyboardInterrupt: the bytes are written, the rename has not happened."""

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)


def _writers(tmp_path):
    """name -> (path, function writing new content there) for each kind of file bufferx writes."""
    from bufferx.bench.report import summarize, write_outputs
    from bufferx.io import atomic_write, write_transform
    from bufferx.nn.costnet import CostNet
    from bufferx.nn.spinnet import MiniSpinNet
    from bufferx.nn.weights import save_networks
    from bufferx.tools.viewer import write_registration_viewer
    from bufferx.tools.viz import plot_registration

    cloud = np.random.default_rng(0).uniform(-1, 1, (200, 3))
    summary_paths = {k: tmp_path / f"bench.{k}" for k in ("summary_json", "summary_md", "plot_success", "plot_time")}
    empty_summary = summarize([], [], skipped={}, peer_voxel=None)
    return {
        "points": (tmp_path / "cloud.ply", lambda p: write_points(p, np.ones((5, 3)) * 2)),
        "transform": (tmp_path / "T.txt", lambda p: write_transform(p, np.eye(4) * 1.0)),
        "text": (tmp_path / "note.json", lambda p: atomic_write(p, "{\"new\": 1}")),
        "weights": (tmp_path / "weights.pt", lambda p: save_networks(p, MiniSpinNet(), CostNet())),
        "bench_summary": (summary_paths["summary_json"], lambda p: write_outputs(empty_summary, summary_paths)),
        "picture": (tmp_path / "plot.png", lambda p: plot_registration(p, cloud, cloud, np.eye(4))),
        "viewer": (tmp_path / "viewer.html", lambda p: write_registration_viewer(p, cloud, cloud, np.eye(4))),
    }


@pytest.mark.parametrize("kind", ["points", "transform", "text", "weights", "bench_summary", "picture", "viewer"])
def test_a_write_interrupted_before_the_rename_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch, kind):
    path, write = _writers(tmp_path)[kind]
    path.write_bytes(b"old content")
    _interrupt_before_the_rename(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        write(path)
    monkeypatch.undo()
    assert path.read_bytes() == b"old content"
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


BENCH_SCRIPT = textwrap.dedent("""
    import numpy as np
    from scenes import ListDataset, box_scene
    from bufferx.bench import Pair, run_benchmark
    from rich.console import Console
    import io

    pairs = []
    for k in range(4):
        cloud = box_scene(np.random.default_rng(k), 200)
        pairs.append(Pair(f"case{{k}}", "synthetic", cloud, cloud + 0.1, np.eye(4), (0.3, 15.0), {{}}))
    run_benchmark(ListDataset(pairs), ["logged-sleeper"], {out!r}, workers={workers}, plugins=["bench_sleeper"],
                  console=Console(file=io.StringIO()))
""")

SLEEPER_PLUGIN = textwrap.dedent("""
    import os, time
    import numpy as np
    from bufferx.bench.methods import Method, MethodOutput, register_method

    @register_method("logged-sleeper")
    class LoggedSleeper(Method):
        '''Logs each pair it starts, then takes a while: a run can be killed between pairs.'''

        def run(self, source, target, *, voxel_size, seed):
            with open(os.environ["SLEEPER_LOG"], "a") as log:
                log.write(f"{{len(source)}} {{float(source[0, 0])!r}}\\n")
            time.sleep({seconds})
            return MethodOutput(np.eye(4), 1, {{}})
""")


def _csv_rows(path: Path) -> list[dict[str, str]]:
    from bufferx.bench.runner import read_results_csv

    return read_results_csv(path)


@pytest.mark.parametrize("signal_name, workers", [("SIGKILL", 0), pytest.param("SIGINT", 1, marks=pytest.mark.slow)])
def test_benchmark_killed_midway_resumes_without_redoing_finished_pairs(tmp_path, signal_name, workers):
    (tmp_path / "bench_sleeper.py").write_text(SLEEPER_PLUGIN.format(seconds=0.6))  # >> the 0.1 s poll below
    out, log = tmp_path / "results", tmp_path / "calls.log"
    script = BENCH_SCRIPT.format(out=str(out), workers=workers)
    env = {**helpers_env(tmp_path), "SLEEPER_LOG": str(log)}  # tmp_path: the plugin
    # SIGINT as a user's Ctrl-C delivers it, also when this suite runs as a background job (which ignores it)
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 300
    while not _csv_rows(out / "results.csv") and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    proc.send_signal(getattr(signal, signal_name))
    proc.communicate(timeout=120)
    finished = _csv_rows(out / "results.csv")
    assert 1 <= len(finished) < 4, (finished, proc.returncode)
    details_before = {json.loads(line)["case_id"]: line for line in (out / "details.jsonl").read_text().splitlines()
                      if line.strip()}
    calls_before = len(log.read_text().splitlines())

    rerun = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    rows = _csv_rows(out / "results.csv")
    assert [r["case_id"] for r in rows] == [f"case{k}" for k in range(4)]
    assert rows[: len(finished)] == finished  # finished rows kept as they were
    assert len(log.read_text().splitlines()) - calls_before == 4 - len(finished)  # and not redone
    details = {json.loads(line)["case_id"]: line for line in (out / "details.jsonl").read_text().splitlines()}
    assert set(details) == {f"case{k}" for k in range(4)}
    for row in finished:
        assert details[row["case_id"]] == details_before[row["case_id"]]
