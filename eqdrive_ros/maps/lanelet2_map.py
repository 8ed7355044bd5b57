"""Lanelet2 OSM maps through the ``lanelet2`` wheel (PyPI ``lanelet2==1.2.3``).

Every lanelet a vehicle may drive (German traffic rules, participant ``vehicle``) gives
one centerline per drivable direction: one-way lanelets one, bidirectional ones two
(the second is the inverted lanelet, id ``"<id>:inverted"``). Successors are the
lanelet2 ``RoutingGraph``'s (``following``, without lane changes).

Coordinates: nodes that carry Autoware's ``local_x`` / ``local_y`` tags (metric, MGRS
grid) use those; a map whose nodes carry lat/lon only is projected with
``UtmProjector(Origin(origin_lat, origin_lon))``, as the lanelet2 examples do.
"""

from __future__ import annotations

import logging
import math
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.files import read_bytes
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.records import MapLanes

logger = logging.getLogger(__name__)

LANELET2_REQUIREMENT = "lanelet2==1.2.3"
TRAFFIC_RULES_LOCATION = "de"  # lanelet2.traffic_rules.Locations.Germany
TRAFFIC_RULES_PARTICIPANT = "vehicle"  # lanelet2.traffic_rules.Participants.Vehicle
LOCAL_X, LOCAL_Y = "local_x", "local_y"  # Autoware's metric node coordinates
OSM_ROOT = "osm"
INVERTED_SUFFIX = ":inverted"  # lane id of the other direction of a bidirectional lanelet


@dataclass(frozen=True)
class Lanelet2Origin:
    """The UTM projection origin of a lat/lon map (degrees)."""

    lat: float
    lon: float


def _import_lanelet2() -> Any:
    try:
        import lanelet2  # noqa: F401  (the submodules below are attributes of the package)
        import lanelet2.core
        import lanelet2.io
        import lanelet2.projection
        import lanelet2.routing
        import lanelet2.traffic_rules
    except ImportError:
        raise ImportError(f"reading Lanelet2 maps needs the lanelet2 package: pip install {LANELET2_REQUIREMENT}") from None
    return lanelet2


def read_lanelet2(path: Path, origin: Lanelet2Origin | None = None) -> MapLanes:
    """The drivable lanelets of a Lanelet2 ``.osm`` (or ``.osm.gz``) file, in id order.

    Raises:
        MapError: the lanelet2 package is missing, the file is missing / not gzip /
            not OSM XML, nodes carry local_x/local_y only partly or not numerically, a
            lat/lon map without ``origin``, nodes that do not project from ``origin``,
            no lanelet a vehicle may drive, or a non-finite centerline.
    """
    path = Path(path)
    try:
        ll2 = _import_lanelet2()
    except ImportError as exc:
        raise MapError(path, str(exc)) from None
    try:
        raw = read_bytes(path, "Lanelet2 map", gzip_suffix_required=True)
    except DataError as exc:
        raise MapError(exc.path, exc.problem) from None
    try:
        root = ET.fromstring(raw)
    except ET.ParseError as exc:
        raise MapError(path, f"not a readable Lanelet2 OSM file: malformed XML: {exc}") from None
    if root.tag != OSM_ROOT:
        raise MapError(path, f"not a Lanelet2 OSM file: the root element is <{root.tag}>, expected <{OSM_ROOT}>")
    nodes = list(root.iter("node"))
    local = _local_coordinates(path, nodes)
    with tempfile.TemporaryDirectory(prefix="eqdrive-lanelet2-") as tmp:
        osm = Path(tmp) / "map.osm"  # lanelet2 reads files by name only
        if local is not None:
            # lanelet2 orients the bounds of a lanelet while it loads, from the projected
            # positions: give every node the lat/lon of its local position (a local Cartesian
            # projection, near-isometric), then set the exact local_x/local_y after loading.
            projector = ll2.projection.LocalCartesianProjector(ll2.io.Origin(0.0, 0.0))
            for element, (x, y) in zip(nodes, local):
                gps = projector.reverse(ll2.core.BasicPoint3d(x, y, 0.0))
                element.set("lat", repr(gps.lat))
                element.set("lon", repr(gps.lon))
            osm.write_bytes(ET.tostring(root, encoding="utf-8"))
            if origin is not None:
                logger.info("%s: nodes carry local_x/local_y; origin_lat/origin_lon are not used", path)
        else:
            if origin is None:
                raise MapError(path, "nodes carry lat/lon only (no local_x/local_y): set origin_lat and origin_lon, "
                                     "the UTM projection origin (e.g. 49.0 and 8.4 for the lanelet2 example map)")
            projector = ll2.projection.UtmProjector(ll2.io.Origin(origin.lat, origin.lon))
            osm.write_bytes(raw)
        lanelet_map, errors = _load(ll2, path, osm, projector)
    points = list(lanelet_map.pointLayer)
    if len(points) < len(nodes):
        first = errors[0] if errors else "no detail"
        if local is None and origin is not None:
            raise MapError(path, f"{len(nodes) - len(points)} of {len(nodes)} nodes do not project from origin "
                                 f"{origin.lat:g}, {origin.lon:g} ({first}): check origin_lat/origin_lon")
        raise MapError(path, f"{len(nodes) - len(points)} of {len(nodes)} nodes could not be read ({first})")
    if local is not None:
        for p in points:  # the tags are the points' attributes (checked above from the XML)
            p.x, p.y = float(p.attributes[LOCAL_X]), float(p.attributes[LOCAL_Y])
        coordinates = "local_x/local_y"
    else:
        assert origin is not None
        coordinates = f"UTM from origin {origin.lat:g}, {origin.lon:g}"
    for error in errors:
        logger.warning("%s: lanelet2: %s", path, error)
    lanes = _directed_lanes(ll2, path, lanelet_map)
    notes = tuple(f"lanelet2: {e}" for e in errors)
    logger.debug("%s: %d directed lanes (%s)", path, len(lanes), coordinates)
    return MapLanes(path=path, format="lanelet2", lanes=lanes, coordinates=coordinates, notes=notes)


