"""``python -m eqdrive_ros.maps MAP``: what the map server would serve from a map file.

Prints the lane count, the coordinates used and how the map's successors and the
predictor's endpoint rule agree before and after the map server reshapes the strips
(the figure docs/maps.md reports). Exit 0, or 1 with one line for a bad map.
"""

from __future__ import annotations

import argparse
import logging
import sys

from eqdrive_ros.maps.errors import MapError
from eqdrive_ros.maps.loader import LoadOptions, load_lane_map
from eqdrive_ros.maps.records import FORMAT_AUTO, FORMAT_CHOICES


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eqdrive_ros.maps", description=__doc__.splitlines()[0])
    parser.add_argument("map", help="the map file (as map_server's map_path)")
    parser.add_argument("--format", default=FORMAT_AUTO, choices=FORMAT_CHOICES)
    parser.add_argument("--origin", nargs=2, type=float, metavar=("LAT", "LON"),
                        help="UTM origin of a Lanelet2 map with lat/lon only (e.g. 49.0 8.4)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="[%(levelname)s] [%(name)s]: %(message)s")
    lat, lon = args.origin if args.origin else (None, None)
    try:
        served = load_lane_map(args.map, LoadOptions(format=args.format, origin_lat=lat, origin_lon=lon))
    except MapError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    print(served.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
