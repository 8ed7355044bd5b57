"""Read what a cut-off MCAP recording holds: every complete message up to the cut.

A recorder killed before it closes its bag leaves an ``.mcap`` without its summary and
footer (and a rosbag2 folder without ``metadata.yaml``); a copy or a full disk can cut one
mid-record. rosbags' reader needs the summary, so :func:`recover_mcap` walks the records
from the start instead: schemas, channels and messages, inside chunks too (a cut chunk is
decompressed as far as its data go -- zstd and lz4 give their output a compression block
at a time, so a cut inside a chunk loses the messages of its last, incomplete block),
and stops at the first record that is not whole. Only the MCAP layout (mcap.dev/spec) is assumed, no library's reader.

:class:`RecoveredBag` offers what :class:`eqdrive_ros.bags.reader.SceneBag` uses of a
rosbags reader (connections, messages in time order, start and end times).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x0F
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc


class RecoveryError(ValueError):
    """The file holds no complete message (or is not an MCAP file at all)."""


@dataclass
class Connection:
    """What SceneBag reads of a rosbags Connection."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0


@dataclass
class RecoveredMcap:
    path: Path
    size: int  # bytes in the file
    complete_bytes: int  # the file's bytes up to the end of the last complete record read
    connections: dict[int, Connection] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (log time ns, channel id, data)
    whole: bool = False  # the file ended with its footer: nothing was cut
    cut_chunk: bool = False  # the file was cut inside a chunk whose first messages were read

    @property
    def lost_bytes(self) -> int:
        """Bytes after the last complete top-level record (a cut chunk's whole messages are
        read all the same: see ``cut_chunk``)."""
        return self.size - self.complete_bytes


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise struct.error("string past the record")
    return buf[pos + 4:end].decode("utf-8", "replace"), end


def _decompress_prefix(data: bytes, compression: str, size: int) -> bytes:
    """As much of a chunk's records as its (possibly cut) compressed data give."""
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().decompressobj()
        try:
            return out.decompress(data)
        except zstandard.ZstdError:
            return b""
    if compression == "lz4":
        import lz4.frame

        d = lz4.frame.LZ4FrameDecompressor()
        try:
            return d.decompress(data, max_length=size)
        except RuntimeError:
            return b""
    raise RecoveryError(f"chunk compression {compression!r} is not supported")


class _Walker:
    def __init__(self, rec: RecoveredMcap):
        self.rec = rec
        self.schemas: dict[int, str] = {}

    def records(self, buf: bytes, pos: int) -> Iterator[tuple[int, bytes, int]]:
        """(opcode, content, end offset in buf) of each whole record from ``pos``."""
        while pos + 9 <= len(buf):
            op = buf[pos]
            (n,) = _U64.unpack_from(buf, pos + 1)
            end = pos + 9 + n
            if end > len(buf):
                return
            yield op, buf[pos + 9:end], end
            pos = end

    def take(self, op: int, body: bytes) -> bool:
        """Apply one record; True when it was a message."""
        if op == OP_SCHEMA:
            (sid,) = _U16.unpack_from(body, 0)
            name, _ = _string(body, 2)
            self.schemas[sid] = name
        elif op == OP_CHANNEL:
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _string(body, 4)
            self.rec.connections.setdefault(cid, Connection(cid, topic, self.schemas.get(sid, "")))
        elif op == OP_MESSAGE:
            cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body, 0)
            if cid in self.rec.connections:
                self.rec.messages.append((int(log_time), cid, bytes(body[_MESSAGE_HEAD.size:])))
                self.rec.connections[cid].msgcount += 1
                return True
        return False

    def chunk(self, body: bytes) -> bool:
        """The whole records of a chunk record's body (of its first bytes, when the file
        was cut inside it). True if it held at least one message."""
        _, _, size, _ = _CHUNK_HEAD.unpack_from(body, 0)
        compression, pos = _string(body, _CHUNK_HEAD.size)
        if pos + 8 > len(body):
            return False
        (n,) = _U64.unpack_from(body, pos)
        data = body[pos + 8:pos + 8 + n]
        inner = _decompress_prefix(data, compression, size)
        found = False
        for op, rec_body, _ in self.records(inner, 0):
            try:
                found = self.take(op, rec_body) or found
            except (struct.error, UnicodeDecodeError):
                break
        return found


def recover_mcap(path: Path) -> RecoveredMcap:
    """Every complete message of the MCAP file ``path`` up to where it was cut."""
    path = Path(path)
    buf = path.read_bytes()
    rec = RecoveredMcap(path, len(buf), 0)
    if not buf.startswith(MAGIC):
        raise RecoveryError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    walker = _Walker(rec)
    pos = len(MAGIC)
    rec.complete_bytes = pos
    for op, body, end in walker.records(buf, pos):
        if op == OP_FOOTER:
            rec.whole, rec.complete_bytes = True, len(buf)
            break
        try:
            held = walker.chunk(body) if op == OP_CHUNK else walker.take(op, body)
        except (struct.error, UnicodeDecodeError):
            break
        if held or op == OP_DATA_END:
            rec.complete_bytes = end
        pos = end
    if not rec.whole and pos + 9 <= len(buf) and buf[pos] == OP_CHUNK:  # the cut chunk: its messages so far
        try:
            rec.cut_chunk = walker.chunk(buf[pos + 9:])
        except (struct.error, UnicodeDecodeError):
            pass
    if not rec.messages:
        raise RecoveryError(f"{path}: no complete message in {len(buf):,} bytes")
    rec.messages.sort(key=lambda m: m[0])  # stable: file order within one time
    return rec


class RecoveredBag:
    """A rosbag2 folder read through :func:`recover_mcap` (what SceneBag needs of a reader)."""

    def __init__(self, files: Sequence[Path]):
        self.parts, errors = [], []
        for f in files:  # a split recording killed just after it opened a new file: skip the empty part
            try:
                self.parts.append(recover_mcap(f))
            except RecoveryError as exc:
                errors.append(exc)
        if not self.parts:
            raise errors[0] if errors else RecoveryError("no MCAP files")
        self.connections: list[Connection] = []
        self._by_part: list[dict[int, Connection]] = []
        by_topic: dict[str, Connection] = {}
        for part in self.parts:
            mapping = {}
            for cid, conn in part.connections.items():
                merged = by_topic.setdefault(conn.topic, Connection(len(by_topic), conn.topic, conn.msgtype))
                merged.msgcount += conn.msgcount
                mapping[cid] = merged
            self._by_part.append(mapping)
        self.connections = list(by_topic.values())
        stamps = [m[0] for p in self.parts for m in p.messages]
        self.start_time = min(stamps)
        self.end_time = max(stamps) + 1  # as rosbags: last + 1

    @property
    def lost_bytes(self) -> int:
        return sum(p.lost_bytes for p in self.parts)

    @property
    def size(self) -> int:
        return sum(p.size for p in self.parts)

    def messages(self, connections: Sequence[Connection]) -> Iterator[tuple[Connection, int, bytes]]:
        wanted = {c.topic for c in connections}
        merged = [(t, i, self._by_part[i][cid], data) for i, p in enumerate(self.parts) for t, cid, data in p.messages
                  if self._by_part[i][cid].topic in wanted]
        merged.sort(key=lambda m: (m[0], m[1]))
        for t, _, conn, data in merged:
            yield conn, t, data

    def close(self) -> None:
        pass
