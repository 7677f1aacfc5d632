"""Point-cloud files in and out, and the hygiene every input goes through.

Readers return (N, 3) float64 xyz (extra columns ignored) and raise ``InputFileError``
naming the file and the problem. ``as_points`` turns anything a user may hand us
(path, array, torch tensor, open3d cloud, nested list) into a validated
``CloudInput`` or raises ``PointCloudError`` naming the input. Writers are atomic:
they write a temporary file in the target folder and ``os.replace`` it.

Formats: PLY (ascii / binary little / big endian), PCD (ascii / binary /
binary_compressed), text (.xyz .txt .csv .pts), .npy / .npz, KITTI .bin
(float32 x, y, z, reflectance), and optionally .las / .laz (laspy) and .e57 (pye57).
``from_open3d`` / ``to_open3d`` convert to and from Open3D point clouds explicitly.
"""
from __future__ import annotations

import contextlib
import os
import re
import struct
import tempfile
import warnings as python_warnings  # aliased: 'warnings' names the hygiene notes below
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np

from .errors import BufferXError, ConfigError, InputFileError, MissingDependencyError, PointCloudError, require

__all__ = [
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "atomic_write",
    "from_open3d",
    "lzf_decompress",
    "read_points",
    "read_transform",
    "to_open3d",
    "write_points",
    "write_transform",
]

TRANSFORM_HEADER = "# T_target_source: maps source points into the target frame"
_TEXT_EXTENSIONS = (".xyz", ".txt", ".csv", ".pts")
_MAX_TEXT_HEADER_LINES = 1000


def _fail(path: Path, problem: str) -> InputFileError:
    # one line: the CLI prints it as is, and some libraries' messages carry a debug dump after a newline
    first_line = next((line.strip() for line in problem.splitlines() if line.strip()), problem)
    return InputFileError(f"{path}: {first_line}")


def _loadtxt(*args: Any, **kwargs: Any) -> np.ndarray:
    """``np.loadtxt`` without its "input contained no data" warning: the callers report an empty body themselves."""
    with python_warnings.catch_warnings():
        python_warnings.simplefilter("ignore", UserWarning)
        return np.loadtxt(*args, **kwargs)


def _truncated(path: Path, promised: int, held: int) -> InputFileError:
    return _fail(path, f"truncated: header promises {promised} points but the file holds only {held}")


# ---------------------------------------------------------------------------
# PLY
# ---------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
_PLY_ENDIAN = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


@dataclass(frozen=True)
class _PlyProperty:
    name: str
    dtype: str  # numpy code of the value (of each list item for lists), e.g. "f4"
    count_dtype: str | None = None  # numpy code of the list length; None for scalars


@dataclass(frozen=True)
class _PlyElement:
    name: str
    count: int
    properties: tuple[_PlyProperty, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)

    def index_of(self, name: str) -> int | None:
        return next((i for i, p in enumerate(self.properties) if p.name == name), None)


def _ply_type(path: Path, name: str, line: str) -> str:
    if name not in _PLY_TYPES:
        raise _fail(path, f"corrupt PLY header: unknown property type '{name}' in line '{line}'")
    return _PLY_TYPES[name]


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int]:
    """-> (format, elements in file order, byte offset of the body)."""
    if not data.startswith(b"ply"):
        raise _fail(path, "corrupt PLY header: the first line must be 'ply'")
    match = re.search(rb"(?:^|\n)end_header[ \t]*\r?\n", data)
    if match is None:
        raise _fail(path, "corrupt PLY header: no 'end_header' line")
    try:
        header = data[: match.start()].decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "corrupt PLY header: it contains non-ASCII bytes") from None
    fmt = None
    elements: list[tuple[str, int, list[_PlyProperty]]] = []
    for line in header.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "format" and len(words) == 3:
            if words[1] not in _PLY_ENDIAN:
                raise _fail(path, f"corrupt PLY header: unsupported format '{words[1]}' "
                                  "(expected ascii, binary_little_endian or binary_big_endian)")
            fmt = words[1]
        elif keyword == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif keyword == "property" and elements and len(words) == 3:
            elements[-1][2].append(_PlyProperty(words[2], _ply_type(path, words[1], line)))
        elif keyword == "property" and elements and len(words) == 5 and words[1] == "list":
            count_dtype = _ply_type(path, words[2], line)
            elements[-1][2].append(_PlyProperty(words[4], _ply_type(path, words[3], line), count_dtype))
        else:
            raise _fail(path, f"corrupt PLY header: cannot parse line '{line}'")
    if fmt is None:
        raise _fail(path, "corrupt PLY header: no valid 'format ascii|binary_little_endian|binary_big_endian 1.0' line")
    return fmt, [_PlyElement(n, c, tuple(p)) for n, c, p in elements], match.end()


