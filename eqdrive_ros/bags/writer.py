"""Write a rosbag2 MCAP bag atomically: all of it appears, or nothing does.

The bag is written into a hidden ``.<name>.partial`` folder beside the target and moved
into place only when it is complete; on any error the partial folder is removed.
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

    def __init__(self, path: Path, topics: Sequence[str], compress: bool = True):
        self.path = Path(path)
        self.topics = list(topics)
        self.compress = compress
        self._partial = self.path.parent / f".{self.path.name}.partial"
        self._writer: Writer | None = None
        self._connections: dict[str, object] = {}
        self.count = 0

    def __enter__(self) -> "BagWriter":
        if self.path.exists():
            raise BagError(self.path, "exists already; remove it or choose another output")
        if self._partial.exists():  # left over from a killed run
            shutil.rmtree(self._partial)
        try:
            self._partial.mkdir(parents=True)
            typestore = get_typestore(Stores.ROS2_JAZZY)
            writer = Writer(self._partial / self.path.name, version=ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP)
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

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        writer, self._writer = self._writer, None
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
