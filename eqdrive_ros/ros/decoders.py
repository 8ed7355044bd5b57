"""Fast CDR readers for the fields the node, the replay tools and planners need.

Deserializing every Odometry into Python objects dominates an offline replay and costs
the live node a message object per agent per step; a MarkerArray of 768 predicted
LINE_STRIPs deserialized by rclpy is ~25k Point objects. These read the fields straight
from the bytes. Tests check them against rclpy's serializer (fuzzed layouts included).
Only little-endian CDR (what ROS 2 writes on x86/ARM).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

CDR_LE = b"\x00\x01"
_TIME = struct.Struct("<iI")
_TIME_SIZE = struct.Struct("<iII")  # header.stamp, then the frame_id's size
_U32 = struct.Struct("<I")
_XY = struct.Struct("<2d")
_I3 = struct.Struct("<3i")
# Odometry after child_frame_id: PoseWithCovariance (7 + 36 float64), TwistWithCovariance (6 + 36)
_ODOMETRY_TAIL = (7 + 36 + 6 + 36) * 8
_F64 = np.dtype("<f8")
HEADER_SIZE = 4


class DecodeError(ValueError):
    """The bytes are not a little-endian CDR message of the expected type."""


@dataclass(frozen=True)
class OdometryFields:
    stamp_ns: int
    frame_id: str
    child_frame_id: str
    x: float
    y: float


def _string(raw: bytes, at: int) -> tuple[str, int]:
    """A CDR string at ``at`` (4-aligned): (text, offset after it)."""
    (size,) = _U32.unpack_from(raw, at)
    return _text(raw, at + 4, size)


def _text(raw: bytes, start: int, size: int, names: dict[bytes, str] | None = None) -> tuple[str, int]:
    """The CDR string body of ``size`` bytes (NUL included) at ``start``: (text, offset after
    it); ``names`` memoises the decoded texts (a MarkerArray repeats its frame and each ns)."""
    end = start + size
    if size < 1 or end > len(raw):
        raise DecodeError("string runs past the end of the message")
    if raw[end - 1] != 0:
        raise DecodeError("string is not NUL-terminated")
    key = raw[start : end - 1]
    if names is None:
        return key.decode("utf-8", errors="replace"), end
    text = names.get(key)
    if text is None:
        text = names[key] = key.decode("utf-8", errors="replace")
    return text, end


def _skip_string(raw: bytes, at: int) -> int:
    """Offset after the CDR string at ``at`` (aligned here)."""
    at = _align(at, 4)
    (size,) = _U32.unpack_from(raw, at)
    end = at + 4 + size
    if end > len(raw):
        raise DecodeError("string runs past the end of the message")
    return end


def _skip_sequence(raw: bytes, at: int, element_size: int, alignment: int) -> int:
    """Offset after a sequence of fixed-size elements at ``at`` (count aligned here)."""
    at = _align(at, 4)
    (count,) = _U32.unpack_from(raw, at)
    at += 4
    if count:
        at = _align(at, alignment) + count * element_size
    if at > len(raw):
        raise DecodeError("sequence runs past the end of the message")
    return at


def _align(at: int, n: int) -> int:
    rel = at - HEADER_SIZE
    return at + (-rel) % n


def stamp_of(raw: bytes) -> int:
    """header.stamp of a message that starts with a std_msgs/Header (ns)."""
    if len(raw) < 12 or raw[:2] != CDR_LE:
        raise DecodeError("not a little-endian CDR message with a header")
    sec, nsec = _TIME.unpack_from(raw, 4)
    return sec * 1_000_000_000 + nsec


def marker_array_stamp(raw: bytes) -> int:
    """header.stamp of the first marker of a MarkerArray (the prediction time t0 of an
    eqdrive result, whose first marker is the DELETEALL)."""
    if len(raw) < 16 or raw[:2] != CDR_LE:
        raise DecodeError("not a little-endian CDR MarkerArray")
    (count,) = _U32.unpack_from(raw, 4)
    if count == 0:
        raise DecodeError("empty MarkerArray")
    sec, nsec = _TIME.unpack_from(raw, 8)
    return sec * 1_000_000_000 + nsec


def decode_odometry(raw: bytes) -> OdometryFields:
    """header.stamp, header.frame_id, child_frame_id and pose.pose.position x/y."""
    try:
        stamp = stamp_of(raw)
        frame, at = _string(raw, 12)
        child, at = _string(raw, _align(at, 4))
        at = _align(at, 8)
        if len(raw) < at + _ODOMETRY_TAIL:
            raise DecodeError("message too short for a nav_msgs/Odometry")
        x, y = _XY.unpack_from(raw, at)
    except struct.error:
        raise DecodeError("message too short for a nav_msgs/Odometry") from None
    return OdometryFields(stamp, frame, child, x, y)


@dataclass(frozen=True)
class MarkerFields:
    """The fields of one visualization_msgs/Marker that carry a polyline."""

    stamp_ns: int
    frame_id: str
    ns: str
    id: int
    type: int
    action: int
    points: np.ndarray  # [n, 3] float64
    text: str

    @property
    def n_points(self) -> int:
        return len(self.points)


class MarkerRecord(NamedTuple):
    """Where one serialized Marker's polyline is: its fields as MarkerFields has them, the
    points left in the bytes (``n_points`` from ``points_at``; read with :func:`points_of`)."""

    stamp_ns: int
    frame_id: str
    ns: str
    id: int
    type: int
    action: int
    n_points: int
    points_at: int  # offset of the first point's x in the message bytes
    text: str


# Marker after points (Jazzy): colors ColorRGBA[], texture_resource, texture
# (sensor_msgs/CompressedImage: header, format, uint8[] data), uv_coordinates
# UVCoordinate[] (2 float32), text, mesh_resource, mesh_file (filename, uint8[] data),
# mesh_use_embedded_materials.
_POSE_SCALE_COLOR_LIFETIME = 7 * 8 + 3 * 8 + 4 * 4 + 8
# The tail of a marker whose colors, texture, uv coordinates and mesh are empty (what the node
# and most publishers write), read in two unpacks instead of a walk field by field; any other
# tail takes the walk. From the colors' count: colors 0, texture_resource "" (size 1 + NUL +
# pad), texture.header.stamp (any), its frame_id "", texture.format "", texture.data 0,
# uv_coordinates 0, then the text's size; after the text: mesh_resource "", mesh_file.filename
# "", mesh_file.data 0, then mesh_use_embedded_materials. Padding bytes are never compared.
_EMPTY_TAIL = struct.Struct("<II12xI4xI4xIII")
_EMPTY_TAIL_COUNTS = (0, 1, 1, 1, 0, 0)
_EMPTY_MESH = struct.Struct("<I4xI4xI")
_EMPTY_MESH_COUNTS = (1, 1, 0)
_EMPTY_MESH_SIZE = _EMPTY_MESH.size + 1  # + the bool


def _marker(raw: bytes, at: int, names: dict[bytes, str]) -> tuple[MarkerRecord, int]:
    at += (HEADER_SIZE - at) % 4
    sec, nsec, size = _TIME_SIZE.unpack_from(raw, at)
    frame, at = _text(raw, at + 12, size, names)
    at += (HEADER_SIZE - at) % 4
    (size,) = _U32.unpack_from(raw, at)
    ns, at = _text(raw, at + 4, size, names)
    at += (HEADER_SIZE - at) % 4
    marker_id, kind, action = _I3.unpack_from(raw, at)
    at += 12
    at += (HEADER_SIZE - at) % 8
    at += _POSE_SCALE_COLOR_LIFETIME + 1  # + frame_locked
    at += (HEADER_SIZE - at) % 4
    (count,) = _U32.unpack_from(raw, at)
    at += 4
    if count:
        at += (HEADER_SIZE - at) % 8
        if at + 24 * count > len(raw):
            raise DecodeError("points run past the end of the message")
    points_at = at
    at += 24 * count
    at += (HEADER_SIZE - at) % 4
    if at + _EMPTY_TAIL.size <= len(raw):
        *counts, text_size = _EMPTY_TAIL.unpack_from(raw, at)
        if tuple(counts) == _EMPTY_TAIL_COUNTS:
            text, end = _text(raw, at + _EMPTY_TAIL.size, text_size)  # one per marker: not memoised
            mesh = end + (HEADER_SIZE - end) % 4
            if mesh + _EMPTY_MESH_SIZE <= len(raw) and _EMPTY_MESH.unpack_from(raw, mesh) == _EMPTY_MESH_COUNTS:
                return MarkerRecord(sec * 1_000_000_000 + nsec, frame, ns, marker_id, kind, action, count,
                                    points_at, text), mesh + _EMPTY_MESH_SIZE
    at = _skip_sequence(raw, at, 16, 4)  # colors
    at = _skip_string(raw, at)  # texture_resource
    at = _skip_string(raw, _align(at, 4) + 8)  # texture.header: stamp, frame_id
    at = _skip_string(raw, at)  # texture.format
    at = _skip_sequence(raw, at, 1, 1)  # texture.data
    at = _skip_sequence(raw, at, 8, 4)  # uv_coordinates
    text, at = _string(raw, _align(at, 4))
    at = _skip_string(raw, at)  # mesh_resource
    at = _skip_string(raw, at)  # mesh_file.filename
    at = _skip_sequence(raw, at, 1, 1)  # mesh_file.data
    at += 1  # mesh_use_embedded_materials
    if at > len(raw):
        raise DecodeError("marker runs past the end of the message")
    return MarkerRecord(sec * 1_000_000_000 + nsec, frame, ns, marker_id, kind, action, count, points_at, text), at


def marker_records(raw: bytes) -> list[MarkerRecord]:
    """Every marker of a serialized visualization_msgs/MarkerArray, its points left in
    ``raw`` (:func:`points_of` reads them in one pass for many markers)."""
    raw = bytes(raw)  # a bytearray or memoryview too (a no-op for bytes)
    if len(raw) < 8 or raw[:2] != CDR_LE:
        raise DecodeError("not a little-endian CDR MarkerArray")
    (count,) = _U32.unpack_from(raw, 4)
    if count > len(raw):
        raise DecodeError("MarkerArray count exceeds the message size")
    records, at = [], 8
    names: dict[bytes, str] = {}
    try:
        for _ in range(count):
            r, at = _marker(raw, at, names)
            records.append(r)
    except struct.error:
        raise DecodeError("message too short for its markers") from None
    return records


def points_of(raw: bytes, records: list[MarkerRecord]) -> np.ndarray:
    """[M, n, 3] float64: the points of ``records`` (of :func:`marker_records` on ``raw``),
    which must all have n points, gathered in one numpy pass."""
    n = records[0].n_points if records else 0
    if any(r.n_points != n for r in records):
        raise ValueError("points_of needs markers of one point count")
    if n == 0:
        return np.zeros((len(records), 0, 3))
    values = np.frombuffer(raw, dtype=_F64, count=(len(raw) - HEADER_SIZE) // 8, offset=HEADER_SIZE)
    first = (np.fromiter((r.points_at for r in records), dtype=np.int64, count=len(records)) - HEADER_SIZE) // 8
    return values[first[:, None] + np.arange(3 * n)].reshape(len(records), n, 3)


def decode_marker_array(raw: bytes) -> list[MarkerFields]:
    """Every marker of a serialized visualization_msgs/MarkerArray (header, ns, id, type,
    action, points, text; the other fields are skipped)."""
    raw = bytes(raw)
    return [MarkerFields(r.stamp_ns, r.frame_id, r.ns, r.id, r.type, r.action, _points(raw, r), r.text)
            for r in marker_records(raw)]


def _points(raw: bytes, r: MarkerRecord) -> np.ndarray:
    """[n, 3] float64: one record's points (a view of ``raw``)."""
    if r.n_points == 0:
        return np.zeros((0, 3))
    return np.frombuffer(raw, dtype=_F64, count=3 * r.n_points, offset=r.points_at).reshape(r.n_points, 3)
