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

import numpy as np

CDR_LE = b"\x00\x01"
_TIME = struct.Struct("<iI")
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
    start = at + 4
    end = start + size
    if size < 1 or end > len(raw):
        raise DecodeError("string runs past the end of the message")
    if raw[end - 1] != 0:
        raise DecodeError("string is not NUL-terminated")
    return raw[start : end - 1].decode("utf-8", errors="replace"), end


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


# Marker after points (Jazzy): colors ColorRGBA[], texture_resource, texture
# (sensor_msgs/CompressedImage: header, format, uint8[] data), uv_coordinates
# UVCoordinate[] (2 float32), text, mesh_resource, mesh_file (filename, uint8[] data),
# mesh_use_embedded_materials.
_POSE_SCALE_COLOR_LIFETIME = 7 * 8 + 3 * 8 + 4 * 4 + 8


def _marker(raw: bytes, at: int) -> tuple[MarkerFields, int]:
    at = _align(at, 4)
    sec, nsec = _TIME.unpack_from(raw, at)
    frame, at = _string(raw, at + 8)
    ns, at = _string(raw, _align(at, 4))
    marker_id, kind, action = _I3.unpack_from(raw, _align(at, 4))
    at = _align(_align(at, 4) + 12, 8) + _POSE_SCALE_COLOR_LIFETIME + 1  # + frame_locked
    at = _align(at, 4)
    (count,) = _U32.unpack_from(raw, at)
    at += 4
    if count:
        at = _align(at, 8)
        if at + 24 * count > len(raw):
            raise DecodeError("points run past the end of the message")
        points = np.frombuffer(raw, dtype=_F64, count=3 * count, offset=at).reshape(count, 3)
        at += 24 * count
    else:
        points = np.zeros((0, 3))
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
    return MarkerFields(sec * 1_000_000_000 + nsec, frame, ns, marker_id, kind, action, points, text), at


def decode_marker_array(raw: bytes) -> list[MarkerFields]:
    """Every marker of a serialized visualization_msgs/MarkerArray (header, ns, id, type,
    action, points, text; the other fields are skipped)."""
    if len(raw) < 8 or raw[:2] != CDR_LE:
        raise DecodeError("not a little-endian CDR MarkerArray")
    raw = bytes(raw)
    (count,) = _U32.unpack_from(raw, 4)
    if count > len(raw):
        raise DecodeError("MarkerArray count exceeds the message size")
    markers, at = [], 8
    try:
        for _ in range(count):
            m, at = _marker(raw, at)
            markers.append(m)
    except struct.error:
        raise DecodeError("message too short for its markers") from None
    return markers
