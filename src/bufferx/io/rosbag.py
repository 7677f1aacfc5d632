"""sensor_msgs/PointCloud2 scans from ROS bags (ROS 1 ``.bag``, ROS 2 sqlite3 / mcap folders), pure Python.

Needs the ``rosbags`` package (``pip install 'bufferx[ros]'``). ``bag_scans(path, topic, every=N)``
lists the messages on a topic (every N-th one), ``read_bag_scan(path, topic, index)`` decodes one:
its x, y, z fields as (K, 3) float64 (FLOAT32 or FLOAT64, either byte order; NaN rows are left for
the input stage to drop). A scan is named ``BAG:TOPIC@INDEX`` (INDEX counts the topic's messages
from 0), the spec every reader accepts (``bufferx.io.read_points``, so ``bufferx register BAG:/points@3 ...``). Used by ``bufferx align``
(tools/align/scans.py); not one of ``read_points``' extensions, since a bag holds many clouds.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import InputFileError, PointCloudError, require

__all__ = ["BAG_SUFFIXES", "bag_scans", "is_bag", "parse_scan_name", "pointcloud2_to_xyz", "read_bag_scan", "scan_name"]

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
_POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def is_bag(path: str | Path) -> bool:
    """A ROS 1 .bag file, a ROS 2 .db3 / .mcap file, or a ROS 2 bag folder (with metadata.yaml)."""
    path = Path(path)
    return path.suffix.lower() in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").is_file())


def scan_name(path: str | Path, topic: str, index: int) -> str:
    return f"{path}:{topic}@{index}"


# BAG:TOPIC@INDEX with a ROS topic (starts with "/") and a message index; the bag part is checked by is_bag
_SCAN_NAME = re.compile(r"^(?P<bag>.+?):(?P<topic>/[^@]*)@(?P<index>\d+)$")


def parse_scan_name(text: str) -> tuple[Path, str, int] | None:
    """``"run.bag:/points@3"`` -> (Path("run.bag"), "/points", 3); None when ``text`` names no bag message."""
    match = _SCAN_NAME.match(str(text))
    if match is None or not is_bag(match["bag"]):
        return None
    return Path(match["bag"]), match["topic"], int(match["index"])


def _bag_dir(path: Path) -> Path:
    """rosbags opens ROS 2 bags by their folder; a .db3 / .mcap file inside one stands for it."""
    if path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        return path.parent
    return path


def _open(path: Path):
    rosbags = require("rosbags.highlevel", "ros", "reading ROS bags")
    typesys = require("rosbags.typesys", "ros", "reading ROS bags")
    if not path.exists():
        raise InputFileError(f"{path}: bag not found")
    store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
    try:
        return rosbags.AnyReader([_bag_dir(path)], default_typestore=store)
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own family; the user sees one line
        raise InputFileError(f"{path}: cannot open the bag: {exc}") from None


def _messages(path: Path, topic: str) -> Iterator[tuple[int, int, object, object]]:
    """(index, timestamp ns, connection, raw) of every message on ``topic``, in time order."""
    reader = _open(path)
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001
        raise InputFileError(f"{path}: cannot open the bag: {exc}") from None
    try:
        connections = [c for c in reader.connections if c.topic == topic]
        if not connections:
            topics = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise InputFileError(f"{path}: no topic {topic!r} in the bag; it has: {', '.join(topics) or 'none'}")
        wrong = [c.msgtype for c in connections if c.msgtype not in _POINTCLOUD2]
        if wrong:
            raise InputFileError(f"{path}: topic {topic!r} holds {wrong[0]}, not sensor_msgs/PointCloud2")
        for index, (connection, timestamp, raw) in enumerate(reader.messages(connections=connections)):
            yield index, timestamp, connection, (reader, raw)
    finally:
        reader.close()


def bag_scans(path: str | Path, topic: str, *, every: int = 1) -> list[tuple[int, int]]:
    """(message index, timestamp ns) of every ``every``-th PointCloud2 message on ``topic``."""
    if every < 1:
        raise InputFileError(f"--every must be at least 1, got {every}")
    found = [(index, stamp) for index, stamp, _, _ in _messages(Path(path), topic) if index % every == 0]
    if not found:
        raise InputFileError(f"{path}: topic {topic!r} has no messages")
    return found


def read_bag_scans(path: str | Path, topic: str, indices: list[int]) -> dict[int, np.ndarray]:
    """{index: (K, 3) float64} of the wanted messages, in one pass over the bag."""
    wanted = set(indices)
    out: dict[int, np.ndarray] = {}
    for index, _, connection, (reader, raw) in _messages(Path(path), topic):
        if index in wanted:
            msg = reader.deserialize(raw, connection.msgtype)
            out[index] = pointcloud2_to_xyz(msg, scan_name(path, topic, index))
            if len(out) == len(wanted):
                break
    missing = wanted - set(out)
    if missing:
        raise InputFileError(f"{path}: topic {topic!r} has no message {min(missing)}")
    return out


def read_bag_scan(path: str | Path, topic: str, index: int) -> np.ndarray:
    """(K, 3) float64 of message ``index`` (0-based) on ``topic``."""
    return read_bag_scans(path, topic, [index])[index]


def pointcloud2_to_xyz(msg, name: str = "PointCloud2") -> np.ndarray:
    """A deserialised sensor_msgs/PointCloud2 -> (height * width, 3) float64 from its x, y, z fields."""
    fields = {f.name: f for f in msg.fields}
    missing = [axis for axis in "xyz" if axis not in fields]
    if missing:
        raise PointCloudError(f"{name}: PointCloud2 has no {'/'.join(missing)} field (fields: {sorted(fields)})")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for axis in "xyz":
        f = fields[axis]
        if f.datatype not in _FIELD_DTYPES:
            raise PointCloudError(f"{name}: PointCloud2 field {axis} has unknown datatype {f.datatype}")
        names.append(axis)
        formats.append(order + _FIELD_DTYPES[f.datatype])
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    count = int(msg.height) * int(msg.width)
    data = np.asarray(msg.data, dtype=np.uint8)
    row_step, point_step = int(msg.row_step), int(msg.point_step)
    if msg.height > 1 and row_step != msg.width * point_step:  # padded rows: drop the padding
        data = data.reshape(msg.height, row_step)[:, : msg.width * point_step].reshape(-1)
    if data.size < count * point_step:
        raise PointCloudError(f"{name}: PointCloud2 data holds {data.size} bytes, expected {count * point_step}")
    records = np.frombuffer(data[: count * point_step].tobytes(), dtype=dtype, count=count)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], axis=1)
