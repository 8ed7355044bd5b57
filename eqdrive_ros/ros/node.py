"""The ``eqdrive_predictor`` rclpy node: ``ros2 run eqdrive_ros predictor``.

A thin adapter: messages in -> PredictorCore -> CDR bytes out (DESIGN §4).

Topics (relative to the node, remappable with ``--ros-args -r``):
  ~/input/tracks        nav_msgs/Odometry, one per agent per observation (child_frame_id = track id)
  ~/input/centerlines   visualization_msgs/MarkerArray of LINE_STRIPs (latched, transient_local)
  ~/output/paths        nav_msgs/Path per (agent, mode); agents in the order of the MarkerArray, ranks 0..H-1
  ~/output/predictions  visualization_msgs/MarkerArray: DELETEALL, then per (agent, mode) a LINE_STRIP
  /diagnostics          diagnostic_msgs/DiagnosticArray, once per second
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.core.params import NODE_NAME, PARAMS, Param, check_model, core_config
from eqdrive_ros.errors import UsageError
from eqdrive_ros.core.predictor_core import CycleResult, PredictorCore
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.model.runtime import configure_cpu, tune_malloc
from eqdrive_ros.resources import default_model_path
from eqdrive_ros.ros.encoders import encode_result
from eqdrive_ros.client import stamp_ns
from eqdrive_ros.ros.inputs import apply_centerlines


TRACKS_QOS = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
LANES_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_PERIOD_S = 1.0
LOG_THROTTLE_S = 5.0
LATENCY_WINDOW = 100


class StartupError(Exception):
    """The node cannot start (bad parameter, missing model); the message says why."""


def _descriptor(p: Param) -> ParameterDescriptor:
    d = ParameterDescriptor(description=p.description, read_only=True)
    if isinstance(p.default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(p.default, int):
        d.type = ParameterType.PARAMETER_INTEGER
        if p.low is not None:
            d.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=1)]
    elif isinstance(p.default, float):
        d.type = ParameterType.PARAMETER_DOUBLE
        if p.low is not None:
            d.floating_point_range = [FloatingPointRange(from_value=float(p.low), to_value=float(p.high), step=0.0)]
    else:
        d.type = ParameterType.PARAMETER_STRING
    return d


class PredictorNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = {}
        for p in PARAMS:
            try:
                self.declare_parameter(p.name, p.default, _descriptor(p))
            except Exception as exc:  # rclpy raises several types for bad overrides
                raise StartupError(f"parameter {p.name}: {exc}") from None
            values[p.name] = self.get_parameter(p.name).value
        self.params = values
        if values["torch_threads"]:
            configure_cpu(int(values["torch_threads"]))  # threads + malloc tuned for a service
        else:
            tune_malloc()
        model_path = Path(values["model_path"]) if values["model_path"] else default_model_path()
        try:
            forecaster = Forecaster.from_checkpoint(model_path)
        except CheckpointError as exc:
            raise StartupError(f"cannot load the model: {exc}") from None
        try:
            check_model(values, forecaster.model.cfg.t_in, model_path)
        except UsageError as exc:
            raise StartupError(str(exc)) from None
        self.core = PredictorCore(forecaster, core_config(values))
        self.step_ns = 100_000_000
        self.frame_id = values["frame_id"]
        self.create_subscription(Odometry, "~/input/tracks", self._on_track, TRACKS_QOS)
        self.create_subscription(MarkerArray, "~/input/centerlines", self._on_centerlines, LANES_QOS)
        self.paths_pub = self.create_publisher(PathMsg, "~/output/paths", OUTPUT_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, "~/output/predictions", OUTPUT_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS)
        self.period_s = 1.0 / values["rate_hz"]
        self.settle_s = values["input_settle_ms"] / 1e3
        self.timer = self.create_timer(self.period_s, self._on_tick)
        self.diag_timer = self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics)
        self._skip_next = False
        self._last_warned: dict[str, float] = {}
        self.cycles = 0
        self.skipped_ticks = 0
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._cycle_walls: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._last_timings: dict[str, float] = {}
        self.last_agents = 0
        self.get_logger().info(f"model {model_path} ({sum(p.numel() for p in forecaster.model.parameters()):,} "
                               f"parameters); frame '{self.frame_id}', {values['rate_hz']} Hz")

    # --- inputs ------------------------------------------------------------------
    def _warn(self, kind: str, text: str) -> None:
        """Log a warning at most once per LOG_THROTTLE_S for each kind of problem (rclpy's
        own throttle is per call site, so every kind would share one window here)."""
        now = time.monotonic()
        if now - self._last_warned.get(kind, -math.inf) >= LOG_THROTTLE_S:
            self._last_warned[kind] = now
            self.get_logger().warning(text)

    def _on_track(self, msg: Odometry) -> None:
        p = msg.pose.pose.position
        ok = self.core.on_track(msg.child_frame_id, stamp_ns(msg.header.stamp), p.x, p.y, msg.header.frame_id,
                                received_s=time.monotonic())
        if not ok:
            self._warn("tracks", f"dropping track messages (counts by reason: {dict(self.core.dropped)})")

    def _on_centerlines(self, msg: MarkerArray) -> None:
        for problem in apply_centerlines(self.core, msg):
            self._warn("centerlines", problem)

    # --- the cycle ---------------------------------------------------------------
    def _on_tick(self) -> None:
        if self._skip_next:  # the previous cycle overran: skip this tick, never queue
            self._skip_next = False
            self.skipped_ticks += 1
            return
        start = time.perf_counter()
        now_ns = self.get_clock().now().nanoseconds
        self._publish(self.core.tick(now_ns, time.monotonic(), self.settle_s), now_ns)
        wall = time.perf_counter() - start
        self._latencies.append(wall * 1e3)
        self._cycle_walls.append(time.monotonic())
        self.cycles += 1
        if wall > self.period_s:
            self._skip_next = True
            self._warn("overrun", f"cycle took {wall * 1e3:.0f} ms > period {self.period_s * 1e3:.0f} ms: skipping a tick")

    def _publish(self, result: CycleResult | None, now_ns: int) -> None:
        t = time.perf_counter()
        paths, markers = encode_result(result, now_ns, self.step_ns, self.frame_id)
        serialized = time.perf_counter()
        for p in paths:
            self.paths_pub.publish(p)
        self.markers_pub.publish(markers)
        done = time.perf_counter()
        self.last_agents = 0 if result is None else len(result.track_ids)
        if result is not None:
            self._last_timings = {**result.timings_ms, "serialize_ms": (serialized - t) * 1e3,
                                  "publish_ms": (done - serialized) * 1e3}

    def _publish_diagnostics(self) -> None:
        status = DiagnosticStatus(name=f"{NODE_NAME}: prediction cycle", hardware_id=NODE_NAME)
        lat = np.array(self._latencies) if self._latencies else np.zeros(1)
        walls = np.array(self._cycle_walls)
        rate = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 and walls[-1] > walls[0] else 0.0
        overrun = self.skipped_ticks > 0 and lat.max() > self.period_s * 1e3
        status.level = DiagnosticStatus.WARN if (overrun or self.core.dropped) else DiagnosticStatus.OK
        status.message = "skipping ticks: cycles overrun" if overrun else (
            "dropping bad input" if self.core.dropped else "ok")
        values = {
            "cycle_rate_hz": f"{rate:.2f}", "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
            "latency_ms_max": f"{lat.max():.2f}", "cycles": str(self.cycles), "skipped_ticks": str(self.skipped_ticks),
            "tracks": str(len(self.core.buffer)), "lanes": str(self.core.num_lanes),
            "predicted_agents": str(self.last_agents), "evicted_tracks": str(self.core.buffer.evicted),
            "clock_resets": str(self.core.clock_resets), "settled_cycles": str(self.core.settled_cycles),
            "truncated_agents": str(self.core.truncated_agents),
            **{k: f"{v:.2f}" for k, v in self._last_timings.items()},
            **{f"dropped_{k}": str(v) for k, v in sorted(self.core.dropped.items())},
        }
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``predictor`` executable. Exit 0 on SIGINT, 1 on start-up errors."""
    logging.basicConfig(level=logging.INFO, format="[%(levelname)s] [%(name)s]: %(message)s")
    rclpy.init(args=args if args is not None else sys.argv)
    node = None
    try:
        node = PredictorNode()
        rclpy.spin(node)
    except StartupError as exc:
        print(f"[FATAL] [{NODE_NAME}]: {exc}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