def _vertex_element(path: Path, elements: list[_PlyElement]) -> int:
    """Index of the vertex element, checked to have scalar x, y, z."""
    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        names = ", ".join(e.name for e in elements) or "none"
        raise _fail(path, f"PLY has no 'vertex' element (elements: {names})")
    vertex = elements[index]
    for axis in "xyz":
        i = vertex.index_of(axis)
        if i is None or vertex.properties[i].count_dtype is not None:
            names = ", ".join(p.name for p in vertex.properties) or "none"
            raise _fail(path, f"PLY vertex element has no scalar '{axis}' property (properties: {names})")
    return index


def _scalar_record_dtype(props: tuple[_PlyProperty, ...], endian: str, wanted: tuple[int, ...], lengths=None) -> np.dtype:
    """Structured dtype of one element item whose list lengths are ``lengths``; fields "w0".. = ``wanted``."""
    names, formats, offsets, offset = [], [], [], 0
    for i, prop in enumerate(props):
        if prop.count_dtype is not None:
            offset += np.dtype(prop.count_dtype).itemsize + lengths[i] * np.dtype(prop.dtype).itemsize
            continue
        if i in wanted:
            names.append(f"w{wanted.index(i)}")
            formats.append(endian + prop.dtype)
            offsets.append(offset)
        offset += np.dtype(prop.dtype).itemsize
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": offset})


def _list_lengths_dtype(props: tuple[_PlyProperty, ...], endian: str, lengths: dict[int, int]) -> np.dtype:
    """Structured dtype exposing the list-length fields ("n<i>") of one item with fixed list lengths."""
    names, formats, offsets, offset = [], [], [], 0
    for i, prop in enumerate(props):
        if prop.count_dtype is not None:
            names.append(f"n{i}")
            formats.append(endian + prop.count_dtype)
            offsets.append(offset)
            offset += np.dtype(prop.count_dtype).itemsize + lengths[i] * np.dtype(prop.dtype).itemsize
        else:
            offset += np.dtype(prop.dtype).itemsize
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": offset})


