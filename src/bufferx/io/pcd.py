"""PCD: the reader (ascii, binary, binary_compressed), its LZF decompressor, and the writer's
bytes (binary x, y, z)."""
from __future__ import annotations

import struct
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import numpy as np

from .common import ascii_rows, fail, loadtxt, truncated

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
            raise fail(path, "corrupt PCD header: non-ASCII bytes before the DATA line") from None
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        entries[key.upper()] = values
        if key.upper() == "DATA":
            break
    if "DATA" not in entries:
        raise fail(path, "corrupt PCD header: no 'DATA ascii|binary|binary_compressed' line")
    for key in ("FIELDS", "SIZE", "TYPE"):
        if key not in entries:
            raise fail(path, f"corrupt PCD header: no {key} line")
    fields = tuple(entries["FIELDS"])
    sizes, types = entries["SIZE"], [t.upper() for t in entries["TYPE"]]
    counts = entries.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise fail(path, f"corrupt PCD header: FIELDS/SIZE/TYPE/COUNT have different lengths "
                         f"({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})")
    try:
        sizes_i, counts_i = [int(s) for s in sizes], [int(c) for c in counts]
        if "POINTS" in entries:
            n_points = int(entries["POINTS"][0])
        else:
            n_points = int(entries["WIDTH"][0]) * int(entries.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError, KeyError):
        raise fail(path, "corrupt PCD header: SIZE/COUNT/POINTS/WIDTH/HEIGHT must be integers "
                         "and POINTS or WIDTH must be given") from None
    dtypes = []
    for name, t, s in zip(fields, types, sizes_i):
        if (t, s) not in _PCD_TYPES:
            raise fail(path, f"corrupt PCD header: field '{name}' has unsupported TYPE {t} with SIZE {s}")
        dtypes.append(_PCD_TYPES[(t, s)])
    kind = entries["DATA"][0].lower() if entries["DATA"] else ""
    if kind not in ("ascii", "binary", "binary_compressed"):
        raise fail(path, f"corrupt PCD header: DATA must be ascii, binary or binary_compressed (got '{kind}')")
    if n_points < 0 or min(counts_i, default=1) < 1:
        raise fail(path, "corrupt PCD header: negative POINTS or a COUNT below 1")
    return _PcdHeader(fields, tuple(dtypes), tuple(counts_i), n_points, kind, position)


def _pcd_xyz_indices(path: Path, header: _PcdHeader) -> tuple[int, int, int]:
    missing = [axis for axis in "xyz" if axis not in header.fields]
    if missing:
        raise fail(path, f"PCD has no {'/'.join(missing)} field (fields: {' '.join(header.fields)})")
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


def read_pcd(path: Path) -> np.ndarray:
    """The x, y, z fields of a PCD file -> (N, 3) float64."""
    data = path.read_bytes()
    header = _parse_pcd_header(path, data)
    axes = _pcd_xyz_indices(path, header)
    n, step = header.points, header.point_step
    body = memoryview(data)[header.body_offset :]
    if header.data == "ascii":
        return _read_pcd_ascii(path, bytes(body), header, axes)
    if header.data == "binary":
        if n * step > len(body):
            raise truncated(path, n, len(body) // max(step, 1))
        offsets = np.cumsum([0] + [header.field_bytes(i) for i in range(len(header.fields))])
        dtype = np.dtype({"names": ["x", "y", "z"], "formats": ["<" + header.dtypes[i] for i in axes],
                          "offsets": [int(offsets[i]) for i in axes], "itemsize": step})
        records = np.frombuffer(body, dtype=dtype, count=n)
        return np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64)
    return _read_pcd_compressed(path, body, header, axes)


def _read_pcd_ascii(path: Path, body: bytes, header: _PcdHeader, axes: tuple[int, ...]) -> np.ndarray:
    first_column = np.cumsum([0, *header.counts])
    rows = ascii_rows(path, body, 0, header.points, "data")
    try:
        points = loadtxt(BytesIO(b"\n".join(rows)), dtype=np.float64, usecols=[int(first_column[i]) for i in axes],
                           ndmin=2, comments="#")
    except ValueError as exc:
        raise fail(path, f"non-numeric or malformed ASCII PCD data: {exc}") from None
    if len(points) < header.points:
        raise truncated(path, header.points, len(points))
    return points


def _read_pcd_compressed(path: Path, body: memoryview, header: _PcdHeader, axes: tuple[int, ...]) -> np.ndarray:
    n, step = header.points, header.point_step
    if len(body) < 8:
        raise fail(path, f"truncated: header promises {n} points but the compressed block has no size fields")
    compressed_size, raw_size = struct.unpack_from("<II", body, 0)
    if 8 + compressed_size > len(body):
        raise fail(path, f"truncated: header promises {n} points in a compressed block of {compressed_size} bytes "
                         f"but the file holds only {len(body) - 8} bytes of it")
    if raw_size < n * step:
        raise truncated(path, n, raw_size // max(step, 1))
    try:
        raw = lzf_decompress(bytes(body[8 : 8 + compressed_size]), raw_size)
    except ValueError as exc:
        raise fail(path, f"corrupt binary_compressed data: {exc}") from None
    # Decompressed layout is one block per field ("structure of arrays"), n values each.
    block_start = np.cumsum([0] + [header.field_bytes(i) * n for i in range(len(header.fields))])
    columns = []
    for i in axes:
        values = np.frombuffer(raw, dtype="<" + header.dtypes[i], count=n * header.counts[i], offset=int(block_start[i]))
        columns.append(values.reshape(n, header.counts[i])[:, 0])
    return np.column_stack(columns).astype(np.float64)


def pcd_payload(points: np.ndarray, dtype: np.dtype) -> bytes:
    """(N, 3) points -> the bytes of a binary PCD (v0.7) of x, y, z in ``dtype`` (float32 / float64)."""
    size = dtype.itemsize
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
              f"SIZE {size} {size} {size}\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(points)}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\nDATA binary\n")
    return header.encode("ascii") + points.astype("<" + dtype.str[1:]).tobytes()
