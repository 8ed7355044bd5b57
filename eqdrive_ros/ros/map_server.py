"""The ``eqdrive_map_server`` rclpy node: ``ros2 run eqdrive_ros map_server``.

Loads a lane map file (Lanelet2 OSM, Argoverse 1 GeoJSON / vector-map XML, Argoverse 2
``log_map_archive_*.json``; :mod:`eqdrive_ros.maps`) and publishes its centerlines the way
the predictor reads them: a latched (reliable, transient_local) visualization_msgs/
MarkerArray, DELETEALL then one LINE_STRIP per lane in its driving direction, key
(``ns`` "lanes", ``id`` = the lane's index in the map), ``text`` = the map's lane id.
The map's successors become coincident endpoints (the predictor's rule); the start-up
log says how well the two agreed before and after the map server reshaped the strips.

At start the whole map is published once (transient_local keeps it for late joiners).
With ``radius_m`` > 0 and an ego odometry on ``~/input/ego``, the lanes within
``radius_m`` of the ego replace it, and again whenever the ego has moved ``republish_m``
from where they were chosen (a selection that did not change is not republished).

Topics:
  centerlines_topic   visualization_msgs/MarkerArray (default /eqdrive_predictor/input/centerlines)
  ~/input/ego         nav_msgs/Odometry of the ego (optional; header.frame_id = frame_id)
"""

from __future__ import annotations

import math
import time
from typing import NoReturn

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.maps import FORMAT_AUTO, FORMAT_CHOICES, LaneSelector, LoadOptions, MapError, ServedMap, load_lane_map
from eqdrive_ros.param_spec import Param
from eqdrive_ros.ros.encoders import encode_line_strips
from eqdrive_ros.ros.executable import StartupError, declare_error, descriptor, exit_process, run_executable

NODE_NAME = "eqdrive_map_server"
DEFAULT_CENTERLINES_TOPIC = "/eqdrive_predictor/input/centerlines"  # the predictor's input with its defaults
LANE_NAMESPACE = "lanes"
REPUBLISH_FRACTION = 0.25  # republish_m = 0: republish after the ego moved this fraction of radius_m
LOG_THROTTLE_S = 5.0
MAX_DISTANCE_M = 1e6
LANES_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Best effort: a best-effort odometry publisher matches too (a reliable one always does).
EGO_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)


PARAMS = (
    Param("map_path", "", "the lane map file (required): Lanelet2 .osm/.osm.gz, Argoverse 1 "
                "<CITY>_lane_centerlines.geojson[.gz] or *vector_map*.xml, Argoverse 2 log_map_archive_*.json"),
    Param("format", FORMAT_AUTO, f"map format: {', '.join(FORMAT_CHOICES)} (auto: from the file)",
                choices=FORMAT_CHOICES),
    Param("frame_id", "map", "frame of the published centerlines; the ego must be in it"),
    Param("origin_lat", math.nan, "Lanelet2 maps with lat/lon only: UTM projection origin latitude (degrees); "
                "nodes with Autoware local_x/local_y tags use those instead"),
    Param("origin_lon", math.nan, "Lanelet2 maps with lat/lon only: UTM projection origin longitude (degrees)"),
    Param("radius_m", 200.0, "with an ego on ~/input/ego: publish the lanes within this distance of it "
                "(0 = always the whole map, no ego input)", 0.0, MAX_DISTANCE_M),
    Param("republish_m", 0.0, "republish the lanes around the ego after it moved this far from where they "
                "were chosen (0 = radius_m / 4)", 0.0, MAX_DISTANCE_M),
    Param("centerlines_topic", DEFAULT_CENTERLINES_TOPIC, "where the centerlines go (the predictor's "
                "~/input/centerlines)"),
)


def republish_distance(radius_m: float, republish_m: float) -> float:
    """The distance the ego moves before the lanes around it are chosen again."""
    return republish_m if republish_m > 0.0 else REPUBLISH_FRACTION * radius_m


class MapServerNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values: dict[str, object] = {}
        for p in PARAMS:
            try:
                self.declare_parameter(p.name, p.default, descriptor(p))
            except Exception as exc:  # rclpy raises several types for bad overrides
                raise StartupError(declare_error(p, exc)) from None
            values[p.name] = self.get_parameter(p.name).value
            if p.choices and values[p.name] not in p.choices:
                raise StartupError(f"parameter {p.name}: {values[p.name]!r} is not one of {', '.join(p.choices)}")
        if not values["map_path"]:
            raise StartupError("parameter map_path is required: the lane map file to serve "
                               "(e.g. -p map_path:=town.osm -p origin_lat:=49.0 -p origin_lon:=8.4)")
        self.frame_id = str(values["frame_id"])
        self.radius_m = float(values["radius_m"])
        self.republish_m = republish_distance(self.radius_m, float(values["republish_m"]))
        options = LoadOptions(format=str(values["format"]), origin_lat=float(values["origin_lat"]),
                              origin_lon=float(values["origin_lon"]))
        start = time.perf_counter()
        try:
            self.map: ServedMap = load_lane_map(str(values["map_path"]), options)
        except MapError as exc:
            raise StartupError(" ".join(str(exc).split())) from None
        self.get_logger().info(f"map {self.map.summary()} ({(time.perf_counter() - start) * 1e3:.0f} ms)")
        self._keys = [(LANE_NAMESPACE, i) for i in range(len(self.map.lanes))]
        self._polylines = [c.xy for c in self.map.lanes]
        self._texts = [c.lane_id for c in self.map.lanes]
        self._selector = LaneSelector(self.map.lanes) if self.radius_m > 0.0 else None
        self._last_warned: dict[str, float] = {}
        self.published: np.ndarray | None = None  # lane indices of the last publication
        self.center: tuple[float, float] | None = None  # ego position the last selection was made at
        self.publications = 0
        self.lanes_pub = self.create_publisher(MarkerArray, str(values["centerlines_topic"]), LANES_QOS)
        self._publish(np.arange(len(self.map.lanes)), "the whole map")
        if self._selector is not None:
            self.create_subscription(Odometry, "~/input/ego", self._on_ego, EGO_QOS)

    def _warn(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warned.get(kind, -math.inf) >= LOG_THROTTLE_S:
            self._last_warned[kind] = now
            self.get_logger().warning(text)

    def _publish(self, lanes: np.ndarray, what: str) -> None:
        raw = encode_line_strips([self._keys[i] for i in lanes], [self._polylines[i] for i in lanes],
                                 self.get_clock().now().nanoseconds, self.frame_id,
                                 texts=[self._texts[i] for i in lanes])
        self.lanes_pub.publish(raw)
        self.published = lanes
        self.publications += 1
        self.get_logger().info(f"published {len(lanes)} lanes ({what}) on {self.lanes_pub.topic_name}")

    def _on_ego(self, msg: Odometry) -> None:
        if msg.header.frame_id != self.frame_id:
            self._warn("ego_frame", f"dropping ego odometry in frame '{msg.header.frame_id}': it must be in "
                                    f"'{self.frame_id}'")
            return
        x, y = msg.pose.pose.position.x, msg.pose.pose.position.y
        if not (math.isfinite(x) and math.isfinite(y)):
            self._warn("ego_finite", "dropping ego odometry with a non-finite position")
            return
        if self.center is not None and math.hypot(x - self.center[0], y - self.center[1]) < self.republish_m:
            return
        assert self._selector is not None
        lanes = self._selector.within(x, y, self.radius_m)
        self.center = (x, y)
        if not len(lanes):
            self._warn("no_lanes", f"no lanes within {self.radius_m:g} m of the ego at ({x:.1f}, {y:.1f})")
        if self.published is not None and np.array_equal(lanes, self.published):
            return  # what is served did not change
        self._publish(lanes, f"within {self.radius_m:g} m of the ego at ({x:.1f}, {y:.1f})")


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``map_server`` executable. Exit 0 on SIGINT, 1 on start-up errors."""
    return run_executable(NODE_NAME, MapServerNode, lambda node, executor: rclpy.spin(node, executor=executor),
                          args)


def executable() -> NoReturn:
    """The installed ``map_server``: :func:`main`, then the quick exit (``exit_process``)."""
    exit_process(main())


if __name__ == "__main__":
    executable()
