"""Lane map files for the map server (ROS-free): Lanelet2 OSM, Argoverse 1 and 2 HD maps.

:func:`load_lane_map` reads a map into directed centerlines (one per drivable direction)
whose coincident endpoints give exactly the map's successors under the predictor's
endpoint rule (:mod:`eqdrive_ros.maps.topology`); :class:`LaneSelector` picks the lanes
near a point. Problems raise :class:`MapError` (``"<path>: <problem>"``).
"""

from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.formats import detect_format, resolve
from eqdrive_ros.maps.loader import LaneSelector, LoadOptions, ServedMap, load_lane_map, read_map
from eqdrive_ros.maps.records import FORMAT_AUTO, FORMAT_CHOICES, MAP_FORMATS, MapFormat, MapLanes
from eqdrive_ros.maps.topology import LinkCheck, TopologyReport, check_links, reconcile

__all__ = [
    "FORMAT_AUTO", "FORMAT_CHOICES", "MAP_FORMATS", "LaneSelector", "LinkCheck", "LoadOptions", "MapError",
    "MapFormat", "MapLanes", "ServedMap", "TopologyReport", "check_links", "detect_format", "load_lane_map",
    "read_map", "reconcile", "resolve",
]
