"""bufferx.io: every reader on hand-built fixtures and on the shared data, every error, the writers."""
from __future__ import annotations

import os
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from bufferx.errors import BufferXError, ConfigError, InputFileError, MissingDependencyError, PointCloudError
from bufferx.io import (
    READ_EXTENSIONS,
    TRANSFORM_HEADER,
    lzf_decompress,
    read_points,
    read_transform,
    write_points,
    write_transform,
)

SHARED_CLOUDS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "clouds"
SHARED_FILES = sorted(p for p in SHARED_CLOUDS.rglob("*") if p.suffix in (".ply", ".pcd", ".bin")) if SHARED_CLOUDS.is_dir() else []

# Small exact fixture: values representable in float32 so every format round-trips exactly.
XYZ = np.array([[0.5, -1.25, 2.0], [3.0, 4.5, -6.75], [-7.0, 8.25, 9.5], [10.0, -11.5, 12.125]])


# ---------------------------------------------------------------------------
# fixture writers
# ---------------------------------------------------------------------------
_PLY_STRUCT = {"char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i", "uint": "I",
               "float": "f", "double": "d", "int32": "i", "float32": "f", "float64": "d", "uint8": "B"}


def write_ply(path: Path, fmt: str, elements: list, comments: tuple[str, ...] = ()) -> Path:
    """elements: [(name, props, rows)]; a prop is (type, name) or ("list", count_type, item_type, name)."""
    header = ["ply", f"format {fmt} 1.0", *comments]
    for name, props, rows in elements:
        header.append(f"element {name} {len(rows)}")
        header += [f"property {' '.join(p)}" for p in props]
    header.append("end_header")
    body = b""
    endian = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    for _, props, rows in elements:
        for row in rows:
            if endian is None:
                tokens = []
                for prop, value in zip(props, row):
                    tokens += [str(len(value)), *map(str, value)] if prop[0] == "list" else [str(value)]
                body += (" ".join(tokens) + "\n").encode()
                continue
            for prop, value in zip(props, row):
                if prop[0] == "list":
                    body += struct.pack(endian + _PLY_STRUCT[prop[1]], len(value))
                    body += struct.pack(endian + _PLY_STRUCT[prop[2]] * len(value), *value)
                else:
                    body += struct.pack(endian + _PLY_STRUCT[prop[0]], value)
    path.write_bytes(("\n".join(header) + "\n").encode() + body)
    return path


def xyz_vertex_element(points=XYZ, kind="float"):
    return ("vertex", [(kind, "x"), (kind, "y"), (kind, "z")], [tuple(map(float, p)) for p in points])


def lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (at most 32 bytes each)."""
    out = bytearray()
    for start in range(0, len(raw), 32):
        chunk = raw[start : start + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def write_pcd(path: Path, fields, sizes, types, counts, columns: list[np.ndarray], kind: str,
              points_line: bool = True, truncate_to: int | None = None) -> Path:
    """columns: one (N, count) or (N,) array per field."""
    n = len(columns[0])
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS " + " ".join(fields),
              "SIZE " + " ".join(map(str, sizes)), "TYPE " + " ".join(types), "COUNT " + " ".join(map(str, counts)),
              f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0"]
    if points_line:
        header.append(f"POINTS {n}")
    header.append(f"DATA {kind}")
    dtypes = [np.dtype(f"<{t.lower()}{s}") for t, s in zip(types, sizes)]
    cols = [np.asarray(c, dtype=d).reshape(n, -1) for c, d in zip(columns, dtypes)]
    if kind == "ascii":
        body = "".join(" ".join(repr(v.item()) for c in cols for v in c[i]) + "\n" for i in range(n)).encode()
    elif kind == "binary":
        body = b"".join(c[i].tobytes() for i in range(n) for c in cols)
    else:
        raw = b"".join(c.tobytes() for c in cols)  # structure of arrays
        compressed = lzf_literals(raw)
        body = struct.pack("<II", len(compressed), len(raw)) + compressed
    if truncate_to is not None:
        body = body[:truncate_to]
    path.write_bytes(("\n".join(header) + "\n").encode() + body)
    return path


def assert_message_names(excinfo, path: Path, *fragments: str) -> None:
    message = str(excinfo.value)
    assert path.name in message, message
    for fragment in fragments:
        assert fragment in message, message


# ---------------------------------------------------------------------------
# the shared data
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("path", SHARED_FILES, ids=lambda p: str(p.relative_to(SHARED_CLOUDS)))
def test_every_shared_cloud_loads_finite_and_matches_an_independent_reader(path):
    points = read_points(path)
    print(f"{path.relative_to(SHARED_CLOUDS)}: {len(points)} points")
    assert points.ndim == 2 and points.shape[1] == 3 and points.dtype == np.float64
    assert len(points) > 0 and np.isfinite(points).all()
    if path.suffix == ".bin":
        expected = np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]
    else:
        o3d = pytest.importorskip("open3d")
        expected = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    np.testing.assert_array_equal(points, expected)


def test_shared_data_has_files():
    if not SHARED_CLOUDS.is_dir():
        pytest.skip("shared data absent")
    assert {p.suffix for p in SHARED_FILES} == {".ply", ".pcd", ".bin"}


# ---------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("kind", ["float", "double"])
def test_ply_formats_and_value_types(tmp_path, fmt, kind):
    path = write_ply(tmp_path / "cloud.ply", fmt, [xyz_vertex_element(kind=kind)])
    np.testing.assert_array_equal(read_points(path), XYZ)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_integer_coordinates_and_properties_around_xyz(tmp_path, fmt):
    props = [("float", "intensity"), ("short", "z"), ("uchar", "red"), ("int", "x"), ("double", "y"), ("uchar", "alpha")]
    rows = [(0.25, 3, 200, -1, 0.5, 7), (1.5, -4, 10, 2, 1.75, 8)]
    path = write_ply(tmp_path / "mixed.ply", fmt, [("vertex", props, rows)],
                     comments=("comment made by hand", "obj_info scanner 1"))
    np.testing.assert_array_equal(read_points(path), [[-1, 0.5, 3], [2, 1.75, -4]])


FACES_TRI = ("face", [("list", "uchar", "int", "vertex_indices")], [([0, 1, 2],), ([1, 2, 3],), ([0, 2, 3],)])
FACES_MIXED = ("face", [("uchar", "flags"), ("list", "uchar", "int", "vertex_indices"), ("float", "quality")],
               [(1, [0, 1, 2], 0.5), (2, [0, 1, 2, 3], 0.25), (3, [], 1.0)])


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("faces", [FACES_TRI, FACES_MIXED], ids=["uniform_lists", "mixed_lists"])
@pytest.mark.parametrize("where", ["before", "after"])
def test_ply_with_face_elements_before_or_after_vertices(tmp_path, fmt, faces, where):
    other = ("edge", [("int", "vertex1"), ("int", "vertex2")], [(0, 1), (1, 2)])
    elements = [faces, other, xyz_vertex_element()] if where == "before" else [xyz_vertex_element(), faces, other]
    path = write_ply(tmp_path / "mesh.ply", fmt, elements)
    np.testing.assert_array_equal(read_points(path), XYZ)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_vertex_with_a_list_property(tmp_path, fmt):
    props = [("float", "x"), ("list", "uchar", "float", "tags"), ("float", "y"), ("float", "z")]
    rows = [(1.0, [9.0, 9.0], 2.0, 3.0), (4.0, [], 5.0, 6.0), (7.0, [1.0], 8.0, 9.0)]
    path = write_ply(tmp_path / "tags.ply", fmt, [("vertex", props, rows)])
    np.testing.assert_array_equal(read_points(path), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])


def test_ply_ascii_with_crlf_line_endings_and_upper_case_extension(tmp_path):
    path = write_ply(tmp_path / "crlf.PLY", "ascii", [xyz_vertex_element()])
    path.write_bytes(path.read_bytes().replace(b"\n", b"\r\n"))
    np.testing.assert_array_equal(read_points(path), XYZ)


def test_ply_without_vertex_element(tmp_path):
    path = write_ply(tmp_path / "novertex.ply", "ascii", [FACES_TRI])
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "no 'vertex' element", "face")


def test_ply_vertex_without_z(tmp_path):
    path = write_ply(tmp_path / "noz.ply", "binary_little_endian", [("vertex", [("float", "x"), ("float", "y")], [(1.0, 2.0)])])
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "no scalar 'z' property", "x, y")


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"plx\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "first line must be 'ply'"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n1 2 3\n", "no 'end_header' line"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n1\n", "unknown property type 'float128'"),
        (b"ply\nformat ascii 1.0\nelement vertex one\nend_header\n", "cannot parse line 'element vertex one'"),
        (b"ply\nformat zip 1.0\nelement vertex 1\nproperty float x\nend_header\n", "unsupported format 'zip'"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n", "no valid 'format"),
        (b"ply\nproperty float x\nformat ascii 1.0\nend_header\n", "cannot parse line 'property float x'"),
    ],
    ids=["magic", "end_header", "type", "count", "format", "no_format", "property_first"],
)
def test_ply_corrupt_headers(tmp_path, content, problem):
    path = tmp_path / "corrupt.ply"
    path.write_bytes(content)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "corrupt PLY header", problem)


@pytest.mark.parametrize("fmt, cut, held", [("binary_little_endian", 12 * 3 + 5, 3), ("ascii", None, 2)])
def test_ply_truncated_body(tmp_path, fmt, cut, held):
    path = write_ply(tmp_path / "short.ply", fmt, [xyz_vertex_element()])
    data = path.read_bytes()
    body_start = data.index(b"end_header\n") + len(b"end_header\n")
    if cut is None:  # keep two of four ascii lines
        cut = len(b"".join(data[body_start:].split(b"\n")[:2])) + 2
    path.write_bytes(data[: body_start + cut])
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, f"header promises 4 points but the file holds only {held}")


def test_ply_truncated_inside_faces_before_vertices(tmp_path):
    path = write_ply(tmp_path / "shortfaces.ply", "binary_little_endian", [FACES_MIXED, xyz_vertex_element()])
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"end_header\n") + 11 + 8])
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "header promises 3 'face' items")


def test_ply_ascii_non_numeric_vertex(tmp_path):
    path = tmp_path / "text.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                     b"property float z\nend_header\n1 2 3\n4 five 6\n")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "non-numeric", "five")


# ---------------------------------------------------------------------------
# PCD
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_plain_xyz(tmp_path, kind):
    path = write_pcd(tmp_path / "cloud.pcd", "x y z".split(), [4, 4, 4], "F F F".split(), [1, 1, 1],
                     [XYZ[:, 0], XYZ[:, 1], XYZ[:, 2]], kind)
    np.testing.assert_array_equal(read_points(path), XYZ)


@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_fields_in_any_order_with_padding_counts_and_types(tmp_path, kind):
    n = len(XYZ)
    fields = ["intensity", "z", "_", "normal", "y", "ring", "x", "t"]
    sizes = [4, 8, 1, 4, 4, 2, 8, 8]
    types = ["F", "F", "U", "F", "F", "U", "I", "F"]
    counts = [1, 1, 3, 3, 1, 1, 1, 1]
    x_int = np.array([1, -2, 3, -4])
    columns = [np.arange(n) * 0.5, XYZ[:, 2], np.zeros((n, 3)), np.ones((n, 3)), XYZ[:, 1], np.arange(n), x_int, np.arange(n) * 1e9]
    path = write_pcd(tmp_path / "fields.pcd", fields, sizes, types, counts, columns, kind, points_line=False)
    np.testing.assert_array_equal(read_points(path), np.column_stack([x_int, XYZ[:, 1], XYZ[:, 2]]))


def test_pcd_ascii_keeps_nan_rows_for_as_points_to_drop(tmp_path):
    cloud = np.vstack([XYZ, [[np.nan, np.nan, np.nan]]])
    path = write_pcd(tmp_path / "organized.pcd", "x y z".split(), [4, 4, 4], "F F F".split(), [1, 1, 1],
                     [cloud[:, 0], cloud[:, 1], cloud[:, 2]], "ascii")
    points = read_points(path)
    assert points.shape == (5, 3) and np.isnan(points[4]).all()
    np.testing.assert_array_equal(points[:4], XYZ)


def test_pcd_binary_compressed_written_by_open3d(tmp_path):
    """open3d's PCL-compatible writer makes real LZF streams with back references."""
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    points = np.round(rng.normal(size=(3000, 3)), 2).astype(np.float32).astype(np.float64)
    points[::7] = points[0]  # repeats give the compressor something to back-reference
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    path = tmp_path / "o3d.pcd"
    assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=False, compressed=True)
    assert b"DATA binary_compressed" in path.read_bytes()[:400]
    np.testing.assert_array_equal(read_points(path), points)


