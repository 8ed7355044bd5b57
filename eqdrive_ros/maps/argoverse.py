"""Argoverse lane maps as :class:`MapLanes`: thin wrappers over the dataset readers.

* Argoverse 1: a lane-centerline GeoJSON (``<CITY>_lane_centerlines.geojson[.gz]``, no
  topology) or the official vector-map XML (``pruned_argoverse_<CITY>_<ID>_vector_map.xml``,
  ``successor`` tags), read by :mod:`eqdrive_ros.data.hd_map`; the AV1 city frame (metres).
* Argoverse 2: a scenario's ``log_map_archive_<id>.json`` (``lane_segments`` with
  centerlines and successors), read by :func:`eqdrive_ros.data.argoverse2.read_av2_map`.
"""

from __future__ import annotations

from pathlib import Path

from eqdrive_ros.data.argoverse2 import read_av2_map
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.hd_map import is_geojson_file, read_geojson_centerlines, read_vector_map_xml
from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.records import MapLanes


def read_argoverse1(path: Path) -> MapLanes:
    """One city's Argoverse 1 HD map: GeoJSON centerlines or vector-map XML (by the name).

    Raises:
        MapError: what :func:`read_geojson_centerlines` / :func:`read_vector_map_xml`
            raise as DataError (missing file, malformed content, no city in the name).
    """
    path = Path(path)
    try:
        if is_geojson_file(path):
            city, lanes = read_geojson_centerlines(path)
        else:
            city, lanes = read_vector_map_xml(path)
    except DataError as exc:
        raise MapError(exc.path, exc.problem) from None
    return MapLanes(path=path, format="argoverse1", lanes=lanes, coordinates=f"Argoverse 1 city frame ({city})")


def read_argoverse2(path: Path) -> MapLanes:
    """The lane segments of an Argoverse 2 ``log_map_archive_<id>.json``.

    Raises:
        MapError: what :func:`read_av2_map` raises as DataError.
    """
    path = Path(path)
    try:
        lanes = read_av2_map(path)
    except DataError as exc:
        raise MapError(exc.path, exc.problem) from None
    if not lanes:
        raise MapError(path, "no lane segments")
    return MapLanes(path=path, format="argoverse2", lanes=lanes, coordinates="Argoverse 2 city frame")
