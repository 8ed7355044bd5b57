"""Load a lane map file into the strips a map server publishes, and pick lanes by radius.

``load_lane_map`` = detect the format, read the directed centerlines, drop the ones
without two distinct finite points, and reconcile the map's successors with the
predictor's endpoint rule (:mod:`eqdrive_ros.maps.topology`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eqdrive_ros.core.lane_map import LaneMap, clean_polyline
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.maps.argoverse import read_argoverse1, read_argoverse2
from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.formats import resolve
from eqdrive_ros.maps.lanelet2_map import Lanelet2Origin, read_lanelet2
from eqdrive_ros.maps.records import FORMAT_AUTO, MapFormat, MapLanes
from eqdrive_ros.maps.topology import TopologyReport, reconcile

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoadOptions:
    """How to read a map: its format (``auto`` from the file) and, for Lanelet2 maps
    without local_x/local_y, the UTM projection origin in degrees."""

    format: str = FORMAT_AUTO
    origin_lat: float | None = None
    origin_lon: float | None = None

    def origin(self, path: Path) -> Lanelet2Origin | None:
        """The origin if both are given; MapError if only one is, or out of range."""
        given = [v is not None and not math.isnan(v) for v in (self.origin_lat, self.origin_lon)]
        if not any(given):
            return None
        if not all(given):
            raise MapError(path, "set both origin_lat and origin_lon (or neither)")
        lat, lon = float(self.origin_lat), float(self.origin_lon)  # type: ignore[arg-type]
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise MapError(path, f"origin {lat:g}, {lon:g} is not a latitude in [-90, 90] and a longitude in "
                                 "[-180, 180] (degrees)")
        return Lanelet2Origin(lat, lon)


@dataclass(frozen=True)
class ServedMap:
    """A map ready to publish: cleaned, reconciled lanes in map order (their index is the
    marker id), what was read, and the topology report (None without map topology)."""

    source: MapLanes
    lanes: list[Centerline]
    topology: TopologyReport | None
    dropped: tuple[str, ...] = ()  # ids of lanes without two distinct finite points

    @property
    def format(self) -> MapFormat:
        return self.source.format

    def summary(self) -> str:
        text = f"{self.source.path} ({self.format}, {self.source.coordinates}): {len(self.lanes)} lanes"
        if self.dropped:
            text += f" ({len(self.dropped)} dropped: fewer than 2 distinct points)"
        if self.topology is None:
            return text + "; no successors in the map: the endpoint rule is its topology"
        return f"{text}; {self.topology.summary()}"


def read_map(path: Path, options: LoadOptions | None = None) -> MapLanes:
    """The directed centerlines of a map file as its reader gives them (no reconciliation).

    Raises:
        MapError: see :func:`eqdrive_ros.maps.formats.resolve` and the readers.
    """
    options = options or LoadOptions()
    fmt, file = resolve(Path(path), options.format)
    if fmt == "lanelet2":
        return read_lanelet2(file, options.origin(file))
    if fmt == "argoverse1":
        return read_argoverse1(file)
    return read_argoverse2(file)


def load_lane_map(path: Path, options: LoadOptions | None = None) -> ServedMap:
    """Read, clean and reconcile a map file (see the module docstring).

    Raises:
        MapError: an unreadable map, or one without a single usable lane.
    """
    source = read_map(path, options)
    lanes, dropped = [], []
    for c in source.lanes:
        xy = clean_polyline(c.xy)
        if xy is None:
            dropped.append(c.lane_id)
        else:
            lanes.append(Centerline(c.lane_id, xy, c.successors))
    if not lanes:
        raise MapError(source.path, "no lane with two distinct finite points")
    if dropped:
        logger.warning("%s: dropping %d lanes without two distinct finite points (first: %s)", source.path,
                       len(dropped), dropped[0])
    report = None
    if source.has_topology:
        lanes, report = reconcile(lanes)
        for problem in report.unresolved:
            logger.warning("%s: %s", source.path, problem)
    return ServedMap(source=source, lanes=lanes, topology=report, dropped=tuple(dropped))


class LaneSelector:
    """The lanes of a map within a radius of a point (exact point-to-polyline distance)."""

    def __init__(self, lanes: list[Centerline]) -> None:
        self._index = LaneMap([Centerline(c.lane_id, c.xy) for c in lanes])
        if len(self._index) != len(lanes):
            raise ValueError("lanes must be cleaned (>= 2 distinct finite points)")

    def __len__(self) -> int:
        return len(self._index)

    def within(self, x: float, y: float, radius_m: float) -> np.ndarray:
        """Indices (ascending) of the lanes that pass within ``radius_m`` of (x, y)."""
        hits = self._index.nearest_many(np.array([[x, y]]), len(self._index), radius_m)
        return np.sort(hits.lane[0][hits.mask[0]])