def test_pcd_without_xyz_fields(tmp_path):
    path = write_pcd(tmp_path / "nox.pcd", ["a", "y", "z"], [4, 4, 4], "F F F".split(), [1, 1, 1],
                     [XYZ[:, 0], XYZ[:, 1], XYZ[:, 2]], "binary")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "PCD has no x field", "a y z")


@pytest.mark.parametrize("kind, cut, message", [
    ("binary", 12 * 2 + 7, "header promises 4 points but the file holds only 2"),
    ("ascii", 20, "header promises 4 points but the file holds only 1"),
    ("binary_compressed", 30, "header promises 4 points in a compressed block"),
    ("binary_compressed", 5, "no size fields"),
])
def test_pcd_truncated_bodies(tmp_path, kind, cut, message):
    path = write_pcd(tmp_path / "short.pcd", "x y z".split(), [4, 4, 4], "F F F".split(), [1, 1, 1],
                     [XYZ[:, 0], XYZ[:, 1], XYZ[:, 2]], kind, truncate_to=cut)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "truncated", message)


def test_pcd_compressed_block_smaller_than_promised(tmp_path):
    raw = XYZ[:2].astype("<f4").T.tobytes()  # two points' worth, header promises four
    compressed = lzf_literals(raw)
    path = tmp_path / "few.pcd"
    path.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 4\nHEIGHT 1\n"
                     b"POINTS 4\nDATA binary_compressed\n" + struct.pack("<II", len(compressed), len(raw)) + compressed)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "header promises 4 points but the file holds only 2")


