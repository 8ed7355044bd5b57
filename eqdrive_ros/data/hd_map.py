"""Argoverse 1 lane-level HD map readers: lane-centerline GeoJSON and vector-map XML.

Two forms of the same lanes, both in the AV1 city frame (metres), points ordered in the
direction of travel:

* GeoJSON (``<CITY>_lane_centerlines.geojson[.gz]``): a FeatureCollection (plus a
  top-level ``"city"``) of ``LineString`` features with ``properties.lane_id``.
  Geometry only: successors are left None (derived from coincident endpoints).
* The official vector-map XML (``pruned_argoverse_<CITY>_<ID>_vector_map.xml``):
  ``<node id x y/>`` elements and ``<way lane_id>`` elements with ``<nd ref/>`` children
  (the centerline, in order) and ``<tag k v/>`` children (``successor`` and
  ``predecessor``, possibly repeated, ``l_neighbor_id``, ``r_neighbor_id``,
  ``turn_direction``, ``is_intersection``, ``has_traffic_control``; the value ``"None"``
  means none). Successors come from the ``successor`` tags.
"""

from __future__ import annotations

import logging
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.files import read_json
from eqdrive_ros.data.records import Centerline

logger = logging.getLogger(__name__)

GEOJSON_SUFFIXES: tuple[str, ...] = (".geojson", ".geojson.gz")
VECTOR_MAP_GLOB = "*vector_map*.xml"
MIN_POLYLINE_POINTS = 2
_CITY = re.compile(r"^[A-Za-z0-9-]+$")  # a city name is a plain word ("MIA", "palo-alto")
# pruned_argoverse_MIA_10316_vector_map.xml (the prefixes and the id are optional)
_VECTOR_MAP_NAME = re.compile(r"^(?:pruned_)?(?:argoverse_)?(?P<city>[A-Za-z0-9-]+?)_(?:\d+_)?vector_map\.xml$")
_NONE_VALUES = frozenset({"none", ""})
_BOOL_VALUES = {"true": True, "false": False}


@dataclass(frozen=True)
class LaneAttributes:
    """The vector-map tags of one lane besides its successors (ids are strings)."""

    predecessors: tuple[str, ...]
    l_neighbor_id: str | None  # lane to the left, same direction; None if none
    r_neighbor_id: str | None
    turn_direction: str | None  # "LEFT" or "RIGHT" as in the file; None for NONE (straight)
    is_intersection: bool
    has_traffic_control: bool


def is_geojson_file(path: Path) -> bool:
    """True if the file name ends in ``.geojson`` or ``.geojson.gz``."""
    return Path(path).name.lower().endswith(GEOJSON_SUFFIXES)


def is_vector_map_file(path: Path) -> bool:
    """True if the file name ends in ``.xml``."""
    return Path(path).suffix.lower() == ".xml"


def read_geojson_centerlines(path: Path) -> tuple[str, list[Centerline]]:
    """City and lane centerlines of a lane-centerline GeoJSON file, in feature order.

    Accepts plain and gzip-compressed files. ``lane_id`` is ``properties.lane_id`` as a
    string, ``xy`` [n, 2] float64 the LineString coordinates (a third coordinate is
    dropped), ``successors`` None. The city is the top-level ``"city"``, else the file
    name up to the first ``_`` (``MIA_lane_centerlines.geojson.gz`` -> ``"MIA"``).

    Raises:
        DataError: missing file, not gzip (``.gz`` name), invalid JSON, not a
            FeatureCollection, no features, or a feature (named by index and lane id)
            without a lane id, with a duplicate lane id, a non-LineString geometry,
            fewer than 2 points or non-numeric / non-finite coordinates.
    """
    path = Path(path)
    document = _read_geojson_document(path)
    if not isinstance(document, Mapping) or document.get("type") != "FeatureCollection":
        raise DataError(path, "not a GeoJSON FeatureCollection")
    features = document.get("features")
    if not isinstance(features, list):
        raise DataError(path, "FeatureCollection without a 'features' list")
    if not features:
        raise DataError(path, "no lane features")
    city = _geojson_city(path, document.get("city"))
    lanes: list[Centerline] = []
    seen: set[str] = set()
    for index, feature in enumerate(features):
        lane_id = _feature_lane_id(path, index, feature)
        where = f"feature {index} (lane {lane_id})"
        if lane_id in seen:
            raise DataError(path, f"{where}: duplicate lane id")
        seen.add(lane_id)
        geometry = feature.get("geometry")
        kind = geometry.get("type") if isinstance(geometry, Mapping) else None
        if kind != "LineString":
            raise DataError(path, f"{where}: geometry is {kind!r}, expected a LineString")
        xy = _linestring_xy(path, where, geometry.get("coordinates"))
        lanes.append(Centerline(lane_id=lane_id, xy=xy))
    logger.debug("%s: city %s, %d lanes", path, city, len(lanes))
    return city, lanes


