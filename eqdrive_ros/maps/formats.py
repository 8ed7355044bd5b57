"""Which reader a map file needs: from its name, else from its first bytes.

* ``lanelet2``: ``*.osm``, ``*.osm.gz``, or an ``*.xml[.gz]`` whose root is ``<osm>``.
* ``argoverse1``: ``*.geojson``, ``*.geojson.gz`` (lane centerlines) or another ``*.xml``
  (the vector map, ``pruned_argoverse_<CITY>_<ID>_vector_map.xml``); a ``*.json`` holding a
  GeoJSON FeatureCollection.
* ``argoverse2``: ``log_map_archive_*.json`` or any ``*.json`` holding ``lane_segments``; a
  scenario folder with exactly one ``log_map_archive_*.json``.
"""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

from eqdrive_ros.data.files import GZIP_MAGIC
from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.records import FORMAT_AUTO, FORMAT_CHOICES, MAP_FORMATS, MapFormat

AV2_MAP_PREFIX = "log_map_archive_"
AV2_MAP_GLOB = f"{AV2_MAP_PREFIX}*.json"
SNIFF_BYTES = 65536  # enough of a file's start to see its root element / first keys
EXPECTED = ("expected a Lanelet2 .osm / .osm.gz, an Argoverse 1 .geojson / .geojson.gz or vector-map .xml, "
            "or an Argoverse 2 log_map_archive_*.json")


def _head(path: Path) -> bytes:
    """The first bytes of the file (decompressed when it is gzip)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(SNIFF_BYTES)
        if raw.startswith(GZIP_MAGIC):
            with gzip.open(path, "rb") as f:
                raw = f.read(SNIFF_BYTES)
    except (OSError, EOFError, zlib.error) as exc:
        raise MapError(path, f"cannot read the map file: {getattr(exc, 'strerror', None) or exc}") from None
    return raw


def _stem(name: str) -> str:
    """The file name without a trailing ``.gz``, lower case."""
    name = name.lower()
    return name[:-3] if name.endswith(".gz") else name


def detect_format(path: Path) -> MapFormat:
    """The map format of an existing file, from its name, else its content.

    Raises:
        MapError: the name and content fit none of the formats.
    """
    path = Path(path)
    name = _stem(path.name)
    if name.endswith(".osm"):
        return "lanelet2"
    if name.endswith(".geojson"):
        return "argoverse1"
    if name.endswith(".xml"):
        return "lanelet2" if b"<osm" in _head(path) else "argoverse1"
    if name.endswith(".json"):
        if name.startswith(AV2_MAP_PREFIX):
            return "argoverse2"
        head = _head(path)
        if b'"lane_segments"' in head:
            return "argoverse2"
        if b'"FeatureCollection"' in head:
            return "argoverse1"
    raise MapError(path, f"cannot tell the map format from the file name or content: {EXPECTED}; "
                         f"or set format ({', '.join(MAP_FORMATS)})")


def resolve(path: Path, fmt: str = FORMAT_AUTO) -> tuple[MapFormat, Path]:
    """(format, file) for a map path and a format choice (``auto`` detects it).

    A folder is accepted for Argoverse 2: the scenario folder of one ``log_map_archive_*.json``.

    Raises:
        MapError: unknown format choice, missing path, a folder without exactly one
            AV2 map archive, or a file whose format cannot be told.
    """
    path = Path(path)
    if fmt not in FORMAT_CHOICES:
        raise MapError(path, f"unknown map format {fmt!r}: use one of {', '.join(FORMAT_CHOICES)}")
    if path.is_dir():
        archives = sorted(path.glob(AV2_MAP_GLOB))
        if len(archives) != 1 or fmt not in (FORMAT_AUTO, "argoverse2"):
            raise MapError(path, f"a folder is read only as an Argoverse 2 scenario folder with one {AV2_MAP_GLOB} "
                                 f"(found {len(archives)}); give the map file itself")
        return "argoverse2", archives[0]
    if not path.exists():
        raise MapError(path, "map file not found")
    if not path.is_file():
        raise MapError(path, "not a regular file")
    if fmt == FORMAT_AUTO:
        return detect_format(path), path
    return fmt, path  # type: ignore[return-value]  (checked against FORMAT_CHOICES above)