def test_pcd_corrupt_compressed_stream(tmp_path):
    raw_size = 4 * 12
    stream = bytes([0x20, 0x05])  # back reference before any output
    path = tmp_path / "bad.pcd"
    path.write_bytes(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 4\nDATA binary_compressed\n"
                     + struct.pack("<II", len(stream), raw_size) + stream)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "corrupt binary_compressed data", "before the start")


@pytest.mark.parametrize("header, problem", [
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "no 'DATA"),
    (b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n", "different lengths"),
    (b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n", "unsupported TYPE F with SIZE 3"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS many\nDATA ascii\n", "must be integers"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA zip\n", "DATA must be ascii"),
    (b"SIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n", "no FIELDS line"),
    (b"FIELDS x y z\n\xff\xfe\nDATA ascii\n", "non-ASCII"),
], ids=["no_data", "lengths", "size", "points", "kind", "no_fields", "binary_junk"])
def test_pcd_corrupt_headers(tmp_path, header, problem):
    path = tmp_path / "corrupt.pcd"
    path.write_bytes(header + b"1 2 3\n")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "corrupt PCD header", problem)


def test_pcd_ascii_non_numeric(tmp_path):
    path = tmp_path / "words.pcd"
    path.write_bytes(b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n4 x 6\n")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "non-numeric")


# ---------------------------------------------------------------------------
# LZF
# ---------------------------------------------------------------------------
def test_lzf_hand_built_stream_with_plain_and_overlapping_back_references():
    stream = bytes([2]) + b"abc"  # literal run "abc"
    stream += bytes([(3 - 2) << 5, 3 - 1])  # copy 3 bytes from 3 back -> "abc"
    stream += bytes([0]) + b"z"  # literal "z"
    stream += bytes([7 << 5, 12 - 2 - 7, 0])  # copy 12 bytes from 1 back (overlapping) -> "z" * 12
    stream += bytes([(4 - 2) << 5 | 0, 19 - 1])  # copy 4 bytes from 19 back -> "abca"
    assert lzf_decompress(stream, 23) == b"abcabc" + b"z" * 13 + b"abca"


def test_lzf_long_distance_reference():
    literal = bytes(range(256)) * 2  # 512 bytes of literals
    distance = 300
    stream = lzf_literals(literal) + bytes([(3 - 2) << 5 | (distance - 1) >> 8, (distance - 1) & 0xFF])
    assert lzf_decompress(stream, 515) == literal + literal[512 - distance : 512 - distance + 3]


@pytest.mark.parametrize("stream, size, problem", [
    (bytes([5]) + b"ab", 6, "past the end"),
    (bytes([0x20, 0x00]), 3, "before the start"),
    (bytes([0]) + b"a" + bytes([0xE0]), 10, "cut off"),
    (bytes([1]) + b"ab", 3, "has 2 bytes, expected 3"),
    (bytes([3]) + b"abcd", 2, "exceeds the expected 2"),
])
def test_lzf_corrupt_streams(stream, size, problem):
    with pytest.raises(ValueError, match=problem):
        lzf_decompress(stream, size)


# ---------------------------------------------------------------------------
# text, numpy, KITTI
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("name, content", [
    ("plain.xyz", "0.5 -1.25 2\n3 4.5 -6.75\n-7 8.25 9.5\n10 -11.5 12.125\n"),
    ("header.txt", "x y z intensity\n# a comment\n0.5 -1.25 2 1\n3\t4.5 -6.75 2\n-7 8.25 9.5 3\n10 -11.5 12.125 4\n"),
    ("table.csv", "X,Y,Z,label\n0.5,-1.25,2,7\n3, 4.5 ,-6.75,7\n-7,8.25,9.5,7\n10,-11.5,12.125,7\n"),
    ("scan.pts", "4\n0.5 -1.25 2 -3 10 20 30\n3 4.5 -6.75 -3 10 20 30\n-7 8.25 9.5 -3 1 2 3\n10 -11.5 12.125 0 0 0 0\n"),
    ("crlf.TXT", "x,y,z\r\n0.5,-1.25,2\r\n3,4.5,-6.75\r\n-7,8.25,9.5\r\n10,-11.5,12.125\r\n"),
])
def test_text_formats(tmp_path, name, content):
    path = tmp_path / name
    path.write_text(content, newline="")
    np.testing.assert_array_equal(read_points(path), XYZ)


@pytest.mark.parametrize("content, problem", [
    ("x y z\n1 2 3\n4 five 6\n", "five"),
    ("x y z\n1 2 abc\n", "abc"),
    ("x y z\n1 2\n", "non-numeric or malformed"),
])
def test_text_non_numeric_rows(tmp_path, content, problem):
    path = tmp_path / "bad.xyz"
    path.write_text(content)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "non-numeric", problem)


