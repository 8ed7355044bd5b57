"""A minimal little-endian CDR (XCDR1, what rmw_fastrtps uses for ROS 2) writer.

ROS 2 serialized messages start with a 4-byte encapsulation header (CDR_LE); primitives
are aligned to their size counted from the end of that header; strings are a uint32
length including the terminating NUL, the bytes, the NUL; sequences a uint32 count then
the elements. Only what the encoders here need is implemented. Pure Python + numpy.
"""

from __future__ import annotations

import struct

import numpy as np

ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
HEADER_SIZE = len(ENCAPSULATION_CDR_LE)


class CdrWriter:
    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION_CDR_LE)

    @property
    def offset(self) -> int:
        """Current position relative to the alignment origin (after the header)."""
        return len(self.buf) - HEADER_SIZE

    def align(self, n: int) -> None:
        pad = (-self.offset) % n
        if pad:
            self.buf += b"\x00" * pad

    def u8(self, v: int) -> None:
        self.buf.append(v & 0xFF)

    def boolean(self, v: bool) -> None:
        self.buf.append(1 if v else 0)

    def i32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def f32s(self, *v: float) -> None:
        self.align(4)
        self.buf += struct.pack(f"<{len(v)}f", *v)

    def f64s(self, *v: float) -> None:
        self.align(8)
        self.buf += struct.pack(f"<{len(v)}d", *v)

    def f64_array(self, a: np.ndarray) -> None:
        """Raw float64 values (e.g. a [n, 3] Point sequence body, count written separately)."""
        self.align(8)
        self.buf += np.ascontiguousarray(a, dtype="<f8").tobytes()

    def string(self, s: str) -> None:
        data = s.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data + b"\x00"

    def time(self, stamp_ns: int) -> None:
        """builtin_interfaces/Time (or Duration) from integer nanoseconds."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self.i32(sec)
        self.u32(nsec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """std_msgs/Header."""
        self.time(stamp_ns)
        self.string(frame_id)

    def bytes(self) -> bytes:
        return bytes(self.buf)
