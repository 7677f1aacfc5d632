"""PLY: the reader (ascii, binary little / big endian; any elements before the vertices, list
properties included) and the writer's bytes (binary little endian x, y, z)."""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np

from ..errors import InputFileError
from .common import ascii_rows, fail, loadtxt, truncated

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
        raise fail(path, f"corrupt PLY header: unknown property type '{name}' in line '{line}'")
    return _PLY_TYPES[name]


def _parse_ply_header(path: Path, data: bytes) -> tuple[str, list[_PlyElement], int]:
    """-> (format, elements in file order, byte offset of the body)."""
    if not data.startswith(b"ply"):
        raise fail(path, "corrupt PLY header: the first line must be 'ply'")
    match = re.search(rb"(?:^|\n)end_header[ \t]*\r?\n", data)
    if match is None:
        raise fail(path, "corrupt PLY header: no 'end_header' line")
    try:
        header = data[: match.start()].decode("ascii")
    except UnicodeDecodeError:
        raise fail(path, "corrupt PLY header: it contains non-ASCII bytes") from None
    fmt = None
    elements: list[tuple[str, int, list[_PlyProperty]]] = []
    for line in header.splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "format" and len(words) == 3:
            if words[1] not in _PLY_ENDIAN:
                raise fail(path, f"corrupt PLY header: unsupported format '{words[1]}' "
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
            raise fail(path, f"corrupt PLY header: cannot parse line '{line}'")
    if fmt is None:
        raise fail(path, "corrupt PLY header: no valid 'format ascii|binary_little_endian|binary_big_endian 1.0' line")
    return fmt, [_PlyElement(n, c, tuple(p)) for n, c, p in elements], match.end()


def _vertex_element(path: Path, elements: list[_PlyElement]) -> int:
    """Index of the vertex element, checked to have scalar x, y, z."""
    index = next((i for i, e in enumerate(elements) if e.name == "vertex"), None)
    if index is None:
        names = ", ".join(e.name for e in elements) or "none"
        raise fail(path, f"PLY has no 'vertex' element (elements: {names})")
    vertex = elements[index]
    for axis in "xyz":
        i = vertex.index_of(axis)
        if i is None or vertex.properties[i].count_dtype is not None:
            names = ", ".join(p.name for p in vertex.properties) or "none"
            raise fail(path, f"PLY vertex element has no scalar '{axis}' property (properties: {names})")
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
        return truncated(path, element.count, held)
    return fail(path, f"truncated: header promises {element.count} '{element.name}' items "
                      f"before the vertices but the file holds only {held}")


def _read_ascii_ply_vertices(path: Path, body: bytes, elements: list[_PlyElement], vertex_index: int) -> np.ndarray:
    # One item per line: skip the lines of the elements written before the vertices.
    skip = sum(e.count for e in elements[:vertex_index])
    vertex = elements[vertex_index]
    vertex_lines = ascii_rows(path, body, skip, vertex.count, "elements")
    wanted = tuple(vertex.index_of(axis) for axis in "xyz")
    if vertex.has_lists:
        return _ascii_items_with_lists(path, vertex_lines, vertex, wanted)
    try:
        points = loadtxt(BytesIO(b"\n".join(vertex_lines)), dtype=np.float64, usecols=wanted, ndmin=2, comments=None)
    except ValueError as exc:
        raise fail(path, f"non-numeric or malformed ASCII vertex data: {exc}") from None
    if len(points) < vertex.count:  # blank lines among the vertices
        raise truncated(path, vertex.count, len(points))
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
            raise fail(path, f"non-numeric or malformed ASCII vertex data in vertex line {row + 1}: {line[:80]!r}") from None
    return out


def read_ply(path: Path) -> np.ndarray:
    """The x, y, z of the vertex element of a PLY file -> (N, 3) float64."""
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


def ply_payload(points: np.ndarray, dtype: np.dtype) -> bytes:
    """(N, 3) points -> the bytes of a binary little-endian PLY of x, y, z in ``dtype`` (float32 / float64)."""
    kind = "float" if dtype == np.float32 else "double"
    header = ("ply\nformat binary_little_endian 1.0\ncomment written by bufferx\n"
              f"element vertex {len(points)}\n"
              + "".join(f"property {kind} {axis}\n" for axis in "xyz") + "end_header\n")
    return header.encode("ascii") + points.astype("<" + dtype.str[1:]).tobytes()