def test_text_with_only_a_header(tmp_path):
    path = tmp_path / "header_only.csv"
    path.write_text("x,y,z\n\n")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "no numeric rows")


@pytest.mark.parametrize("name, content", [
    ("colour_first.csv", "r,g,b,x,y,z\n" + "".join(f"1,2,3,{x},{y},{z}\n" for x, y, z in XYZ)),
    ("upper.txt", "X Y Z intensity\n" + "".join(f"{x} {y} {z} 9\n" for x, y, z in XYZ)),
    ("shuffled.txt", "Intensity Z X Y\n" + "".join(f"9 {z} {x} {y}\n" for x, y, z in XYZ)),
    ("cloudcompare.txt", "//X,Y,Z,R,G,B\n" + "".join(f"{x},{y},{z},0,0,0\n" for x, y, z in XYZ)),
    ("hash.xyz", "# time y x z\n" + "".join(f"0 {y} {x} {z}\n" for x, y, z in XYZ)),
    ("names_and_comment.csv", '"x","z","y",label\n# units: m\n' + "".join(f"{x},{z},{y},7\n" for x, y, z in XYZ)),
    ("fewer_names.xyz", "x y z\n" + "".join(f"{x} {y} {z} 10 20 30\n" for x, y, z in XYZ)),
])
def test_text_header_picks_x_y_z_by_name(tmp_path, name, content):
    path = tmp_path / name
    path.write_text(content)
    np.testing.assert_array_equal(read_points(path), XYZ)


@pytest.mark.parametrize("header", ["r,g,b,u,v,w", "Easting Northing Elevation intensity", "x,y,height,t"])
def test_text_header_without_x_y_z_is_refused(tmp_path, header):
    path = tmp_path / "named.csv"
    separator = "," if "," in header else " "
    row = separator.join(str(k) for k in range(len(header.replace(",", " ").split())))
    path.write_text(header + "\n" + (row + "\n") * 3)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, f"the header '{header}'", "x, y, z")


@pytest.mark.parametrize("content", [
    "".join(f"{x} {y} {z} 5\n" for x, y, z in XYZ),  # no header: the first three columns
    "# exported by a scanner\n" + "".join(f"{x},{y},{z},5\n" for x, y, z in XYZ),  # a comment is not a header
    "Scan of the hall\n" + "".join(f"{x} {y} {z} 5 6 7\n" for x, y, z in XYZ),  # a title: other count
])
def test_text_without_a_header_of_names_reads_the_first_three_columns(tmp_path, content):
    path = tmp_path / "cloud.txt"
    path.write_text(content)
    np.testing.assert_array_equal(read_points(path), XYZ)


def test_npy_with_extra_columns_and_integer_dtype(tmp_path):
    np.save(tmp_path / "four.npy", np.column_stack([XYZ, np.arange(4)]))
    np.save(tmp_path / "ints.npy", np.arange(12, dtype=np.int16).reshape(4, 3))
    np.testing.assert_array_equal(read_points(tmp_path / "four.npy"), XYZ)
    np.testing.assert_array_equal(read_points(tmp_path / "ints.npy"), np.arange(12).reshape(4, 3))


def test_npy_structured_xyz(tmp_path):
    records = np.zeros(4, dtype=[("i", "u1"), ("x", "f4"), ("y", "f8"), ("z", "f4")])
    records["x"], records["y"], records["z"] = XYZ.T
    np.save(tmp_path / "records.npy", records)
    np.testing.assert_array_equal(read_points(tmp_path / "records.npy"), XYZ)


