"""One loader for a map folder: Argoverse 1 HD map (lane-level) or navmap (road-level).

The kind is detected from the files:

* ``"hd"``: any ``*.geojson`` / ``*.geojson.gz`` lane-centerline file or
  ``*vector_map*.xml`` vector map (see :mod:`eqdrive_ros.data.hd_map`); one file per
  city (a folder may hold MIA and PIT). A single such file may be given instead of a
  folder.
* ``"navmap"``: ``<CITY>.json`` road graphs (see :mod:`eqdrive_ros.data.navmap`),
  used only when there are no HD map files.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.hd_map import (
    GEOJSON_SUFFIXES,
    VECTOR_MAP_GLOB,
    is_geojson_file,
    is_vector_map_file,
    read_geojson_centerlines,
    read_vector_map_xml,
    vector_map_city,
)
from eqdrive_ros.data.navmap import DEFAULT_SPACING_M, NAVMAP_SUFFIX, NavMapStore
from eqdrive_ros.data.records import Centerline

logger = logging.getLogger(__name__)

MapKind = Literal["hd", "navmap"]
HD_MAP_GLOBS: tuple[str, ...] = tuple(f"*{suffix}" for suffix in GEOJSON_SUFFIXES) + (VECTOR_MAP_GLOB,)
EXPECTED_FILES = (
    "expected Argoverse 1 HD map files (*.geojson, *.geojson.gz lane centerlines or "
    "*vector_map*.xml) or navmap files (<CITY>.json)"
)


class MapStore:
    """Centerlines per city from a map folder (or one HD map file), loaded once per city.

    GeoJSON files name their city inside the file, so the first :meth:`cities` or
    :meth:`centerlines` call reads every GeoJSON file of the folder (and keeps the
    lanes); vector-map XML files are read when their city is first asked for.
    ``spacing`` and ``two_way_roads`` apply to navmaps only (see :class:`NavMapStore`).

    Raises:
        DataError: the path does not exist, or holds no map files of either kind.
    """

    def __init__(self, folder: Path, spacing: float = DEFAULT_SPACING_M, two_way_roads: bool = True) -> None:
        self.folder = Path(folder)
        self._navmap: NavMapStore | None = None
        self._hd_files: list[Path] = []
        self._city_files: dict[str, Path] | None = None  # HD: city -> its file, built lazily
        self._cache: dict[str, list[Centerline]] = {}
        if self.folder.is_file():
            if not (is_geojson_file(self.folder) or is_vector_map_file(self.folder)):
                raise DataError(self.folder, "not an HD map file (expected .geojson, .geojson.gz or .xml)")
            self._hd_files = [self.folder]
        elif self.folder.is_dir():
            self._hd_files = sorted({p for pattern in HD_MAP_GLOBS for p in self.folder.glob(pattern) if p.is_file()})
            if not self._hd_files:
                if not any(self.folder.glob(f"*{NAVMAP_SUFFIX}")):
                    raise DataError(self.folder, f"no map files in folder: {EXPECTED_FILES}")
                self._navmap = NavMapStore(self.folder, spacing=spacing, two_way_roads=two_way_roads)
            elif any(self.folder.glob(f"*{NAVMAP_SUFFIX}")):
                logger.info("%s: HD map files found, ignoring the navmap files beside them", self.folder)
        else:
            raise DataError(self.folder, "map folder not found")
        logger.debug("map %s: kind %s", self.folder, self.kind)

    @property
    def kind(self) -> MapKind:
        """``"hd"`` (lane-level HD map) or ``"navmap"`` (road-level graph)."""
        return "navmap" if self._navmap is not None else "hd"

    def files(self) -> list[Path]:
        """The files the maps come from, sorted (for cache keys)."""
        if self._navmap is not None:
            return sorted(self.folder.glob(f"*{NAVMAP_SUFFIX}"))
        return list(self._hd_files)

    def cities(self) -> list[str]:
        """City names available, sorted.

        Raises:
            DataError: an unreadable GeoJSON file, or two files for one city.
        """
        if self._navmap is not None:
            return self._navmap.cities()
        return sorted(self._index())

    def centerlines(self, city: str) -> list[Centerline]:
        """Centerlines of ``city`` (loaded once, then cached on this store).

        Raises:
            DataError: unknown city (the message lists the available ones), or a
                malformed map file.
        """
        if self._navmap is not None:
            return self._navmap.centerlines(city)
        city_files = self._index()
        if city not in city_files:
            available = ", ".join(sorted(city_files)) or "none"
            raise DataError(self.folder, f"unknown city {city!r} (maps available: {available})")
        if city not in self._cache:
            path = city_files[city]
            _, lanes = read_vector_map_xml(path)
            self._cache[city] = lanes
            logger.debug("HD map %s from %s: %d lanes", city, path, len(lanes))
        return self._cache[city]

    def _index(self) -> dict[str, Path]:
        """City -> HD map file; reads (and caches) the GeoJSON files on first use."""
        if self._city_files is None:
            city_files: dict[str, Path] = {}
            for path in self._hd_files:
                if is_geojson_file(path):
                    city, lanes = read_geojson_centerlines(path)
                else:
                    city, lanes = vector_map_city(path), None
                if city in city_files:
                    raise DataError(self.folder, f"two map files for city {city}: {city_files[city].name} "
                                                 f"and {path.name} (keep one per city)")
                city_files[city] = path
                if lanes is not None:
                    self._cache[city] = lanes
            self._city_files = city_files
        return self._city_files
