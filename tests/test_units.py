"""Units (issue 16): the input stage's check of the clouds' scale, ``input.units``, and the CLI's ``--units``."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from bufferx.config import BufferXConfig, InputConfig
from bufferx.errors import ConfigError
from bufferx.geometry import make_transform, random_rotation, transform_errors, transform_points
from bufferx.inputs import MAX_METRE_SPACING, check_units, prepare_pair

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def room(seed: int = 0, n: int = 20_000) -> np.ndarray:
    """A 4 x 3 x 2.5 m box's floor and two walls, ~1 cm apart points: an RGB-D-like cloud in metres."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(0, 4, n), rng.uniform(0, 3, n), np.zeros(n)])
    wall = np.column_stack([rng.uniform(0, 4, n // 2), np.full(n // 2, 3.0), rng.uniform(0, 2.5, n // 2)])
    side = np.column_stack([np.zeros(n // 2), rng.uniform(0, 3, n // 2), rng.uniform(0, 2.5, n // 2)])
    return np.concatenate([floor, wall, side])


# --------------------------------------------------------------------------- #
# the check
# --------------------------------------------------------------------------- #
def test_check_units_reads_spacing_and_extent_and_ranks_the_likely_units():
    metres = check_units(room())
    assert metres.metres_plausible and metres.likely == ()
    assert 0.005 < metres.spacing < 0.03 and metres.extent == pytest.approx(np.sqrt(4**2 + 3**2 + 2.5**2), rel=1e-3)
    mm = check_units(room() * 1000)
    assert not mm.metres_plausible and mm.likely == ("mm", "cm")
    assert mm.spacing == pytest.approx(1000 * metres.spacing, rel=1e-9)  # strided, no randomness: the same points
    cm = check_units(room() * 100)
    assert cm.spacing >= MAX_METRE_SPACING and cm.likely[0] == "cm"


def test_check_units_ignores_duplicate_points():
    cloud = room(n=4000)
    doubled = np.concatenate([cloud, cloud])
    assert check_units(doubled).spacing == pytest.approx(check_units(cloud).spacing, rel=0.5)
    assert check_units(doubled).spacing > 0


# --------------------------------------------------------------------------- #
# prepare_pair with input.units
# --------------------------------------------------------------------------- #
def test_metre_clouds_are_prepared_exactly_as_before():
    source, target = room(0), room(1) + [0.3, -0.2, 0.0]
    rng = np.random.default_rng(5)
    prepared = prepare_pair(source, target, InputConfig(), rng)
    offset = target.mean(axis=0)
    np.testing.assert_array_equal(prepared.source, source - offset)
    np.testing.assert_array_equal(prepared.target, target - offset)
    np.testing.assert_array_equal(prepared.sensor_origin, -offset)
    # the default input.units is "auto" now (was None): metre clouds are taken as metres, which a note says
    # (units "m" where None said "as given"); the clouds, the offset and the random stream are the same
    assert prepared.scale == 1.0 and prepared.units == "m" and prepared.warnings == ()
    (note,) = prepared.notes
    assert "'auto'" in note and "taken as metres" in note
    as_given = prepare_pair(source, target, InputConfig(units=None), np.random.default_rng(5))
    assert as_given.scale == 1.0 and as_given.units is None and as_given.warnings == () and as_given.notes == ()
    np.testing.assert_array_equal(as_given.source, prepared.source)
    # the check draws no random numbers: the pipeline's stream goes on unchanged
    assert rng.integers(1 << 62) == np.random.default_rng(5).integers(1 << 62)
    T = make_transform(random_rotation(np.random.default_rng(0)), [1.0, 2.0, 3.0])
    from bufferx.geometry import translate_frames

    np.testing.assert_array_equal(prepared.to_input_frame(T), translate_frames(T, offset))


def test_millimetre_clouds_warn_without_units():
    mm = room() * 1000
    # units None (as given; the default was None before "auto"): the warning
    prepared = prepare_pair(mm, mm + 5.0, InputConfig(units=None), np.random.default_rng(0))
    assert prepared.scale == 1.0 and prepared.units is None
    (warning,) = prepared.warnings
    assert "look like millimetres" in warning and "units='mm'" in warning and "--units mm" in warning
    assert "median point spacing" in warning and "extent" in warning and "units='m'" in warning


@pytest.mark.parametrize("units, scale", [("mm", 1000.0), ("cm", 100.0), ("m", 1.0)])
def test_explicit_units_scale_to_metres_and_back(units, scale):
    source, target = room(0), room(1)
    R = random_rotation(np.random.default_rng(2))
    T_m = make_transform(R, [0.4, -1.2, 0.3])  # target = T_m source, in metres
    target = transform_points(T_m, source[::2])  # the same surfaces, moved
    prepared = prepare_pair(source * scale, target * scale, InputConfig(units=units), np.random.default_rng(0))
    assert prepared.units == units and prepared.scale == pytest.approx(1.0 / scale)
    assert prepared.warnings == () and prepared.notes == ()
    offset = (target * scale).mean(axis=0)
    np.testing.assert_allclose(prepared.source, (source * scale - offset) / scale, rtol=0, atol=1e-12)
    np.testing.assert_allclose(prepared.sensor_origin, -offset / scale, rtol=1e-12)
    # a pose between the working frames (metres, offset removed) comes back in the input units
    o_m = offset / scale
    T_work = make_transform(R, T_m[:3, 3] + R @ o_m - o_m)  # what the pipeline would find
    T_user = prepared.to_input_frame(T_work)
    np.testing.assert_allclose(T_user[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(T_user[:3, 3], T_m[:3, 3] * scale, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(transform_points(T_user, source[:20:2] * scale), target[:10] * scale, atol=1e-6 * scale)
    assert prepared.to_input_length(0.02) == pytest.approx(0.02 * scale)


def test_auto_applies_the_likely_unit_with_a_note():
    prepared = prepare_pair(room() * 1000, room(1) * 1000, InputConfig(units="auto"), np.random.default_rng(0))
    assert prepared.units == "mm" and prepared.scale == 0.001 and prepared.warnings == ()
    (note,) = prepared.notes
    assert "'auto'" in note and "millimetres" in note
    metres = prepare_pair(room(), room(1), InputConfig(units="auto"), np.random.default_rng(0))
    assert metres.units == "m" and metres.scale == 1.0 and metres.warnings == ()


def test_a_wrong_explicit_unit_is_warned_of():
    prepared = prepare_pair(room(), room(1), InputConfig(units="mm"), np.random.default_rng(0))  # metres as mm
    (warning,) = prepared.warnings
    assert "units='mm'" in warning and "smaller than any real scan" in warning


def test_implausible_extents_are_warned_of():
    huge = room() * [5000.0, 5000.0, 1.0]  # 25 km x 15 km, points ~50 m apart: not metres, not a known unit either
    # as given (units None, the default before "auto"): a warning; "auto" reads these as a 25 x 15 m scene in mm
    prepared = prepare_pair(huge, huge, InputConfig(units=None), np.random.default_rng(0))
    assert len(prepared.warnings) == 1 and "metres" in prepared.warnings[0]
    tiny = room() * 1e-4  # 0.6 mm across
    (warning,) = prepare_pair(tiny, tiny, InputConfig(), np.random.default_rng(0)).warnings
    assert "span" in warning and "bootstrap.voxel_size" in warning and "units='mm'" not in warning
    assert prepare_pair(tiny, tiny, InputConfig(units="m"), np.random.default_rng(0)).warnings != ()


def test_units_config_values():
    assert InputConfig().units == "auto" and BufferXConfig().input.units == "auto"  # the default: found
    assert BufferXConfig.from_dict({"input": {"units": "m"}}).input.units == "m"  # how to pin metres
    assert BufferXConfig.from_dict({"input": {"units": "mm"}}).input.units == "mm"
    assert BufferXConfig.from_dict({"input": {"units": None}}).input.units is None
    with pytest.raises(ConfigError, match="input.units"):
        BufferXConfig.from_dict({"input": {"units": "inch"}})
    with pytest.raises(ConfigError, match="input.units"):
        prepare_pair(room(), room(), InputConfig(units="yards"), np.random.default_rng(0))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- #
# the real CLI on the 3DMatch pair 4 -> 0 in millimetres
# --------------------------------------------------------------------------- #
def _pair_in_mm(tmp_path: Path) -> tuple[Path, Path, np.ndarray, dict]:
    rows = {r["case_id"]: r for r in csv.DictReader(open(DATA / "pairs.csv"))} if (DATA / "pairs.csv").exists() else {}
    row = next((r for cid, r in rows.items() if "3dm" in cid and cid.endswith("4_to_0")), None)
    if row is None or not (DATA / row["source"]).exists():
        pytest.skip("shared data not present")
    from bufferx.inputs import as_points

    paths = []
    for role in ("source", "target"):
        path = tmp_path / f"{role}_mm.npy"
        np.save(path, as_points(DATA / row[role]).points * 1000.0)
        paths.append(path)
    T = np.array([float(v) for v in row["T_target_source"].split()]).reshape(4, 4)
    T[:3, 3] *= 1000.0
    return paths[0], paths[1], T, row


def test_cli_inspect_tells_the_units(tmp_path, capsys):
    from bufferx.tools.cli import main

    source, target, _, _ = _pair_in_mm(tmp_path)
    # no option: the unit is found ("auto", the default), said in a note, and the lengths are in mm
    assert main(["inspect", str(source), str(target)]) == 0
    captured = capsys.readouterr()
    assert "look like millimetres" in " ".join(captured.err.split()) and "units mm" in captured.out
    assert "warning" not in captured.err
    # as given (input.units None, the default before "auto"): the warning naming the unit to pass
    as_given = tmp_path / "as_given.json"
    as_given.write_text(json.dumps({"input": {"units": None}}))
    assert main(["inspect", str(source), str(target), "--config", str(as_given)]) == 0
    err = capsys.readouterr().err
    assert "look like millimetres" in " ".join(err.split()) and "--units mm" in " ".join(err.split())
    assert main(["inspect", str(source), str(target), "--units", "mm", "--json"]) == 0
    captured = capsys.readouterr()
    report = json.loads(captured.out)
    assert report["units"] == "mm" and report["warnings"] == []
    assert 15.0 < report["voxel_size"] < 25.0  # 1.95 cm, as in metres, reported in mm
    assert main(["inspect", str(source), "--units", "inch"]) == 2


def test_cli_register_millimetres(tmp_path, capsys):
    from bufferx.tools.cli import main

    source, target, T_mm, row = _pair_in_mm(tmp_path)
    # as given: the units warning (a small configuration: only the warning matters here; units None, the
    # default before "auto", pinned by the file)
    small = tmp_path / "small.json"
    small.write_text(json.dumps({"keypoints": {"num_keypoints": 100}, "scales": ["global"], "input": {"units": None}}))
    assert main(["register", str(source), str(target), "--config", str(small), "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert any("look like millimetres" in w and "--units mm" in w for w in result["warnings"])
    # --units mm: registered as metres inside, the pose in mm
    assert main(["register", str(source), str(target), "--units", "mm", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    rte_mm, rre = transform_errors(np.array(result["T_target_source"]), T_mm)
    # (the pipeline maps its working-frame pose back with PreparedPair.to_input_frame: offset and scale)
    assert result["success"] and rte_mm < 1000.0 * float(row["success_rte"]) and rre < float(row["success_rre_deg"]), (
        rte_mm, rre)
    assert not any("millimetres" in w for w in result["warnings"])


def test_cli_register_finds_millimetres_with_no_option(tmp_path, capsys):
    """The 3DMatch pair 4 -> 0 x 1000 as .ply, ``bufferx register SRC TGT --json`` with no option: the unit
    is found (a note says millimetres, no units warning), the registration succeeds, and the pose (in mm) is
    within the pair's thresholds x 1000 of the ground truth in mm."""
    from bufferx.inputs import as_points, units_found
    from bufferx.io import write_points
    from bufferx.tools.cli import main

    npy_source, npy_target, T_mm, row = _pair_in_mm(tmp_path)
    source = write_points(tmp_path / "source_mm.ply", np.load(npy_source))
    target = write_points(tmp_path / "target_mm.ply", np.load(npy_target))
    assert as_points(source).points.max() > 100  # written in mm
    assert main(["register", str(source), str(target), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    rte_mm, rre = transform_errors(np.array(result["T_target_source"]), T_mm)
    assert result["success"], result["failure_reason"]
    assert rte_mm < 1000.0 * float(row["success_rte"]) and rre < float(row["success_rre_deg"]), (rte_mm, rre)
    assert units_found(result["notes"]) == "mm"
    assert any("look like millimetres" in n and "registered as millimetres" in n for n in result["notes"])
    assert not any("metres" in w for w in result["warnings"]), result["warnings"]
    assert 15.0 < result["voxel_size"] < 25.0  # 1.95 cm, as in metres, reported in mm


def test_millimetres_with_units_give_the_metre_pose_times_1000(tmp_path):
    """Same clouds in m and in mm (units='mm'): the same registration inside, so the same pose, translation x 1000.

    Up to rounding: the scaled coordinates differ in the last bits, and a local frame whose normal is
    perpendicular to the direction of its view point (this RGB-D fragment's own centroid,
    ``bootstrap.viewpoint_fallback``) can take either sign, so a few matches may differ."""
    from bufferx.inputs import as_points
    from bufferx.pipeline import BufferX

    source_mm, target_mm, _, row = _pair_in_mm(tmp_path)
    small = {"keypoints": {"num_keypoints": 300}, "scales": ["global"]}
    metres = BufferX(BufferXConfig.from_dict(small)).register(as_points(DATA / row["source"]).points,
                                                              as_points(DATA / row["target"]).points)
    mm = BufferX(BufferXConfig.from_dict({**small, "input": {"units": "mm"}})).register(source_mm, target_mm)
    metres_in_mm = metres.T_target_source.copy()
    metres_in_mm[:3, 3] *= 1000.0
    shift_mm, turn_deg = transform_errors(mm.T_target_source, metres_in_mm)
    assert turn_deg < 0.05 and shift_mm < 2.0, (turn_deg, shift_mm)  # 2 mm on a 3 m fragment
    assert mm.success == metres.success and abs(mm.num_inliers - metres.num_inliers) <= 0.05 * metres.num_inliers


@pytest.mark.parametrize("command", ["register", "register-many", "localize", "inspect"])
def test_every_command_takes_units(command, capsys):
    from bufferx.tools.cli import main

    assert main([command, "--help"]) == 0
    assert "--units" in capsys.readouterr().out


def _nearest_positive_by_tree(points: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """The reference: SciPy's k-nearest query, copies of the query left out, inf when all k are copies."""
    from scipy.spatial import cKDTree

    distances, _ = cKDTree(points).query(queries, k=k)
    distances = distances.reshape(len(queries), -1)
    return np.where(distances > 0, distances, np.inf).min(axis=1)


@pytest.mark.parametrize("case", ["surface", "copies", "tiny", "far_outlier", "sparse_corner"])
def test_the_grid_gives_the_kd_tree_nearest_positive_distances(case):
    from bufferx.inputs import _nearest_positive

    rng = np.random.default_rng(5)
    points = rng.uniform(0.0, 2.0, size=(20_000, 3)) * (1.0, 1.0, 0.01)
    if case == "copies":  # 9 copies of some points (beyond k = 8: inf), 3 of others (seen past)
        points = np.concatenate([np.repeat(points[:50], 9, axis=0), np.repeat(points[50:400], 3, axis=0), points])
    elif case == "tiny":
        points = points[:5]
    elif case == "far_outlier":
        points = np.concatenate([points, [[500.0, -300.0, 40.0]]])
    elif case == "sparse_corner":  # a few lone points far from the dense sheet: the coarser retry settles them
        points = np.concatenate([points, rng.uniform(30.0, 60.0, size=(40, 3))])
    queries = np.ascontiguousarray(points[:: max(1, len(points) // 2000)])
    if case in ("far_outlier", "sparse_corner"):
        queries = np.concatenate([queries, points[-5:]])
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    found = _nearest_positive(np.ascontiguousarray(points), queries, extent)
    expected = _nearest_positive_by_tree(points, queries, min(8, len(points)))
    np.testing.assert_array_equal(found, expected)
    if case == "copies":
        assert np.isinf(found[:5]).all() and np.isfinite(found[-100:]).all()
