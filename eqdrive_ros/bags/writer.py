"""Write a rosbag2 MCAP bag: scene bags atomically, recordings in place.

A scene bag (``eqdrive-bag convert``) is written into a hidden ``.<name>.partial`` folder
beside the target and moved into place only when it is complete; on any error the
partial folder is removed: all of it appears, or nothing does.

A recording (``recording=True``: ``replay --record``) is written where it was asked for,
as a recorder does: stopped by an error or Ctrl-C, it is closed and kept with what it
holds (removed when that is nothing); killed outright, its folder holds an MCAP without summary and metadata.yaml,
which every command reading bags reads up to its last complete message
(bags/recovery.py).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import TracebackType
from typing import Sequence

from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.topics import MSGTYPES, QOS

ROSBAG2_VERSION = 9  # what rosbag2 on Jazzy writes


class BagWriter:
    """``with BagWriter(path, topics) as w: w.write(topic, t_ns, raw_cdr)``.

    MCAP storage, Jazzy message definitions, zstd chunk compression, offered QoS
    profiles from :mod:`eqdrive_ros.bags.topics`.
    """

    def __init__(self, path: Path, topics: Sequence[str], compress: bool = True, recording: bool = False):
        self.path = Path(path)
        self.topics = list(topics)
        self.compress = compress
        self.recording = recording
        self._flushed = 0  # file position last flushed (recordings)
        self._partial = self.path.parent / f".{self.path.name}.partial"
        self._writer: Writer | None = None
        self._connections: dict[str, object] = {}
        self.count = 0

    def __enter__(self) -> "BagWriter":
        if self.path.exists():
            raise BagError(self.path, "exists already; remove it or choose another output")
        if self._partial.exists() and not self.recording:  # left over from a killed run
            shutil.rmtree(self._partial)
        try:
            target = self.path
            if not self.recording:
                self._partial.mkdir(parents=True)
                target = self._partial / self.path.name
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            typestore = get_typestore(Stores.ROS2_JAZZY)
            writer = Writer(target, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP)
            if self.compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            writer.open()
            self._writer = writer
            for topic in self.topics:
                self._connections[topic] = writer.add_connection(
                    topic, MSGTYPES[topic], typestore=typestore, offered_qos_profiles=[QOS[topic]])
        except OSError as exc:
            self.__exit__(type(exc), exc, None)
            raise BagError(self.path, f"cannot write the bag: {exc.strerror or exc}") from None
        except BaseException as exc:
            self.__exit__(type(exc), exc, None)
            raise
        return self

    def write(self, topic: str, stamp_ns: int, raw: bytes) -> None:
        assert self._writer is not None, "use BagWriter as a context manager"
        self._writer.write(self._connections[topic], int(stamp_ns), raw)
        self.count += 1
        if self.recording:
            self._flush_closed_chunks()

    def _flush_closed_chunks(self) -> None:
        """A recording hands every chunk the MCAP writer has closed (~1 MiB of messages) to
        the OS at once, so a killed recorder loses only the chunk it was filling. rosbags
        keeps its file object private: where it is not found, nothing is flushed early."""
        bio = getattr(getattr(self._writer, "storage", None), "bio", None)
        tell = getattr(bio, "tell", None)
        if tell is None:
            return
        pos = tell()
        if pos != self._flushed:
            bio.flush()
            self._flushed = pos

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        writer, self._writer = self._writer, None
        if self.recording:  # closed and kept with what it holds, whatever stopped it
            if writer is not None:
                try:
                    writer.close()
                except Exception:
                    if exc_type is None:
                        raise  # else the error that stopped it is the one to see; the MCAP stays readable
            if exc_type is not None and self.count == 0:  # a run that failed before recording anything
                shutil.rmtree(self.path, ignore_errors=True)
            return
        try:
            if writer is not None:
                writer.close()
        except Exception:
            if exc_type is None:
                shutil.rmtree(self._partial, ignore_errors=True)
                raise
        if exc_type is not None:
            shutil.rmtree(self._partial, ignore_errors=True)
            return
        os.replace(self._partial / self.path.name, self.path)
        self._partial.rmdir()
