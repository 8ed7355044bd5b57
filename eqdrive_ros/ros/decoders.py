"""Fast CDR readers for the few fields the replay tools need from raw messages.

Deserializing every Odometry of thousands of scenes into Python objects dominates an
offline replay; these read the fixed-offset fields straight from the bytes. Tests check
them against rclpy's serializer. Only little-endian CDR (what ROS 2 writes on x86/ARM).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

CDR_LE = b"\x00\x01"
_TIME = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_XY = struct.Struct("<2d")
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
    return raw[start : end - 1].decode("utf-8", errors="replace"), end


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
        x, y = _XY.unpack_from(raw, at)
    except struct.error:
        raise DecodeError("message too short for a nav_msgs/Odometry") from None
    return OdometryFields(stamp, frame, child, x, y)
