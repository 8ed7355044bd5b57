"""What a map reader returns: the map's directed lane centerlines and where they came from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from eqdrive_ros.data.records import Centerline

MapFormat = Literal["lanelet2", "argoverse1", "argoverse2"]
MAP_FORMATS: tuple[MapFormat, ...] = ("lanelet2", "argoverse1", "argoverse2")
FORMAT_AUTO = "auto"
FORMAT_CHOICES: tuple[str, ...] = (FORMAT_AUTO, *MAP_FORMATS)


@dataclass(frozen=True)
class MapLanes:
    """The lanes of one map file, one directed centerline per drivable direction.

    ``lanes[i].xy`` is [n, 2] float64 in the map's metric frame, points in the direction
    of travel; ``lanes[i].successors`` the lane ids the map says it continues into (None
    when the map gives no topology: Argoverse 1 GeoJSON). ``coordinates`` says which frame
    that is (e.g. ``"UTM from origin 49.0, 8.4"``), ``notes`` what the reader tolerated.
    """

    path: Path
    format: MapFormat
    lanes: list[Centerline]
    coordinates: str
    notes: tuple[str, ...] = ()

    @property
    def has_topology(self) -> bool:
        """True if the map lists successors (for at least one lane)."""
        return any(c.successors is not None for c in self.lanes)
