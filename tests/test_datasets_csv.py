"""bufferx.datasets: the one pairs.csv reader (batch and benchmark alike), the one results-CSV
reader / writer, the thresholds rule, and the one .bin reader behind ``CloudFile``."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from bufferx.datasets import (
    CloudFile,
    ResultsCsv,
    THRESHOLDS,
    domain_thresholds,
    get_dataset,
    load_cloud,
    pair_thresholds,
    read_pairs_csv,
)
from bufferx.errors import ConfigError, InputFileError
from bufferx.geometry import make_transform, rotation_z
from bufferx.io import parse_transform_text, read_transform
from bufferx.tools.batch import read_pairs_csv as batch_read_pairs_csv

SHARED_PAIRS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pairs.csv"
HEADER = "case_id,domain,source,target,T_target_source,gt_kind,success_rte,success_rre_deg,note\n"
GT = " ".join(f"{v:.12g}" for v in make_transform(rotation_z(0.2), [1.0, 2.0, 3.0]).ravel())


# --------------------------------------------------------------------------- #
# pairs.csv: one reader
# --------------------------------------------------------------------------- #
def test_batch_and_benchmark_read_the_shared_pairs_alike():
    if not SHARED_PAIRS.is_file():
        pytest.skip("../shared/data/pairs.csv is not here")
    batch = batch_read_pairs_csv(SHARED_PAIRS)
    bench = get_dataset("pairs", root=SHARED_PAIRS)
    assert [p.case_id for p in batch] == [bench[k].case_id for k in range(len(bench))]
    with SHARED_PAIRS.open(newline="") as handle:
        written = {row["case_id"]: (float(row["success_rte"]), float(row["success_rre_deg"]))
                   for row in csv.DictReader(handle)}
    for k, row in enumerate(batch):
        pair = bench[k]
        assert row.thresholds == pair.thresholds == written[row.case_id]  # the row's own, for both
        assert row.source == pair.source and row.target == pair.target and row.domain == pair.domain
        np.testing.assert_array_equal(row.T_target_source_gt, pair.T_target_source_gt)
    # objects: 5 % of the target's bounding-box diagonal (SOURCES.md), as written in the CSV
    assert batch[0].case_id == "obj_stanford_bun000_to_bun045" and batch[0].thresholds == (0.0127, 15.0)


def test_thresholds_rule_own_cells_then_domain_then_none():
    assert pair_thresholds({"success_rte": "0.5", "success_rre_deg": "3", "domain": "outdoor_lidar"}, "w") == (0.5, 3.0)
    assert pair_thresholds({"success_rte": "", "success_rre_deg": "", "domain": "outdoor_lidar"}, "w") == (2.0, 5.0)
    assert pair_thresholds({"success_rte": "0.5", "domain": "indoor_rgbd_3dmatch"}, "w") == THRESHOLDS["rgbd"]
    assert pair_thresholds({"domain": "object_scan"}, "w") is None  # objects have no family value
    assert pair_thresholds({}, "w") is None
    assert domain_thresholds("ETH_gazebo") == (0.3, 2.0) and domain_thresholds("modelnet40") == (0.1, 15.0)
    with pytest.raises(InputFileError, match="w: success thresholds"):
        pair_thresholds({"success_rte": "one", "success_rre_deg": "5"}, "w")


def test_a_row_without_thresholds_takes_its_domain_in_both_callers(tmp_path):
    (tmp_path / "p.csv").write_text(HEADER + f"a,outdoor_lidar,s.ply,t.ply,{GT},k,,,\n")
    assert batch_read_pairs_csv(tmp_path / "p.csv")[0].thresholds == (2.0, 5.0)
    assert get_dataset("pairs", root=tmp_path / "p.csv")[0].thresholds == (2.0, 5.0)


def test_one_set_of_rules_names_lines_as_in_the_file(tmp_path):
    text = ("\ufeffCase_ID,Domain,Source,Target,T_target_source,gt_kind,success_rte,success_rre_deg,note\n"
            f'a,outdoor_lidar, s.ply ,t.ply,{GT},k,2,5,"a note\nover two lines"\n'
            "\n"
            "b,outdoor_lidar,s.ply,/abs/u.ply,,k,2,5,\n"
            "a,outdoor_lidar,s.ply,v.ply,,k,2,5,\n")
    (tmp_path / "p.csv").write_text(text, encoding="utf-8")
    with pytest.raises(InputFileError, match=r"line 6: case 'a' repeats line 2"):
        read_pairs_csv(tmp_path / "p.csv")
    (tmp_path / "p.csv").write_text(text.rsplit("a,", 1)[0], encoding="utf-8")
    rows = read_pairs_csv(tmp_path / "p.csv")
    assert [(r.case_id, r.line) for r in rows] == [("a", 2), ("b", 5)]  # a BOM, any case, a two-line note
    assert rows[0].source == tmp_path / "s.ply" and rows[0].source_text == "s.ply" and rows[1].target == Path("/abs/u.ply")
    assert rows[0].note == "a note\nover two lines" and rows[1].T_target_source_gt is None
    pair = get_dataset("pairs", root=tmp_path / "p.csv")[1]
    assert pair.meta == {"gt_kind": "k", "note": "", "line": 5}


def test_the_benchmark_needs_its_columns_the_batch_only_source_and_target(tmp_path):
    (tmp_path / "p.csv").write_text("a.ply,b.ply\nc.ply,d.ply\n")
    assert [r.case_id for r in read_pairs_csv(tmp_path / "p.csv")] == ["a.ply -> b.ply", "c.ply -> d.ply"]
    with pytest.raises(InputFileError, match=r"missing columns \['case_id', 'domain', 'source'"):
        get_dataset("pairs", root=tmp_path / "p.csv")


@pytest.mark.parametrize("cell, problem", [
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 nan", "NaN/Inf"),
    (" ".join(["2"] * 16), "last row must be 0 0 0 1"),
    ("2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "not orthonormal"),
])
def test_transforms_in_a_csv_and_in_a_file_pass_one_check(tmp_path, cell, problem):
    with pytest.raises(InputFileError, match=problem):
        parse_transform_text(cell, "p.csv: line 2")
    path = tmp_path / "T.txt"
    path.write_text("\n".join(" ".join(cell.split()[4 * r: 4 * r + 4]) for r in range(4)) + "\n")
    with pytest.raises(InputFileError, match=problem) as excinfo:
        read_transform(path)
    assert str(path) in str(excinfo.value)


# --------------------------------------------------------------------------- #
# results CSVs: one reader / writer
# --------------------------------------------------------------------------- #
RESULTS = ResultsCsv("test results file", ("case_id", "method", "value"), key=("case_id", "method"))


def test_results_csv_round_trip_drops_cut_rows_and_refuses_foreign_files(tmp_path):
    path = tmp_path / "r.csv"
    assert RESULTS.read(path) == []
    rows = [{"case_id": "a", "method": "m", "value": "1", "other": "ignored"}, {"case_id": "b", "method": "m"}]
    RESULTS.write(path, rows)
    assert path.read_text() == "case_id,method,value\na,m,1\nb,m,\n"
    with path.open("a") as handle:
        handle.write("c,m")  # cut by a kill
    assert RESULTS.read(path) == [{"case_id": "a", "method": "m", "value": "1"}, {"case_id": "b", "method": "m", "value": ""}]
    path.write_text("")
    assert RESULTS.read(path) == []
    path.write_text("name,value\nx,1\n")
    with pytest.raises(InputFileError, match="exists but is not a test results file"):
        RESULTS.read(path)
    strict = ResultsCsv("harness CSV", RESULTS.columns, RESULTS.key, refusal=ConfigError)
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        strict.read(path)


def test_results_journal_appends_side_lines_before_the_row(tmp_path):
    path, details = tmp_path / "r.csv", tmp_path / "d.jsonl"
    RESULTS.write(path, [])
    with RESULTS.journal(path, details) as journal:
        journal.append({"case_id": "a", "method": "m", "value": "1"}, '{"a": 1}\n')
        with pytest.raises(ValueError):
            journal.append({"case_id": "b", "method": "m"})
    assert path.read_text() == "case_id,method,value\na,m,1\n" and details.read_text() == '{"a": 1}\n'


# --------------------------------------------------------------------------- #
# .bin clouds: the one reader in bufferx.io
# --------------------------------------------------------------------------- #
def test_cloud_file_reads_three_and_four_column_bins_through_io(tmp_path):
    xyz = np.arange(15, dtype=np.float32).reshape(5, 3)
    xyz.tofile(tmp_path / "wod.bin")
    np.column_stack([xyz, np.ones(5, dtype=np.float32)]).tofile(tmp_path / "kitti.bin")
    np.testing.assert_array_equal(load_cloud(CloudFile(tmp_path / "wod.bin", columns=3)), xyz)
    np.testing.assert_array_equal(load_cloud(CloudFile(tmp_path / "kitti.bin", columns=4)), xyz)
    np.testing.assert_array_equal(load_cloud(CloudFile(tmp_path / "kitti.bin")), xyz)
    with pytest.raises(InputFileError, match="60 bytes is not a multiple of 16; a KITTI .bin holds"):
        load_cloud(CloudFile(tmp_path / "wod.bin"))
    with pytest.raises(InputFileError, match="80 bytes is not a multiple of 12; expected float32 records of 3"):
        load_cloud(CloudFile(tmp_path / "kitti.bin", columns=3))
    with pytest.raises(InputFileError, match="missing.bin: point-cloud file not found"):
        load_cloud(CloudFile(tmp_path / "missing.bin", columns=3))