def read_vector_map_xml(path: Path) -> tuple[str, list[Centerline]]:
    """City and lane centerlines of an Argoverse 1 vector-map XML file, in way order.

    ``successors`` is the tuple of the lane's ``successor`` tag values (empty if none).
    See :func:`read_vector_map_xml_with_attributes` for the other tags.

    Raises:
        DataError: as :func:`read_vector_map_xml_with_attributes`.
    """
    city, lanes, _ = read_vector_map_xml_with_attributes(path)
    return city, lanes


def read_vector_map_xml_with_attributes(path: Path) -> tuple[str, list[Centerline], dict[str, LaneAttributes]]:
    """City, lane centerlines and per-lane attributes (by lane id) of a vector-map XML.

    The city comes from the file name (``pruned_argoverse_<CITY>_<ID>_vector_map.xml``).
    A lane's ``xy`` [n, 2] float64 are the positions of its ``<nd ref>`` nodes in order.
    Missing tags read as none / False.

    Raises:
        DataError: a file name without a city, missing file, malformed XML, a node
            without id or with non-numeric / non-finite x, y, duplicate node or lane ids,
            a way without ``lane_id``, with fewer than 2 nodes or a reference to an
            unknown node, a boolean tag that is not True/False, or no lanes at all.
    """
    path = Path(path)
    city = vector_map_city(path)
    nodes: dict[str, tuple[float, float]] = {}
    ways: list[tuple[str, list[str], list[tuple[str, str]]]] = []  # (lane id, node refs, tags)
    try:
        for _, element in ET.iterparse(path, events=("end",)):
            if element.tag == "node":
                node_id, xy = _node(path, element)
                if node_id in nodes:
                    raise DataError(path, f"duplicate node id {node_id!r}")
                nodes[node_id] = xy
                element.clear()
            elif element.tag == "way":
                lane_id = element.get("lane_id")
                if lane_id is None or not lane_id.strip():
                    raise DataError(path, f"way #{len(ways)} (counting from 0) has no lane_id")
                refs = [nd.get("ref", "") for nd in element.iter("nd")]
                tags = [(tag.get("k", ""), tag.get("v", "")) for tag in element.iter("tag")]
                ways.append((lane_id.strip(), refs, tags))
                element.clear()
    except FileNotFoundError:
        raise DataError(path, "vector-map file not found") from None
    except OSError as error:
        raise DataError(path, f"cannot read vector-map file: {error.strerror or error}") from None
    except ET.ParseError as error:
        raise DataError(path, f"malformed XML: {error}") from None
    if not ways:
        raise DataError(path, "no <way lane_id=...> elements (no lanes)")

    lanes: list[Centerline] = []
    attributes: dict[str, LaneAttributes] = {}
    for lane_id, refs, tags in ways:
        if lane_id in attributes:
            raise DataError(path, f"lane {lane_id}: duplicate lane id")
        if len(refs) < MIN_POLYLINE_POINTS:
            raise DataError(path, f"lane {lane_id}: {len(refs)} <nd> nodes, needs at least {MIN_POLYLINE_POINTS}")
        missing = [ref for ref in refs if ref not in nodes]
        if missing:
            raise DataError(path, f"lane {lane_id}: unknown node ref {missing[0]!r}")
        xy = np.array([nodes[ref] for ref in refs], dtype=np.float64)  # [n, 2]
        successors, lane_attributes = _lane_tags(path, lane_id, tags)
        lanes.append(Centerline(lane_id=lane_id, xy=xy, successors=successors))
        attributes[lane_id] = lane_attributes
    logger.debug("%s: city %s, %d nodes, %d lanes", path, city, len(nodes), len(lanes))
    return city, lanes, attributes