@pytest.mark.parametrize("array", [np.zeros((5, 2)), np.zeros(6), np.zeros((2, 3, 1)), np.array([["a", "b", "c"]])],
                         ids=["N2", "flat", "N31", "strings"])
def test_npy_wrong_shape_or_dtype(tmp_path, array):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    problem = "non-numeric dtype" if array.dtype.kind == "U" else f"shape {array.shape}"
    assert_message_names(excinfo, path, problem)


def test_npy_corrupt(tmp_path):
    path = tmp_path / "junk.npy"
    path.write_bytes(b"not an npy file at all")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "not a readable .npy")


@pytest.mark.parametrize("arrays, key", [({"points": XYZ, "other": XYZ * 0}, "points"),
                                         ({"xyz": XYZ, "colors": XYZ * 0}, "xyz"),
                                         ({"anything": XYZ}, "anything")])
def test_npz_keys(tmp_path, arrays, key):
    np.savez(tmp_path / "cloud.npz", **arrays)
    np.testing.assert_array_equal(read_points(tmp_path / "cloud.npz"), XYZ)


def test_npz_ambiguous_and_corrupt(tmp_path):
    np.savez(tmp_path / "two.npz", a=XYZ, b=XYZ)
    with pytest.raises(InputFileError) as excinfo:
        read_points(tmp_path / "two.npz")
    assert_message_names(excinfo, tmp_path / "two.npz", "no 'points' or 'xyz' array", "a, b")
    (tmp_path / "junk.npz").write_bytes(b"PK junk")
    with pytest.raises(InputFileError) as excinfo:
        read_points(tmp_path / "junk.npz")
    assert_message_names(excinfo, tmp_path / "junk.npz", "not a readable .npz")


def test_kitti_bin(tmp_path):
    scan = np.column_stack([XYZ, [0.1, 0.2, 0.3, 0.4]]).astype("<f4")
    scan.tofile(tmp_path / "000000.bin")
    np.testing.assert_array_equal(read_points(tmp_path / "000000.bin"), XYZ)
    (tmp_path / "bad.bin").write_bytes(scan.tobytes()[:-4])
    with pytest.raises(InputFileError) as excinfo:
        read_points(tmp_path / "bad.bin")
    assert_message_names(excinfo, tmp_path / "bad.bin", "60 bytes is not a multiple of 16")


# ---------------------------------------------------------------------------
# optional formats
# ---------------------------------------------------------------------------
def test_las_round_trip(tmp_path):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([500000.0, 4000000.0, 0.0])  # UTM-like frame
    las = laspy.LasData(header)
    xyz = XYZ + header.offsets
    las.x, las.y, las.z = xyz.T
    las.write(str(tmp_path / "cloud.las"))
    np.testing.assert_allclose(read_points(tmp_path / "cloud.las"), xyz, rtol=0, atol=1e-9)


def test_e57_round_trip_applies_the_scan_pose(tmp_path):
    pye57 = pytest.importorskip("pye57")
    writer = pye57.E57(str(tmp_path / "scan.e57"), mode="w")
    writer.write_scan_raw({"cartesianX": XYZ[:, 0], "cartesianY": XYZ[:, 1], "cartesianZ": XYZ[:, 2]},
                          translation=np.array([1.0, 2.0, 3.0]), rotation=np.array([1.0, 0.0, 0.0, 0.0]))
    writer.close()
    np.testing.assert_array_equal(read_points(tmp_path / "scan.e57"), XYZ + [1, 2, 3])