def _walk_binary_items(buf: bytes, offset: int, element: _PlyElement, endian: str, wanted: tuple[int, ...], count: int):
    """Item-by-item walk (any list lengths): -> (values (count, len(wanted)) float64, end offset, items read)."""
    # a lying header must not allocate for more items than the bytes left can hold (empty lists)
    smallest_item = sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in element.properties)
    values = np.empty((min(count, (len(buf) - offset) // max(smallest_item, 1) + 1), len(wanted)), dtype=np.float64)
    steps = []  # (output column or None, value struct, list-length struct or None) per property
    for i, prop in enumerate(element.properties):
        value_struct = struct.Struct(endian + _STRUCT_CODES[prop.dtype])
        count_struct = struct.Struct(endian + _STRUCT_CODES[prop.count_dtype]) if prop.count_dtype else None
        steps.append((wanted.index(i) if i in wanted else None, value_struct, count_struct))
    end = len(buf)
    for item in range(count):
        for column, value_struct, count_struct in steps:
            if count_struct is None:
                if offset + value_struct.size > end:
                    return values[:item], offset, item
                if column is not None:
                    values[item, column] = value_struct.unpack_from(buf, offset)[0]
                offset += value_struct.size
            else:
                if offset + count_struct.size > end:
                    return values[:item], offset, item
                length = count_struct.unpack_from(buf, offset)[0]
                offset += count_struct.size + length * value_struct.size
        if offset > end:
            return values[:item], offset, item
    return values, offset, count


def _read_binary_element(path: Path, buf: bytes, offset: int, element: _PlyElement, endian: str, wanted: tuple[int, ...]):
    """Values of the ``wanted`` scalar properties (count, len(wanted)) and the offset past the element."""
    available = len(buf) - offset
    if not element.has_lists:
        dtype = _scalar_record_dtype(element.properties, endian, wanted)
        if element.count * dtype.itemsize > available:
            raise _truncated_element(path, element, available // max(dtype.itemsize, 1))
        return _fields_of(buf, offset, dtype, element.count, wanted), offset + element.count * dtype.itemsize
    if element.count == 0:
        return np.empty((0, len(wanted))), offset
    # Fast path: every item has the lengths of the first (triangle meshes, range grids of 0/1).
    _, _, got = _walk_binary_items(buf, offset, element, endian, (), 1)
    if got == 1:
        lengths = _first_item_list_lengths(buf, offset, element, endian)
        lengths_dtype = _list_lengths_dtype(element.properties, endian, lengths)
        if element.count * lengths_dtype.itemsize <= available:
            heads = np.frombuffer(buf, dtype=lengths_dtype, count=element.count, offset=offset)
            if all(np.all(heads[f"n{i}"] == n) for i, n in lengths.items()):
                dtype = _scalar_record_dtype(element.properties, endian, wanted, lengths)
                return _fields_of(buf, offset, dtype, element.count, wanted), offset + element.count * dtype.itemsize
    values, end, got = _walk_binary_items(buf, offset, element, endian, wanted, element.count)
    if got < element.count:
        raise _truncated_element(path, element, got)
    return values, end


def _first_item_list_lengths(buf: bytes, offset: int, element: _PlyElement, endian: str) -> dict[int, int]:
    lengths = {}
    for i, prop in enumerate(element.properties):
        if prop.count_dtype is None:
            offset += np.dtype(prop.dtype).itemsize
        else:
            count_struct = struct.Struct(endian + _STRUCT_CODES[prop.count_dtype])
            lengths[i] = count_struct.unpack_from(buf, offset)[0]
            offset += count_struct.size + lengths[i] * np.dtype(prop.dtype).itemsize
    return lengths


def _fields_of(buf: bytes, offset: int, dtype: np.dtype, count: int, wanted: tuple[int, ...]) -> np.ndarray:
    """The "w<k>" fields of ``count`` records of ``dtype`` at ``offset`` -> (count, len(wanted)) float64."""
    out = np.empty((count, len(wanted)), dtype=np.float64)
    if wanted and count:
        records = np.frombuffer(buf, dtype=dtype, count=count, offset=offset)
        for k in range(len(wanted)):
            out[:, k] = records[f"w{k}"]
    return out


def _truncated_element(path: Path, element: _PlyElement, held: int) -> InputFileError:
    if element.name == "vertex":
        return _truncated(path, element.count, held)
    return _fail(path, f"truncated: header promises {element.count} '{element.name}' items "
                       f"before the vertices but the file holds only {held}")


def _ascii_rows(path: Path, body: bytes, skip: int, n: int, what: str) -> list[bytes]:
    """The ``n`` lines after ``skip`` lines of ``body``; ``InputFileError`` if the file ends before them."""
    parts = body.split(b"\n", skip + n)
    rows = parts[skip : skip + n]
    if len(rows) < n or (rows and not rows[-1].strip()):
        if len(parts) <= skip:
            raise _fail(path, f"truncated: the file ends inside the {what} before the vertices")
        complete = sum(1 for row in rows[:-1] if row.strip())  # the last part may be a cut-off line
        raise _truncated(path, n, complete)
    return rows


def _read_ascii_ply_vertices(path: Path, body: bytes, elements: list[_PlyElement], vertex_index: int) -> np.ndarray:
    # One item per line: skip the lines of the elements written before the vertices.
    skip = sum(e.count for e in elements[:vertex_index])
    vertex = elements[vertex_index]
    vertex_lines = _ascii_rows(path, body, skip, vertex.count, "elements")
    wanted = tuple(vertex.index_of(axis) for axis in "xyz")
    if vertex.has_lists:
        return _ascii_items_with_lists(path, vertex_lines, vertex, wanted)
    try:
        points = _loadtxt(BytesIO(b"\n".join(vertex_lines)), dtype=np.float64, usecols=wanted, ndmin=2, comments=None)
    except ValueError as exc:
        raise _fail(path, f"non-numeric or malformed ASCII vertex data: {exc}") from None
    if len(points) < vertex.count:  # blank lines among the vertices
        raise _truncated(path, vertex.count, len(points))
    return points


def _ascii_items_with_lists(path: Path, lines: list[bytes], element: _PlyElement, wanted: tuple[int, ...]) -> np.ndarray:
    out = np.empty((len(lines), len(wanted)), dtype=np.float64)
    for row, line in enumerate(lines):
        tokens, position = line.split(), 0
        try:
            for i, prop in enumerate(element.properties):
                if prop.count_dtype is None:
                    if i in wanted:
                        out[row, wanted.index(i)] = float(tokens[position])
                    position += 1
                else:
                    position += 1 + int(tokens[position])
        except (ValueError, IndexError):
            raise _fail(path, f"non-numeric or malformed ASCII vertex data in vertex line {row + 1}: {line[:80]!r}") from None
    return out


def _read_ply(path: Path) -> np.ndarray:
    data = path.read_bytes()
    fmt, elements, body_offset = _parse_ply_header(path, data)
    vertex_index = _vertex_element(path, elements)
    vertex = elements[vertex_index]
    if fmt == "ascii":
        return _read_ascii_ply_vertices(path, data[body_offset:], elements, vertex_index)
    endian = _PLY_ENDIAN[fmt]
    offset = body_offset
    for element in elements[:vertex_index]:
        _, offset = _read_binary_element(path, data, offset, element, endian, ())
    wanted = tuple(vertex.index_of(axis) for axis in "xyz")
    points, _ = _read_binary_element(path, data, offset, vertex, endian, wanted)
    return points


# ---------------------------------------------------------------------------
# PCD
# ---------------------------------------------------------------------------
_PCD_TYPES = {("F", 2): "f2", ("F", 4): "f4", ("F", 8): "f8",
              ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


@dataclass(frozen=True)
class _PcdHeader:
    fields: tuple[str, ...]
    dtypes: tuple[str, ...]  # numpy code per field
    counts: tuple[int, ...]
    points: int
    data: str  # ascii / binary / binary_compressed
    body_offset: int

    def field_bytes(self, i: int) -> int:
        return np.dtype(self.dtypes[i]).itemsize * self.counts[i]

    @property
    def point_step(self) -> int:
        return sum(self.field_bytes(i) for i in range(len(self.fields)))


def _parse_pcd_header(path: Path, data: bytes) -> _PcdHeader:
    entries: dict[str, list[str]] = {}
    position = 0
    for _ in range(200):  # a PCD header is about a dozen lines
        newline = data.find(b"\n", position)
        if newline < 0:
            break
        raw = data[position:newline]
        position = newline + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _fail(path, "corrupt PCD header: non-ASCII bytes before the DATA line") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "DATA" not in entries:
        raise _fail(path, "corrupt PCD header: no 'DATA ascii|binary|binary_compressed' line")
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in entries:
            raise _fail(path, f"corrupt PCD header: no {key} line")
    fields = tuple(entries["FIELDS"])
    sizes, types = entries["SIZE"], [t.upper() for t in entries["TYPE"]]
    counts = entries.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise _fail(path, f"corrupt PCD header: FIELDS/SIZE/TYPE/COUNT have different lengths "
                          f"({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})")
    try:
        sizes_i, counts_i = [int(s) for s in sizes], [int(c) for c in counts]
        if "POINTS" in entries:
            n_points = int(entries["POINTS"][0])
        else:
            n_points = int(entries["WIDTH"][0]) * int(entries.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError, KeyError):
        raise _fail(path, "corrupt PCD header: SIZE/COUNT/POINTS/WIDTH/HEIGHT must be integers "
                          "and POINTS or WIDTH must be given") from None
    dtypes = []
    for name, t, s in zip(fields, types, sizes_i):
        if (t, s) not in _PCD_TYPES:
            raise _fail(path, f"corrupt PCD header: field '{name}' has unsupported TYPE {t} with SIZE {s}")
        dtypes.append(_PCD_TYPES[(t, s)])
    kind = entries["DATA"][0].lower() if entries["DATA"] else ""
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise _fail(path, f"corrupt PCD header: DATA must be ascii, binary or binary_compressed (got '{kind}')")
    if n_points < 0 or min(counts_i, default=1) < 1:
        raise _fail(path, "corrupt PCD header: negative POINTS or a COUNT below 1")
    return _PcdHeader(fields, tuple(dtypes), tuple(counts_i), n_points, kind, position)


def _pcd_xyz_indices(path: Path, header: _PcdHeader) -> tuple[int, int, int]:
    missing = [axis for axis in "xyz" if axis not in header.fields]
    if missing:
        raise _fail(path, f"PCD has no {'/'.join(missing)} field (fields: {' '.join(header.fields)})")
    return tuple(header.fields.index(axis) for axis in "xyz")


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF block (liblzf format, as in PCD binary_compressed) of known output size.

    Control byte c < 32: copy c + 1 literal bytes. Otherwise a back reference of
    length (c >> 5) + 2 (7 means one more length byte follows) at distance
    ((c & 31) << 8) + next byte + 1. Raises ``ValueError`` on a corrupt stream.
    """
    out = bytearray()
    ip, n = 0, len(data)
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n:
                raise ValueError("LZF literal run goes past the end of the input")
            out += data[ip : ip + length]
            ip += length
        else:
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    raise ValueError("LZF back reference is cut off")
                length += data[ip]
                ip += 1
            if ip >= n:
                raise ValueError("LZF back reference is cut off")
            distance = ((ctrl & 0x1F) << 8) + data[ip] + 1
            ip += 1
            length += 2
            start = len(out) - distance
            if start < 0:
                raise ValueError("LZF back reference points before the start of the output")
            if distance >= length:
                out += out[start : start + length]
            else:  # overlapping copy repeats the last `distance` bytes
                out += (out[start:] * (length // distance + 1))[:length]
        if len(out) > expected_size:
            raise ValueError(f"LZF output exceeds the expected {expected_size} bytes")
    if len(out) != expected_size:
        raise ValueError(f"LZF output has {len(out)} bytes, expected {expected_size}")
    return bytes(out)


def _read_pcd(path: Path) -> np.ndarray:
    data = path.read_bytes()
    header = _parse_pcd_header(path, data)
    axes = _pcd_xyz_indices(path, header)
    n, step = header.points, header.point_step
    body = memoryview(data)[header.body_offset :]
    if header.data == "ascii":
        return _read_pcd_ascii(path, bytes(body), header, axes)
    if header.data == "binary":
        if n * step > len(body):
            raise _truncated(path, n, len(body) // max(step, 1))
        offsets = np.cumsum([0] + [header.field_bytes(i) for i in range(len(header.fields))])
        dtype = np.dtype({"names": ["x", "y", "z"], "formats": ["<" + header.dtypes[i] for i in axes],
                          "offsets": [int(offsets[i]) for i in axes], "itemsize": step})
        records = np.frombuffer(body, dtype=dtype, count=n)
        return np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64)
    return _read_pcd_compressed(path, body, header, axes)


def _read_pcd_ascii(path: Path, body: bytes, header: _PcdHeader, axes: tuple[int, ...]) -> np.ndarray:
    first_column = np.cumsum([0, *header.counts])
    rows = _ascii_rows(path, body, 0, header.points, "data")
    try:
        points = _loadtxt(BytesIO(b"\n".join(rows)), dtype=np.float64, usecols=[int(first_column[i]) for i in axes],
                            ndmin=2, comments="#")
    except ValueError as exc:
        raise _fail(path, f"non-numeric or malformed ASCII PCD data: {exc}") from None
    if len(points) < header.points:
        raise _truncated(path, header.points, len(points))
    return points


def _read_pcd_compressed(path: Path, body: memoryview, header: _PcdHeader, axes: tuple[int, ...]) -> np.ndarray:
    n, step = header.points, header.point_step
    if len(body) < 8:
        raise _fail(path, f"truncated: header promises {n} points but the compressed block has no size fields")
    compressed_size, raw_size = struct.unpack_from("<II", body, 0)
    if 8 + compressed_size > len(body):
        raise _fail(path, f"truncated: header promises {n} points in a compressed block of {compressed_size} bytes "
                          f"but the file holds only {len(body) - 8} bytes of it")
    if raw_size < n * step:
        raise _truncated(path, n, raw_size // max(step, 1))
    try:
        raw = lzf_decompress(bytes(body[8 : 8 + compressed_size]), raw_size)
    except ValueError as exc:
        raise _fail(path, f"corrupt binary_compressed data: {exc}") from None
    # Decompressed layout is one block per field ("structure of arrays"), n values each.
    block_start = np.cumsum([0] + [header.field_bytes(i) * n for i in range(len(header.fields))])
    columns = []
    for i in axes:
        values = np.frombuffer(raw, dtype="<" + header.dtypes[i], count=n * header.counts[i], offset=int(block_start[i]))
        columns.append(values.reshape(n, header.counts[i])[:, 0])
    return np.column_stack(columns).astype(np.float64)


# ---------------------------------------------------------------------------
# text, numpy, KITTI, optional LAS / E57
# ---------------------------------------------------------------------------
def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_text(path: Path) -> np.ndarray:
    data = path.read_bytes()
    position, line_number, data_line = 0, 0, None
    while position < len(data) and line_number < _MAX_TEXT_HEADER_LINES:
        newline = data.find(b"\n", position)
        end = len(data) if newline < 0 else newline
        line = data[position:end].decode("latin-1").strip()
        line_number += 1
        # Header lines are non-numeric text (or a lone count as in .pts); the first other line is data.
        tokens = [t for t in re.split(r"[,\s]+", line) if t]
        lone_count = len(tokens) == 1 and tokens[0].isdigit()
        is_header = not tokens or line.startswith(("#", "//")) or lone_count or not any(map(_is_number, tokens))
        if not is_header:
            data_line = line
            break
        position = end + 1
    if data_line is None:
        if position >= len(data):
            raise _fail(path, "the file holds no numeric rows (only header or blank lines)")
        raise _fail(path, f"non-numeric data: no numeric row in the first {_MAX_TEXT_HEADER_LINES} lines")
    delimiter = "," if "," in data_line else None
    try:
        return _loadtxt(BytesIO(data[position:]), dtype=np.float64, delimiter=delimiter, usecols=(0, 1, 2),
                          ndmin=2, comments="#")
    except ValueError as exc:
        raise _fail(path, f"non-numeric or malformed data (rows counted from line {line_number}, "
                          f"the first data line): {exc}") from None


def _array_to_points(path: Path, array: np.ndarray, what: str) -> np.ndarray:
    if array.dtype.names and {"x", "y", "z"} <= set(array.dtype.names) and array.ndim == 1:
        try:
            return np.column_stack([array["x"], array["y"], array["z"]]).astype(np.float64)
        except (ValueError, TypeError):
            raise _fail(path, f"{what} has non-numeric x/y/z fields ({array.dtype})") from None
    if array.ndim != 2 or array.shape[1] < 3:
        raise _fail(path, f"{what} has shape {array.shape}; expected (N, >=3) with x, y, z in the first columns")
    if array.dtype.kind not in "iuf":
        raise _fail(path, f"{what} has non-numeric dtype {array.dtype}")
    return np.array(array[:, :3], dtype=np.float64)


def _read_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # ValueError, EOFError, and a garbled header's tokenize.TokenError / SyntaxError
        raise _fail(path, f"not a readable .npy array (corrupt, truncated or holding Python objects): {exc}") from None
    return _array_to_points(path, array, "the array")


def _read_npz(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = list(archive.keys())
            key = next((k for k in ("points", "xyz") if k in keys), keys[0] if len(keys) == 1 else None)
            if key is None:
                raise _fail(path, f"no 'points' or 'xyz' array and not exactly one array (arrays: {', '.join(keys) or 'none'})")
            array = archive[key]
    except InputFileError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, ValueError, EOFError, ...
        raise _fail(path, f"not a readable .npz archive: {exc}") from None
    return _array_to_points(path, array, f"array '{key}'")


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16:
        raise _fail(path, f"size {size} bytes is not a multiple of 16; a KITTI .bin holds float32 "
                          "x, y, z, reflectance per point")
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)


def _read_las(path: Path) -> np.ndarray:
    laspy = require("laspy", "las", f"reading {path.suffix} files")
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        # laspy alone reads only uncompressed LAS; without this the error would call a good file unreadable.
        raise MissingDependencyError(f"{path}: reading .laz files needs a LAZ decompressor (lazrs); "
                                     "install it with: pip install 'bufferx[las]'")
    try:
        las = laspy.read(str(path))
    except Exception as exc:  # laspy raises its own LaspyException and plain OSErrors
        raise _fail(path, f"not a readable LAS/LAZ file: {exc}") from None
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)


def _read_e57(path: Path) -> np.ndarray:
    pye57 = require("pye57", "e57", "reading .e57 files")
    try:
        e57 = pye57.E57(str(path))
        # All scans, each placed in the file's common frame by its pose.
        scans = [e57.read_scan(i, ignore_missing_fields=True, transform=True) for i in range(e57.scan_count)]
    except Exception as exc:  # pye57 raises RuntimeError/E57Exception variants
        raise _fail(path, f"not a readable E57 file with cartesian points: {exc}") from None
    if not scans:
        return np.empty((0, 3))
    return np.concatenate([np.column_stack([s["cartesianX"], s["cartesianY"], s["cartesianZ"]]) for s in scans]).astype(np.float64)


_READERS: dict[str, Callable[[Path], np.ndarray]] = {
    ".ply": _read_ply,
    ".pcd": _read_pcd,
    **{ext: _read_text for ext in _TEXT_EXTENSIONS},
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".bin": _read_kitti_bin,
    ".las": _read_las,
    ".laz": _read_las,
    ".e57": _read_e57,
}
READ_EXTENSIONS: tuple[str, ...] = tuple(sorted(_READERS))
WRITE_EXTENSIONS: tuple[str, ...] = (".npy", ".pcd", ".ply", ".txt", ".xyz")


def _check_readable_file(path: Path, what: str) -> None:
    try:
        if not path.exists():
            raise InputFileError(f"{path}: {what} not found")
        if path.is_dir():
            raise InputFileError(f"{path}: is a directory, not a {what}")
        if path.stat().st_size == 0:
            raise InputFileError(f"{path}: the file is empty (0 bytes)")
    except OSError as exc:  # e.g. a folder on the way that we may not enter
        raise InputFileError(f"{path}: cannot read the file: {exc.strerror or exc}") from None


def read_points(path: str | os.PathLike) -> np.ndarray:
    """Read a point-cloud file -> (N, 3) float64 xyz, N >= 1 (non-finite rows kept; ``as_points`` drops them).

    The format follows the extension, case-insensitively: see ``READ_EXTENSIONS``.
    Raises ``InputFileError`` naming the file and the problem.
    """
    path = Path(path)
    _check_readable_file(path, "point-cloud file")
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise InputFileError(f"{path}: unknown point-cloud extension '{path.suffix}'; "
                             f"supported: {', '.join(READ_EXTENSIONS)}")
    try:
        with np.errstate(all="ignore"):  # garbage bytes may hold signalling NaNs; as_points drops non-finite rows
            points = reader(path)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the file: {exc}") from None
    if len(points) == 0:
        raise InputFileError(f"{path}: the file holds no points")
    return np.ascontiguousarray(points, dtype=np.float64)


# ---------------------------------------------------------------------------
# Open3D interop (as_points accepts open3d clouds directly; these convert explicitly)
# ---------------------------------------------------------------------------
def from_open3d(cloud: Any) -> np.ndarray:
    """``open3d.geometry.PointCloud`` (or anything with a ``points`` attribute) -> (N, 3) float64 copy.

    A plain conversion: no NaN dropping or degeneracy checks (that is ``as_points``);
    an empty cloud gives a (0, 3) array. Raises ``PointCloudError`` for anything else.
    """
    if not hasattr(cloud, "points"):
        raise PointCloudError(f"from_open3d: expected an open3d PointCloud, got {type(cloud).__name__}")
    points = np.array(cloud.points, dtype=np.float64)  # np.array copies out of open3d's Vector3dVector
    if points.size == 0:
        return np.zeros((0, 3))
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"from_open3d: the cloud's points have shape {points.shape}, expected (N, 3)")
    return points


def to_open3d(points: Any) -> Any:
    """(N, >=3) numeric array (first three columns) -> a new ``open3d.geometry.PointCloud``.

    Needs Open3D (``pip install 'bufferx[open3d]'``); bufferx itself never imports it otherwise.
    """
    o3d = require("open3d", "open3d", "Converting to an Open3D point cloud")
    array = np.asarray(points)
    if array.size == 0:
        array = np.zeros((0, 3))
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "iuf":
        raise PointCloudError(f"to_open3d: expected a numeric (N, >=3) array, got shape {array.shape} "
                              f"and dtype {array.dtype}")
    xyz = np.ascontiguousarray(array[:, :3], dtype=np.float64)  # Vector3dVector wants contiguous float64
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))


# ---------------------------------------------------------------------------
# writers (atomic)
# ---------------------------------------------------------------------------
def _new_file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def atomic_write(path: str | os.PathLike, data: bytes | str | Callable[[BinaryIO], None]) -> Path:
    """Write a file so that readers see the old content or the new, never half of it; returns the path.

    ``data``: bytes, text (written as UTF-8) or a function that writes to a binary handle
    (``lambda f: torch.save(obj, f)``, ``lambda f: fig.savefig(f, format="png")``). It goes to
    a temporary file in ``path``'s folder (same file system, so the rename is atomic), is
    fsynced, then ``os.replace``s ``path``. On any failure, Ctrl-C included, the temporary
    file is removed and an existing ``path`` is left as it was. The package's one atomic
    writer: every file bufferx writes goes through it. Raises ``InputFileError`` for OS errors.
    """
    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    write = data if callable(data) else (lambda handle: handle.write(payload))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write the file: {exc}") from None
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(temporary, _new_file_mode())  # mkstemp makes 0600; give the usual permissions
        os.replace(temporary, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        if isinstance(exc, OSError):
            raise InputFileError(f"{path}: cannot write the file: {exc}") from None
        raise
    _fsync_folder(path.parent)
    return path


_write_atomically = atomic_write  # the earlier private name, kept for code written against it


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (a crash right after it keeps the new file); best effort."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _points_to_write(points: Any) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3 or array.dtype.kind not in "iuf":
        raise PointCloudError(f"points to write: expected a numeric (N, >=3) array, got shape {array.shape} "
                              f"and dtype {array.dtype}")
    return np.asarray(array[:, :3], dtype=np.float64)


def _ply_bytes(points: np.ndarray, dtype: np.dtype) -> bytes:
    kind = "float" if dtype == np.float32 else "double"
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by bufferx\n"
              f"element vertex {len(points)}\n"
              + "".join(f"property {kind} {axis}\n" for axis in "xyz") + "end_header\n")
    return header.encode("ascii") + points.astype("<" + dtype.str[1:]).tobytes()


def _pcd_bytes(points: np.ndarray, dtype: np.dtype) -> bytes:
    size = dtype.itemsize
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
              f"SIZE {size} {size} {size}\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n")
    return header.encode("ascii") + points.astype("<" + dtype.str[1:]).tobytes()


def write_points(path: str | os.PathLike, points: Any, *, dtype: Any = None) -> Path:
    """Write (N, >=3) points (first three columns) atomically; the format follows the extension.

    .ply (binary little endian), .pcd (binary), .npy, .xyz / .txt (space-separated).
    ``dtype`` is float32 or float64; by default float32 for .ply / .pcd and float64
    for .npy and text (text keeps enough digits to round-trip the dtype). Returns the path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_EXTENSIONS:
        raise InputFileError(f"{path}: cannot write extension '{path.suffix}'; supported: {', '.join(WRITE_EXTENSIONS)}")
    if dtype is None:
        dtype = np.float32 if suffix in (".ply", ".pcd") else np.float64
    try:
        dtype = np.dtype(dtype)
    except TypeError:
        dtype = None
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ConfigError(f"write_points dtype must be float32 or float64 (writing {path})")
    xyz = _points_to_write(points)
    if suffix == ".ply":
        payload = _ply_bytes(xyz, dtype)
        atomic_write(path, payload)
    elif suffix == ".pcd":
        payload = _pcd_bytes(xyz, dtype)
        atomic_write(path, payload)
    elif suffix == ".npy":
        atomic_write(path, lambda f: np.save(f, xyz.astype(dtype)))
    else:
        fmt = "%.9g" if dtype == np.float32 else "%.17g"
        atomic_write(path, lambda f: np.savetxt(f, xyz.astype(dtype), fmt=fmt, delimiter=" "))
    return path


def write_transform(path: str | os.PathLike, T_target_source: Any) -> Path:
    """Write a (4, 4) transform atomically as text: a '#' header line, then 4 rows of 4 numbers.

    Numbers use ``repr`` precision so ``read_transform`` gives back the exact floats.
    """
    path = Path(path)
    T = np.asarray(T_target_source, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise BufferXError(f"{path}: a transform to write must be a finite (4, 4) matrix, got shape {T.shape}")
    text = TRANSFORM_HEADER + "\n" + "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in T)
    atomic_write(path, text)
    return path


def parse_transform_text(text: str | None, where: str) -> np.ndarray | None:
    """16 numbers of a row-major 4 x 4 rigid transform on one line (space or comma separated; a
    pairs.csv cell) -> (4, 4) float64, or None for an empty cell.

    Raises ``InputFileError`` naming ``where`` for non-numeric text, a count other than 16, or a
    matrix that is not rigid (last row 0 0 0 1, orthonormal rotation).
    """
    if not (text or "").strip():
        return None
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise InputFileError(f"{where}: T_target_source is not numeric") from None
    if len(values) != 16:
        raise InputFileError(f"{where}: T_target_source holds {len(values)} numbers, expected 16 (row-major 4x4)")
    T = np.array(values).reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R.T @ R, np.eye(3), atol=1e-4):
        raise InputFileError(f"{where}: T_target_source is not a rigid transform")
    return T


def read_transform(path: str | os.PathLike) -> np.ndarray:
    """Read a (4, 4) transform written as 4 rows of 4 numbers (space or comma separated; '#' lines skipped).

    Raises ``InputFileError`` for a missing file, non-numeric values, a shape other
    than 4 x 4, non-finite values, or a last row other than 0 0 0 1.
    """
    path = Path(path)
    _check_readable_file(path, "transform file")
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the file: {exc}") from None
    rows = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append([float(token) for token in re.split(r"[,\s]+", line) if token])
        except ValueError:
            raise InputFileError(f"{path}: non-numeric value in line {line_number}: '{line[:80]}'") from None
    if len(rows) != 4 or any(len(row) != 4 for row in rows):
        raise InputFileError(f"{path}: expected a 4 x 4 matrix (4 rows of 4 numbers), "
                             f"got {len(rows)} rows of lengths {[len(r) for r in rows]}")
    T = np.array(rows, dtype=np.float64)
    if not np.isfinite(T).all():
        raise InputFileError(f"{path}: the transform holds NaN/Inf values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputFileError(f"{path}: the last row must be 0 0 0 1, got {T[3].tolist()}")
    return T