def _load(ll2: Any, path: Path, osm: Path, projector: Any) -> tuple[Any, list[str]]:
    try:
        lanelet_map, errors = ll2.io.loadRobust(str(osm), projector)
    except RuntimeError as exc:
        raise MapError(path, f"not a readable Lanelet2 OSM file: {' '.join(str(exc).split())}") from None
    details = [" ".join(e.split()).lstrip("- ") for e in errors[1:]]  # errors[0] is a heading
    return lanelet_map, details


def _local_coordinates(path: Path, nodes: list[ET.Element]) -> list[tuple[float, float]] | None:
    """(local_x, local_y) of every node, in order, if they carry them; None if none does.

    Raises:
        MapError: only some nodes carry them, or a value is not a finite number.
    """
    tags = [{t.get("k"): t.get("v") for t in n.iter("tag") if t.get("k") in (LOCAL_X, LOCAL_Y)} for n in nodes]
    carrying = sum(1 for t in tags if len(t) == 2)
    if carrying == 0:
        return None
    if carrying < len(nodes):
        missing = next(n for n, t in zip(nodes, tags) if len(t) != 2)
        raise MapError(path, f"{carrying} of {len(nodes)} nodes carry local_x/local_y (node {missing.get('id')} does "
                             "not): all nodes or none must")
    out = []
    for node, t in zip(nodes, tags):
        try:
            x, y = float(t[LOCAL_X]), float(t[LOCAL_Y])
        except (TypeError, ValueError):
            raise MapError(path, f"node {node.get('id')}: local_x/local_y are not numbers") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise MapError(path, f"node {node.get('id')}: non-finite local_x/local_y")
        out.append((x, y))
    return out


def lane_id(lanelet: Any) -> str:
    """The lane id of a (possibly inverted) lanelet: ``"<id>"`` or ``"<id>:inverted"``."""
    return f"{lanelet.id}{INVERTED_SUFFIX if lanelet.inverted() else ''}"


def _directed_lanes(ll2: Any, path: Path, lanelet_map: Any) -> list[Centerline]:
    rules = ll2.traffic_rules.create(TRAFFIC_RULES_LOCATION, TRAFFIC_RULES_PARTICIPANT)
    lanelets = sorted(lanelet_map.laneletLayer, key=lambda ll: ll.id)
    if not lanelets:
        raise MapError(path, "no lanelets (is this a Lanelet2 map? relations with type=lanelet)")
    graph = ll2.routing.RoutingGraph(lanelet_map, rules)
    lanes: list[Centerline] = []
    for lanelet in lanelets:
        lanelet.resetCache()  # centerlines from the final node coordinates
        for directed in (lanelet, lanelet.invert()):
            if not rules.canPass(directed):
                continue
            xy = np.array([(p.x, p.y) for p in directed.centerline], dtype=np.float64).reshape(-1, 2)
            if not np.isfinite(xy).all():
                raise MapError(path, f"lanelet {lane_id(directed)}: non-finite centerline")
            successors = tuple(lane_id(f) for f in graph.following(directed, False))
            lanes.append(Centerline(lane_id=lane_id(directed), xy=xy, successors=successors))
    if not lanes:
        raise MapError(path, f"none of its {len(lanelets)} lanelets may be driven by a vehicle "
                             f"(traffic rules {TRAFFIC_RULES_LOCATION}/{TRAFFIC_RULES_PARTICIPANT})")
    return lanes