@pytest.mark.parametrize("module, suffix, extra", [("laspy", ".las", "las"), ("laspy", ".laz", "las"), ("pye57", ".e57", "e57")])
def test_optional_format_without_its_package_gives_the_install_hint(tmp_path, monkeypatch, module, suffix, extra):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` raise ImportError
    path = tmp_path / f"cloud{suffix}"
    path.write_bytes(b"something")
    with pytest.raises(MissingDependencyError, match=rf"pip install 'bufferx\[{extra}\]'"):
        read_points(path)


def test_corrupt_las(tmp_path):
    pytest.importorskip("laspy")
    path = tmp_path / "junk.las"
    path.write_bytes(b"LASF but not really" * 4)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "not a readable LAS/LAZ")


# ---------------------------------------------------------------------------
# generic file errors
# ---------------------------------------------------------------------------
def test_missing_file(tmp_path):
    with pytest.raises(InputFileError) as excinfo:
        read_points(tmp_path / "nope.ply")
    assert_message_names(excinfo, tmp_path / "nope.ply", "not found")


def test_directory_instead_of_file(tmp_path):
    folder = tmp_path / "folder.ply"
    folder.mkdir()
    with pytest.raises(InputFileError) as excinfo:
        read_points(folder)
    assert_message_names(excinfo, folder, "is a directory")


def test_unknown_extension_lists_the_supported_ones(tmp_path):
    path = tmp_path / "cloud.obj"
    path.write_text("v 1 2 3\n")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "unknown point-cloud extension '.obj'", ", ".join(READ_EXTENSIONS))
    assert {".ply", ".pcd", ".bin", ".npy", ".las", ".e57"} <= set(READ_EXTENSIONS)


@pytest.mark.parametrize("suffix", READ_EXTENSIONS)
def test_empty_file(tmp_path, suffix):
    path = tmp_path / f"empty{suffix}"
    path.write_bytes(b"")
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "empty (0 bytes)")


def test_valid_header_with_zero_points(tmp_path):
    path = write_ply(tmp_path / "none.ply", "binary_little_endian", [xyz_vertex_element(points=np.empty((0, 3)))])
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "holds no points")


# ---------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".npy", ".xyz", ".txt", ".PLY"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_write_read_round_trip(tmp_path, suffix, dtype):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(50, 3)) * 1000
    path = write_points(tmp_path / f"cloud{suffix}", points, dtype=dtype)
    assert path == tmp_path / f"cloud{suffix}"
    # Text keeps the digits that round-trip the dtype: parsed back into it, the values are exact.
    np.testing.assert_array_equal(read_points(path).astype(dtype), points.astype(dtype))
    if suffix.lower() in (".ply", ".pcd", ".npy") or dtype == "float64":
        np.testing.assert_array_equal(read_points(path), points.astype(dtype).astype(np.float64))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


@pytest.mark.parametrize("suffix, expected_dtype", [(".ply", np.float32), (".pcd", np.float32),
                                                    (".npy", np.float64), (".xyz", np.float64)])
def test_write_default_dtypes(tmp_path, suffix, expected_dtype):
    points = np.random.default_rng(2).normal(size=(10, 3))
    path = write_points(tmp_path / f"c{suffix}", points)
    np.testing.assert_array_equal(read_points(path), points.astype(expected_dtype).astype(np.float64))


@pytest.mark.parametrize("suffix, dtype", [(".ply", "float32"), (".ply", "float64"), (".pcd", "float32")])
def test_written_ply_and_pcd_are_readable_by_open3d(tmp_path, suffix, dtype):
    # (open3d 0.20 reads a PCD with SIZE 8 TYPE F x/y/z as zeros, so float64 PCD is checked by our reader only.)
    o3d = pytest.importorskip("open3d")
    path = write_points(tmp_path / f"c{suffix}", XYZ, dtype=dtype)
    np.testing.assert_array_equal(np.asarray(o3d.io.read_point_cloud(str(path)).points), XYZ)


def test_write_creates_folders_overwrites_and_keeps_permissions(tmp_path):
    path = tmp_path / "a" / "b" / "c.npy"
    write_points(path, XYZ)
    write_points(path, XYZ * 2)
    np.testing.assert_array_equal(read_points(path), XYZ * 2)
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = write_points(tmp_path / "keep.npy", XYZ)

    def broken_save(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(np, "save", broken_save)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_points(path, XYZ * 3)
    monkeypatch.undo()
    np.testing.assert_array_equal(read_points(path), XYZ)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.npy"]


def test_write_errors(tmp_path):
    with pytest.raises(InputFileError, match=r"cloud\.obj.*supported: \.npy, \.pcd, \.ply, \.txt, \.xyz"):
        write_points(tmp_path / "cloud.obj", XYZ)
    with pytest.raises(ConfigError, match="float32 or float64"):
        write_points(tmp_path / "cloud.ply", XYZ, dtype="int32")
    with pytest.raises(PointCloudError, match=r"shape \(4,\)"):
        write_points(tmp_path / "cloud.ply", np.zeros(4))
    (tmp_path / "taken").write_text("a file where a folder should be")
    with pytest.raises(InputFileError, match="cannot write"):
        write_points(tmp_path / "taken" / "cloud.ply", XYZ)


# ---------------------------------------------------------------------------
# transforms
# ---------------------------------------------------------------------------
def random_transform(seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3) * 123.456
    return T


def test_transform_round_trip_is_exact_with_header(tmp_path):
    T = random_transform()
    path = write_transform(tmp_path / "T.txt", T)
    lines = path.read_text().splitlines()
    assert lines[0] == TRANSFORM_HEADER == "# T_target_source: maps source points into the target frame"
    assert len(lines) == 5 and all(len(line.split()) == 4 for line in lines[1:])
    np.testing.assert_array_equal(read_transform(path), T)
    assert [p.name for p in tmp_path.iterdir()] == ["T.txt"]


def test_read_transform_accepts_comments_blank_lines_and_commas(tmp_path):
    path = tmp_path / "T.csv"
    path.write_text("# from a calibration\n\n1, 0, 0, 1.5\n0,1,0,2\n# middle comment\n0 0 1 3\n0 0 0 1\n")
    expected = np.eye(4)
    expected[:3, 3] = [1.5, 2, 3]
    np.testing.assert_array_equal(read_transform(path), expected)


@pytest.mark.parametrize("content, problem", [
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "got 3 rows of lengths [4, 4, 4]"),
    ("1 0 0\n0 1 0\n0 0 1\n0 0 0\n", "got 4 rows of lengths [3, 3, 3, 3]"),
    ("1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n", "non-numeric value in line 3"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", "NaN/Inf"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row must be 0 0 0 1"),
])
def test_read_transform_errors(tmp_path, content, problem):
    path = tmp_path / "T.txt"
    path.write_text(content)
    with pytest.raises(InputFileError) as excinfo:
        read_transform(path)
    assert_message_names(excinfo, path, problem)


def test_read_transform_missing_and_empty(tmp_path):
    with pytest.raises(InputFileError, match="T_missing.txt: transform file not found"):
        read_transform(tmp_path / "T_missing.txt")
    (tmp_path / "T_empty.txt").write_text("")
    with pytest.raises(InputFileError, match="T_empty.txt: the file is empty"):
        read_transform(tmp_path / "T_empty.txt")


def test_write_transform_refuses_a_bad_matrix(tmp_path):
    with pytest.raises(BufferXError, match=r"T\.txt.*finite \(4, 4\).*\(3, 4\)"):
        write_transform(tmp_path / "T.txt", np.zeros((3, 4)))
    assert not (tmp_path / "T.txt").exists()


# ---------------------------------------------------------------------------
# optional formats: LAZ (compressed LAS) and E57 beyond the single-scan round trip
# ---------------------------------------------------------------------------
def test_laz_round_trip(tmp_path):
    laspy = pytest.importorskip("laspy")
    if not laspy.LazBackend.detect_available():
        pytest.skip("no LAZ backend (pip install 'bufferx[las]' brings lazrs)")
    header = laspy.LasHeader(point_format=3, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([500000.0, 4000000.0, 0.0])
    las = laspy.LasData(header)
    xyz = XYZ + header.offsets
    las.x, las.y, las.z = xyz.T
    las.write(str(tmp_path / "cloud.laz"))
    data = (tmp_path / "cloud.laz").read_bytes()
    assert data[:4] == b"LASF" and data[104] & 0x80  # bit 7 of the point format id: LAZ-compressed points
    np.testing.assert_allclose(read_points(tmp_path / "cloud.laz"), xyz, rtol=0, atol=1e-9)


def test_laz_without_a_decompressor_gives_the_install_hint(tmp_path, monkeypatch):
    laspy = pytest.importorskip("laspy")
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
    path = tmp_path / "cloud.laz"
    path.write_bytes(b"LASF")
    with pytest.raises(MissingDependencyError, match=r"lazrs.*pip install 'bufferx\[las\]'"):
        read_points(path)


def test_e57_with_two_scans_merges_them_in_the_common_frame(tmp_path):
    pye57 = pytest.importorskip("pye57")
    writer = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    for shift in ([0.0, 0.0, 0.0], [10.0, 0.0, 0.0]):
        writer.write_scan_raw({"cartesianX": XYZ[:, 0], "cartesianY": XYZ[:, 1], "cartesianZ": XYZ[:, 2]},
                              translation=np.array(shift), rotation=np.array([1.0, 0.0, 0.0, 0.0]))
    writer.close()
    np.testing.assert_array_equal(read_points(tmp_path / "two.e57"), np.vstack([XYZ, XYZ + [10, 0, 0]]))


def test_corrupt_e57(tmp_path):
    pytest.importorskip("pye57")
    path = tmp_path / "junk.e57"
    path.write_bytes(b"ASTM-E57 but not really" * 4)
    with pytest.raises(InputFileError) as excinfo:
        read_points(path)
    assert_message_names(excinfo, path, "not a readable E57")
