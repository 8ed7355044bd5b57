"""Read eqdrive scene bags and recordings (rosbag2 folders, any storage rosbags reads).

:class:`SceneBag` gives the raw messages in time order (for replay), the scene infos,
the tracks (ground truth) and the centerlines; errors name the bag and the problem.
A recording cut off by a crash or a kill (an MCAP without its summary and footer, a
folder without metadata.yaml, a file truncated mid-record) is read up to its last
complete message (bags/recovery.py), with one warning saying how much was lost.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError
from rosbags.typesys import Stores, get_typestore

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.recovery import RecoveredBag, RecoveryError
from eqdrive_ros.bags.topics import CENTERLINES, SCENE_INFO, TRACKS, SceneInfo
from eqdrive_ros.ros.decoders import DecodeError, decode_odometry

LOG = logging.getLogger(__name__)


@functools.cache
def typestore() -> Any:
    """The Jazzy typestore (built once; it is immutable)."""
    return get_typestore(Stores.ROS2_JAZZY)


class MalformedMessage(ValueError):
    """Bytes that do not deserialize as the topic's message type."""


def deserialize(raw: bytes, msgtype: str) -> Any:
    """CDR bytes -> message object; :class:`MalformedMessage` on bad bytes."""
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises SerdeError, struct.error, IndexError, ...
        raise MalformedMessage(f"not a valid {msgtype}: {type(exc).__name__}: {exc}") from None


@dataclass
class Track:
    stamps_ns: np.ndarray  # [n] int64, increasing
    xy: np.ndarray  # [n, 2] float64

    def at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions at exact stamps: ([k, 2] NaN where absent, [k] found)."""
        idx = np.searchsorted(self.stamps_ns, stamps_ns)
        idx_c = np.minimum(idx, len(self.stamps_ns) - 1)
        found = (idx < len(self.stamps_ns)) & (self.stamps_ns[idx_c] == stamps_ns)
        return np.where(found[:, None], self.xy[idx_c], np.nan), found


class SceneBag:
    """An open rosbag2 folder; use as a context manager or call :meth:`close`."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.recovered = False  # read through bags/recovery.py: the bag was cut off
        if not self.path.exists():
            raise BagError(self.path, "bag not found")
        mcaps = sorted(self.path.glob("*.mcap")) if self.path.is_dir() else []
        if not (self.path / "metadata.yaml").is_file():
            if not mcaps:
                raise BagError(self.path, "not a rosbag2 folder (no metadata.yaml); pass the bag's folder")
            self.reader = self._recover(mcaps, "no metadata.yaml: the recorder did not close it")
        else:
            try:
                self.reader = Reader(self.path)
                self.reader.open()
            except (ReaderError, OSError, KeyError, ValueError) as exc:
                if not mcaps:
                    raise BagError(self.path, f"cannot open the bag: {exc}") from None
                self.reader = self._recover(mcaps, f"unreadable as a whole ({exc})", self._recorded_count())
        self.topics = {c.topic: c for c in self.reader.connections}

    def _recorded_count(self) -> int | None:
        """The message count metadata.yaml promises (None when it does not say)."""
        import yaml

        try:
            info = yaml.safe_load((self.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            return int(info["message_count"])
        except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
            return None

    def _recover(self, mcaps: list[Path], why: str, expected: int | None = None) -> RecoveredBag:
        try:
            bag = RecoveredBag(mcaps)
        except (RecoveryError, OSError) as exc:
            raise BagError(self.path, f"cut off ({why}) and {exc}") from None
        got = sum(c.msgcount for c in bag.connections)
        if expected is not None and expected >= got:
            lost = f"{expected - got:,} of {expected:,} messages lost"
        else:
            lost = f"{bag.lost_bytes:,} of {bag.size:,} bytes at the end held no complete message"
        LOG.warning("%s: cut off (%s): read %s messages up to the last complete one; %s", self.path, why,
                    f"{got:,}", lost)
        self.recovered = True
        return bag

    def __enter__(self) -> "SceneBag":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.reader.close()

    @property
    def start_ns(self) -> int:
        return int(self.reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self.reader.end_time) - 1  # rosbags reports end as last + 1

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, raw CDR) in time order."""
        conns = [c for c in self.reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, stamp, raw in self.reader.messages(connections=conns):
                yield conn.topic, int(stamp), raw
        except ReaderError as exc:
            raise BagError(self.path, f"corrupt bag: {exc}") from None

    def require(self, *topics: str) -> None:
        missing = [t for t in topics if t not in self.topics]
        if missing:
            raise BagError(self.path, f"has no {', '.join(missing)} topic: is it an eqdrive scene bag "
                           f"(made by 'eqdrive-bag convert')? Topics: {', '.join(sorted(self.topics)) or 'none'}")

    def scene_infos(self) -> list[SceneInfo]:
        self.require(SCENE_INFO)
        infos = []
        for _, _, raw in self.messages([SCENE_INFO]):
            try:
                infos.append(SceneInfo.from_json(deserialize(raw, "std_msgs/msg/String").data))
            except (ValueError, KeyError, TypeError) as exc:
                raise BagError(self.path, f"malformed scene info message: {exc}") from None
        return infos

    def tracks(self, ids: set[str] | None = None) -> dict[str, Track]:
        """Every observation of the tracks ``ids`` (all when None), by track id."""
        self.require(TRACKS)
        stamps: dict[str, list[int]] = {}
        points: dict[str, list[tuple[float, float]]] = {}
        for _, _, raw in self.messages([TRACKS]):
            try:
                odo = decode_odometry(raw)
            except DecodeError:
                continue
            if ids is not None and odo.child_frame_id not in ids:
                continue
            stamps.setdefault(odo.child_frame_id, []).append(odo.stamp_ns)
            points.setdefault(odo.child_frame_id, []).append((odo.x, odo.y))
        return {tid: Track(np.array(stamps[tid], dtype=np.int64), np.array(points[tid], dtype=np.float64))
                for tid in stamps}

    def centerlines(self) -> list[tuple[int, list[np.ndarray]]]:
        """Each centerline MarkerArray as (stamp, [polyline [n, 2]]), DELETEALL-first arrays
        replacing the previous set."""
        out: list[tuple[int, list[np.ndarray]]] = []
        for _, stamp, raw in self.messages([CENTERLINES]):
            try:
                msg = deserialize(raw, "visualization_msgs/msg/MarkerArray")
            except MalformedMessage:
                continue  # the node drops it too
            lanes = [np.array([(p.x, p.y) for p in m.points], dtype=np.float64).reshape(-1, 2)
                     for m in msg.markers if m.action == 0 and m.type == 4]
            out.append((stamp, lanes))
        return out