def vector_map_city(path: Path) -> str:
    """``<CITY>`` of ``pruned_argoverse_<CITY>_<ID>_vector_map.xml``.

    Raises:
        DataError: the file name does not have that form.
    """
    match = _VECTOR_MAP_NAME.match(Path(path).name)
    if match is None:
        raise DataError(path, "cannot tell the city from the file name "
                              "(expected pruned_argoverse_<CITY>_<ID>_vector_map.xml)")
    return match.group("city")


def _read_geojson_document(path: Path) -> object:
    """The parsed JSON of a plain or gzip-compressed file."""
    return read_json(path, "GeoJSON file", gzip_suffix_required=True)


def _geojson_city(path: Path, declared: object) -> str:
    """The top-level ``"city"`` if given, else the file-name prefix."""
    if declared is not None:
        if not isinstance(declared, str) or not _CITY.match(declared):
            raise DataError(path, f"top-level 'city' {declared!r} is not a city name")
        return declared
    name = path.name
    for suffix in sorted(GEOJSON_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    city = name.split("_", 1)[0]
    if not _CITY.match(city):
        raise DataError(path, "no top-level 'city' and no city in the file name (expected <CITY>_....geojson)")
    return city


def _feature_lane_id(path: Path, index: int, feature: object) -> str:
    """``properties.lane_id`` of a feature as a string (an int or a non-empty string)."""
    properties = feature.get("properties") if isinstance(feature, Mapping) else None
    lane_id = properties.get("lane_id") if isinstance(properties, Mapping) else None
    if isinstance(lane_id, bool) or not isinstance(lane_id, (int, str)) or not str(lane_id).strip():
        raise DataError(path, f"feature {index}: no properties.lane_id (an integer or string)")
    return str(lane_id).strip()


def _linestring_xy(path: Path, where: str, coordinates: object) -> np.ndarray:
    """[n, 2] float64 of LineString coordinates [[x, y(, z)], ...]; DataError otherwise."""
    if not isinstance(coordinates, list) or len(coordinates) < MIN_POLYLINE_POINTS:
        raise DataError(path, f"{where}: a LineString needs at least {MIN_POLYLINE_POINTS} points")
    for k, position in enumerate(coordinates):
        if (
            not isinstance(position, list)
            or len(position) < 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in position[:2])
        ):
            raise DataError(path, f"{where}: point {k} is not a numeric [x, y] position")
    xy = np.array([position[:2] for position in coordinates], dtype=np.float64)  # [n, 2]
    finite = np.isfinite(xy).all(axis=1)  # [n]
    if not finite.all():
        raise DataError(path, f"{where}: point {int(np.argmin(finite))} has non-finite coordinates")
    return xy


def _node(path: Path, element: ET.Element) -> tuple[str, tuple[float, float]]:
    """(id, (x, y)) of a ``<node>`` element."""
    node_id = element.get("id")
    if node_id is None or not node_id.strip():
        raise DataError(path, "a <node> without id")
    try:
        x, y = float(element.get("x", "")), float(element.get("y", ""))
    except ValueError:
        raise DataError(path, f"node {node_id!r}: x, y must be numbers") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise DataError(path, f"node {node_id!r}: non-finite x/y")
    return node_id.strip(), (x, y)


def _lane_tags(path: Path, lane_id: str, tags: list[tuple[str, str]]) -> tuple[tuple[str, ...], LaneAttributes]:
    """Successors and the other attributes from a way's (k, v) tags."""
    lists: dict[str, list[str]] = {"successor": [], "predecessor": []}
    single: dict[str, str | None] = {}
    for key, value in tags:
        value = value.strip()
        if key in lists:
            if value.lower() not in _NONE_VALUES and value not in lists[key]:
                lists[key].append(value)
        else:
            single[key] = None if value.lower() in _NONE_VALUES else value

    def flag(key: str) -> bool:
        value = single.get(key)
        if value is None:
            return False
        if value.lower() not in _BOOL_VALUES:
            raise DataError(path, f"lane {lane_id}: {key} is {value!r}, expected True or False")
        return _BOOL_VALUES[value.lower()]

    turn = single.get("turn_direction")
    return tuple(lists["successor"]), LaneAttributes(
        predecessors=tuple(lists["predecessor"]),
        l_neighbor_id=single.get("l_neighbor_id"),
        r_neighbor_id=single.get("r_neighbor_id"),
        turn_direction=turn.upper() if turn is not None else None,
        is_intersection=flag("is_intersection"),
        has_traffic_control=flag("has_traffic_control"),
    )
