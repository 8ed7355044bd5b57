"""The ``eqdrive_predictor`` rclpy node: ``ros2 run eqdrive_ros predictor``.

A thin adapter: messages in -> PredictorCore -> CDR bytes out (DESIGN §4).

Threads: the executor takes the inputs and fires the timer; the cycle runs on a
:class:`CycleWorker` thread. Track messages arrive raw (CDR bytes, decoded by numpy-free
struct reads) and each executor wake-up drains every queued one. A cycle runs as soon as
a step's burst is complete (``cycle_on_input``), at most ``rate_hz`` times a second; the
timer covers the rest (no input: empty results; a step that never completes).

Topics (relative to the node, remappable with ``--ros-args -r``):
  ~/input/tracks        nav_msgs/Odometry, one per agent per observation (child_frame_id = track id)
  ~/input/centerlines   visualization_msgs/MarkerArray of LINE_STRIPs (latched, transient_local)
  ~/input/ego           nav_msgs/Odometry of the ego (optional): over the cap, the agents nearest it are
                        predicted by the model, the rest get a constant-velocity forecast ("cv")
  ~/output/paths        nav_msgs/Path per (agent, mode); agents in the order of the MarkerArray, ranks 0..H-1
  ~/output/predictions  visualization_msgs/MarkerArray: DELETEALL, then per (agent, mode) a LINE_STRIP
  /diagnostics          diagnostic_msgs/DiagnosticArray, once per second

``managed:=true``: a lifecycle node (:class:`ManagedPredictorNode`) that does the same
start-up in its configure / activate transitions (docs/node.md, "Managed (lifecycle) node").
"""

from __future__ import annotations

import gc
import math
import threading
import time
import traceback
from collections import deque
from typing import Callable, NoReturn

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from lifecycle_msgs.srv import ChangeState
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.core.params import NODE_NAME, PARAMS, check_model, core_config, validate
from eqdrive_ros.errors import UsageError
from eqdrive_ros.core.cycle_worker import CycleWorker
from eqdrive_ros.core.forecast_kinds import PRIORITY_RECENT
from eqdrive_ros.core.gc_pauses import CollectorFreeze, PauseMonitor
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.predictor_core import LIMIT_BUDGET, CycleInput, CycleResult, PredictorCore, Selection, warm_up
from eqdrive_ros.history_routing import RoutedForecaster, forecaster_from_params
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.model.runtime import configure_cpu, tune_malloc
from eqdrive_ros.ros.encoders import encode_result
from eqdrive_ros.ros.executable import StartupError, declare_error, descriptor, exit_process, run_executable
from eqdrive_ros.ros.decoders import DecodeError, decode_odometry
from eqdrive_ros.ros.drain import drain
from eqdrive_ros.ros.inputs import apply_centerlines


TRACKS_QOS = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# The ego: best effort, so a best-effort odometry publisher (common for sensors) matches
# too; only the newest message matters.
EGO_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST)
LANES_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
OUTPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_PERIOD_S = 1.0
LOG_THROTTLE_S = 5.0
LATENCY_WINDOW = 100
INPUT_MIN_GAP = 0.9  # input-triggered cycles: t0 at least this many periods after the last
TIMER_QUIET = 1.5  # the timer stands by while input-triggered cycles came within this many periods
WARM_UP_AGENTS = 128  # the start-up cycle's scene size at most (max_agents if smaller)
PATHS_HISTORY_CYCLES = 4  # cycles of Paths the writer keeps for a reader that lags behind
SHUTDOWN_LINGER_S = 0.5  # after the lifecycle shutdown: keep answering so the reply gets out
SPIN_SLICE_S = 0.25  # the executor's wait between checks of the lifecycle shutdown


def paths_qos(modes: int, agents_per_cycle: int) -> QoSProfile:
    """Reliable, and deep enough for several whole cycles of Paths (one per agent and
    mode): a shallower history is overwritten by the next bursts before a reader that
    lags a little behind takes them (KEEP_LAST drops unacknowledged samples too).
    ``agents_per_cycle``: the most agents a cycle outputs (the node passes max_tracks:
    agents over max_agents are in the output too, with the constant-velocity forecast)."""
    return QoSProfile(depth=max(10, PATHS_HISTORY_CYCLES * modes * agents_per_cycle),
                      reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


class _Predictor:
    """The predictor itself, shared by :class:`PredictorNode` (a plain node: everything at
    construction) and :class:`ManagedPredictorNode` (a lifecycle node: the same steps in its
    transitions). Start-up is three steps: :meth:`_read_parameters` (declare + validate),
    :meth:`_configure` (load and warm the model; subscriptions, publishers, timers, the cycle
    thread) and :meth:`_activate` (publish); :meth:`_deactivate` pauses the outputs (inputs
    keep buffering), :meth:`_release` undoes :meth:`_configure`. Mixed into an rclpy node."""

    managed = False

    def _init_predictor(self) -> None:
        self.params: dict = {}
        self.core: PredictorCore | None = None
        self.worker: CycleWorker | None = None
        self._owned: list[tuple[Callable[[object], object], object]] = []  # (destroy, entity) made by _configure
        self._active = False  # outputs published (a cycle runs only then)
        self._publish_lock = threading.Lock()  # _deactivate waits for a cycle's publishing to finish
        self.finished = Future()  # done after the lifecycle shutdown transition: main() exits
        self._gc_monitor = PauseMonitor()  # the collector's pauses, for /diagnostics
        self._gc_freeze = CollectorFreeze()  # gc_freeze: start-up objects out of the full collections

    def _read_parameters(self) -> dict:
        """Declare the parameters not declared yet (read-only, with descriptors) and validate
        them all; StartupError names the first bad one (it stays undeclared, so a later call
        reports it again)."""
        values, error = {}, None
        for p in PARAMS:
            if not self.has_parameter(p.name):
                try:
                    self.declare_parameter(p.name, p.default, descriptor(p))
                except Exception as exc:  # rclpy raises several types for bad overrides
                    error = error or declare_error(p, exc)
                    continue
            values[p.name] = self.get_parameter(p.name).value
        if error is not None:
            raise StartupError(error)
        try:
            validate(values)  # what the descriptors cannot say (a string parameter's choices)
        except UsageError as exc:
            raise StartupError(str(exc)) from None
        self.params = values
        return values

    def _configure(self, values: dict) -> None:
        """Load and warm up the model, then create the subscriptions, publishers, timers and
        the cycle thread (inputs buffer from here on; outputs wait for :meth:`_activate`).
        All or nothing: on an error whatever was made is released again."""
        try:
            self._setup(values)
        except BaseException:
            self._release()
            raise

    def _setup(self, values: dict) -> None:
        if values["torch_threads"]:
            configure_cpu(int(values["torch_threads"]))  # threads + malloc tuned for a service
        else:
            tune_malloc()
        try:
            forecaster, model_path = forecaster_from_params(values)
        except CheckpointError as exc:
            raise StartupError(f"cannot load the model: {exc}") from None
        except UsageError as exc:
            raise StartupError(str(exc)) from None
        try:
            check_model(values, forecaster.model.cfg.t_in, model_path)
        except UsageError as exc:
            raise StartupError(str(exc)) from None
        cfg = core_config(values)
        self.core = PredictorCore(forecaster, cfg)
        self.warm_up_ms = warm_up(forecaster, cfg, min(cfg.max_agents, WARM_UP_AGENTS))
        if isinstance(forecaster, RoutedForecaster):
            forecaster.reset_counts()  # /diagnostics count live cycles only
        self.step_ns = 100_000_000
        self.frame_id = values["frame_id"]
        self.period_s = 1.0 / values["rate_hz"]
        self.period_ns = int(round(self.period_s * 1e9))
        self.settle_s = values["input_settle_ms"] / 1e3
        self.cycle_on_input = bool(values["cycle_on_input"])
        self._lock = threading.Lock()  # the core's buffers: input callbacks vs the cycle thread
        self._last_warned: dict[str, float] = {}
        self.cycles = 0
        self.input_cycles = 0
        self.skipped_ticks = 0
        self._last_t0: int | None = None
        self._last_input_cycle_ns: int | None = None
        self._latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._cycle_walls: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._last_timings: dict[str, float] = {}
        self.last_agents = 0  # predicted by the model in the last published cycle
        self.last_short = 0  # of those: by the short-history model
        self.last_cheap = 0  # given the constant-velocity forecast in the last published cycle
        self.last_reused = 0  # given their recent model forecast ("prev") in the last published cycle
        self.last_truncated = 0
        self.last_selection: Selection | None = None
        modes = forecaster.model.cfg.num_modes
        self.worker = CycleWorker(self._cycle)
        self._tracks_sub = self._own(self.destroy_subscription, self.create_subscription(
            Odometry, "~/input/tracks", self._on_track, TRACKS_QOS, raw=True))
        self._own(self.destroy_subscription, self.create_subscription(
            MarkerArray, "~/input/centerlines", self._on_centerlines, LANES_QOS))
        self._ego_sub = self._own(self.destroy_subscription, self.create_subscription(
            Odometry, "~/input/ego", self._on_ego, EGO_QOS, raw=True))
        self.paths_pub = self._own(self._destroy_output_publisher, self._create_output_publisher(
            PathMsg, "~/output/paths", paths_qos(modes, cfg.max_tracks)))
        self.markers_pub = self._own(self._destroy_output_publisher, self._create_output_publisher(
            MarkerArray, "~/output/predictions", OUTPUT_QOS))
        self.diag_pub = self._own(self.destroy_publisher, self.create_publisher(
            DiagnosticArray, "/diagnostics", OUTPUT_QOS))
        self.timer = self._own(self.destroy_timer, self.create_timer(self.period_s, self._on_tick))
        self.diag_timer = self._own(self.destroy_timer, self.create_timer(DIAGNOSTICS_PERIOD_S,
                                                                          self._publish_diagnostics))
        budget = (f"fewer if the whole cycle would take over cycle_budget_ms {cfg.cycle_budget_ms:g}"
                  if cfg.cycle_budget_ms > 0 else "no cycle budget")
        self.get_logger().info(f"model {model_path} ({sum(p.numel() for p in forecaster.model.parameters()):,} "
                               f"parameters); frame '{self.frame_id}', {values['rate_hz']} Hz, up to {cfg.max_agents} "
                               f"agents by the model, {budget}; warm-up cycle "
                               f"({min(cfg.max_agents, WARM_UP_AGENTS)} agents) {self.warm_up_ms:.0f} ms")
        if isinstance(forecaster, RoutedForecaster):
            self.get_logger().info(f"agents seen at fewer than {forecaster.below_steps} of {forecaster.model.cfg.t_in} past "
                                   f"steps: short-history model {forecaster.short_path}")
        if values["gc_freeze"]:  # last: everything start-up made is alive now and stays
            self._gc_freeze.freeze()
        self._gc_monitor.install()  # after the freeze's own full collection: not a pause of the node's cycles

    def _own(self, destroy: Callable[[object], object], entity):
        """Remember an entity :meth:`_configure` made, for :meth:`_release`; returns it."""
        self._owned.append((destroy, entity))
        return entity

    def _create_output_publisher(self, msg_type, topic: str, qos: QoSProfile):
        return self.create_publisher(msg_type, topic, qos)

    def _destroy_output_publisher(self, publisher) -> None:
        self.destroy_publisher(publisher)

    def _activate(self) -> None:
        with self._publish_lock:
            self._active = True

    def _deactivate(self) -> None:
        """Stop publishing; returns once a cycle that was publishing has finished (no cycle
        is ever published in part). Inputs keep buffering."""
        with self._publish_lock:
            self._active = False

    def _release(self) -> None:
        """Undo :meth:`_configure`: stop the cycle thread, destroy the subscriptions,
        publishers and timers, drop the model. Idempotent."""
        self._deactivate()
        if self.worker is not None:
            self.worker.stop()
            self.worker = None
        owned, self._owned = self._owned, []
        for destroy, entity in reversed(owned):
            destroy(entity)
        if self.core is not None:
            self.core.forecaster.close()  # helper threads (short_history_parallel, model_split)
        self.core = None
        self._gc_monitor.remove()
        self._gc_freeze.release()  # the model's objects are collectable again

    def destroy_node(self) -> None:
        self._release()
        super().destroy_node()

    # --- inputs ------------------------------------------------------------------
    def _warn(self, kind: str, text: str) -> None:
        """Log a warning at most once per LOG_THROTTLE_S for each kind of problem (rclpy's
        own throttle is per call site, so every kind would share one window here)."""
        now = time.monotonic()
        if now - self._last_warned.get(kind, -math.inf) >= LOG_THROTTLE_S:
            self._last_warned[kind] = now
            self.get_logger().warning(text)

    def _on_track(self, raw: bytes) -> None:
        """One serialized Odometry, then every other one already queued (one executor
        wake-up per burst instead of one per message)."""
        if self.core is None:  # released (lifecycle cleanup) after the message was taken
            return
        with self._lock:
            rejected = int(not self._take_track(raw))
            rejected += sum(not self._take_track(queued) for queued in drain(self._tracks_sub))
            newest = self.core.newest_step_ns
        if rejected:
            self._warn("tracks", f"dropping track messages (counts by reason: {dict(self.core.dropped)})")
        if self.cycle_on_input and newest is not None and newest != self._last_t0:
            self.worker.request("input")

    def _take_track(self, raw: bytes) -> bool:
        try:
            odo = decode_odometry(raw)
        except DecodeError:
            self.core.drop("malformed")
            return False
        return self.core.on_track(odo.child_frame_id, odo.stamp_ns, odo.x, odo.y, odo.frame_id,
                                  received_s=time.monotonic())

    def _on_ego(self, raw: bytes) -> None:
        """The ego's serialized Odometry (and any queued behind it): its position orders
        which agents the model predicts when a cycle cannot take them all."""
        if self.core is None:
            return
        rejected = 0
        with self._lock:
            for message in (raw, *drain(self._ego_sub)):
                rejected += not self._take_ego(message)
        if rejected:
            self._warn("ego", f"dropping ego messages: header.frame_id must be '{self.frame_id}' and the position "
                              f"finite (counts by reason: {dict(self.core.dropped)})")

    def _take_ego(self, raw: bytes) -> bool:
        try:
            odo = decode_odometry(raw)
        except DecodeError:
            self.core.drop("malformed")
            return False
        return self.core.on_ego(odo.stamp_ns, odo.x, odo.y, odo.frame_id)

    def _on_centerlines(self, msg: MarkerArray) -> None:
        if self.core is None:
            return
        with self._lock:
            problems = apply_centerlines(self.core, msg)
        for problem in problems:
            self._warn("centerlines", problem)
        self.worker.request("lanes")  # index the new map on the cycle thread, before the next cycle

    # --- the cycle ---------------------------------------------------------------
    def _on_tick(self) -> None:
        """Timer (executor thread): hand the cycle to the worker. A tick that finds the
        previous tick's cycle still running (it overran the period) is skipped, never queued.
        Inactive (lifecycle): no cycle, nothing is published."""
        if not self._active or self.worker is None:
            return
        reasons, running_s = self.worker.running()
        if "timer" in reasons or running_s >= self.period_s:
            self.skipped_ticks += 1
            why = (f"running for {running_s * 1e3:.0f} ms > period {self.period_s * 1e3:.0f} ms"
                   if running_s >= self.period_s else f"the previous tick's, running for {running_s * 1e3:.0f} ms")
            self._warn("overrun", f"a cycle is still running ({why}): skipping a tick")
            return
        self.worker.request("timer")

    def _cycle(self, reasons: frozenset[str]) -> None:
        """One cycle (worker thread): which step to predict, under the input lock; the
        scene, the forward and publishing without it. Inactive (lifecycle): only a new lane
        map is indexed (ready for activation), no cycle runs."""
        with self._lock:
            stale = self.core.lanes_to_index()
        if stale is not None:  # outside the lock: inputs keep flowing while a big map is indexed
            version, lanes = stale
            lane_map = LaneMap(lanes)
            with self._lock:
                self.core.install_lane_map(version, lane_map)
        if reasons == {"lanes"} or not self._active:
            return
        start = time.perf_counter()
        now_ns = self.get_clock().now().nanoseconds
        wall = time.monotonic()
        with self._lock:
            prepared = self._plan(reasons, now_ns, wall)
        if prepared is False:
            return
        result = None if prepared is None else self.core.compute(prepared)
        self._publish(result, now_ns)
        elapsed = time.perf_counter() - start
        if result is not None:  # the whole cycle: its fixed part is the budget's too (prepare runs on this thread)
            self.core.observe_cycle(elapsed * 1e3, result.timings_ms)
        self._latencies.append(elapsed * 1e3)
        self._cycle_walls.append(time.monotonic())
        self.cycles += 1

    def _plan(self, reasons: frozenset[str], now_ns: int, wall: float) -> CycleInput | None | bool:
        """The prepared cycle, None for an empty result, False for no cycle now.

        Input: the newest step once complete (or settled), if at least INPUT_MIN_GAP
        periods after the last t0 (rate_hz caps the rate); not ready yet: look again when
        it will be. Timer: as ``PredictorCore.tick`` (also empty results, clock jumps),
        except that while input-triggered cycles are flowing it only takes a step they
        have not predicted (e.g. one that came while the clock lagged behind it), and that
        it does not predict the last step again while the next one is still arriving
        (with ``cycle_on_input``: the next is predicted once complete)."""
        core = self.core
        # stamps spread over one burst (per-object detection times): what came before the newest
        # stamp is part of the burst still arriving, not a complete step to predict
        if self.cycle_on_input and core.burst_continues:
            ready = core.ready_at_s(self.settle_s)
            if wall < ready:
                self.worker.request("input", at=ready)
                return False
        if "input" in reasons:
            t0 = core.prediction_time(now_ns, wall, self.settle_s)
            due = t0 is not None and (self._last_t0 is None or t0 >= self._last_t0 + INPUT_MIN_GAP * self.period_ns)
            if due:
                self._last_input_cycle_ns = now_ns
                self.input_cycles += 1
                return self._prepare(t0)
            ready = core.ready_at_s(self.settle_s)
            if ready > wall:  # the newest step is still arriving: look again when it is complete
                self.worker.request("input", at=ready)
        if "timer" not in reasons:
            return False
        t0 = core.next_t0(now_ns, wall, self.settle_s)
        since_input = None if self._last_input_cycle_ns is None else now_ns - self._last_input_cycle_ns
        if since_input is not None and 0 <= since_input < TIMER_QUIET * self.period_ns and self._soon_after_last(t0):
            # input-triggered cycles are flowing and have this step already (or, stamps spread by
            # a tracker of per-object detection times, one less than INPUT_MIN_GAP periods older)
            return False
        newest = core.newest_step_ns
        if self.cycle_on_input and t0 is not None and t0 == self._last_t0 and newest is not None and newest > t0:
            # the next step's burst is still arriving (on sim time every cycle is the timer's: a
            # step's /clock comes after its tracks): predict it once complete, not this one again
            self.worker.request("input", at=core.ready_at_s(self.settle_s))
            return False
        return None if t0 is None else self._prepare(t0)

    def _soon_after_last(self, t0: int | None) -> bool:
        """t0 is the last cycle's, or less than INPUT_MIN_GAP periods after it (never a
        clock jump back: that one is predicted)."""
        last = self._last_t0
        return t0 is not None and last is not None and last <= t0 < last + INPUT_MIN_GAP * self.period_ns

    def _prepare(self, t0: int) -> CycleInput:
        self._last_t0 = t0
        before = self.core.truncated_agents
        prepared = self.core.prepare(t0)
        self.last_truncated = self.core.truncated_agents - before
        self.last_selection = prepared.selection
        return prepared

    def _publish(self, result: CycleResult | None, now_ns: int) -> None:
        t = time.perf_counter()
        # Paths only while someone takes them (6 per agent: most of the encoding and publishing)
        with_paths = self.paths_pub.get_subscription_count() > 0
        paths, markers = encode_result(result, now_ns, self.step_ns, self.frame_id, with_paths=with_paths)
        serialized = time.perf_counter()
        with self._publish_lock:  # a deactivation waits for a cycle's whole output
            if not self._active:
                return
            self.markers_pub.publish(markers)
            for p in paths:
                self.paths_pub.publish(p)
        done = time.perf_counter()
        self.last_agents = 0 if result is None else result.model_agents
        self.last_short = 0 if result is None else result.short_history_agents
        self.last_cheap = 0 if result is None else result.cheap_agents
        self.last_reused = 0 if result is None else result.reused_agents
        if result is not None:
            self._last_timings = {**result.timings_ms, "serialize_ms": (serialized - t) * 1e3,
                                  "publish_ms": (done - serialized) * 1e3}

    def _publish_diagnostics(self) -> None:
        if self.core is None:
            return
        status = DiagnosticStatus(name=f"{NODE_NAME}: prediction cycle", hardware_id=NODE_NAME)
        lat = np.array(self._latencies) if self._latencies else np.zeros(1)
        walls = np.array(self._cycle_walls)
        rate = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 and walls[-1] > walls[0] else 0.0
        overrun = self.skipped_ticks > 0 and lat.max() > self.period_s * 1e3
        problems = []
        if overrun:
            problems.append("skipping ticks: cycles overrun")
        selection = self.last_selection
        cost = self.core.cost_per_agent_ms
        if self.last_truncated:
            if selection is not None and selection.limited_by == LIMIT_BUDGET:
                cap = (f"capped by cycle_budget_ms={self.core.cfg.cycle_budget_ms:g} "
                       f"(~{selection.fixed_ms or 0.0:.0f} ms fixed + ~{selection.cost_per_agent_ms or 0.0:.2f} "
                       f"ms an agent: {selection.limit} agents)")
            else:
                cap = f"capped at max_agents={self.core.cfg.max_agents}"
            order = "nearest the ego" if selection is not None and selection.ego_known else "most recently seen"
            left = (f"{self.last_reused} their recent model forecast (prev), {self.last_cheap} the constant-velocity "
                    "forecast (cv)")
            share = (" (half of its slots rotating through the others)" if self.core.cfg.reuse_max_age_s > 0 else "")
            problems.append(f"{cap}: {self.last_truncated} agents left out of the last cycle ({left}), the model "
                            f"predicted the {order}{share}")
        if self.core.dropped:
            problems.append("dropping bad input")
        if self.worker.errors:
            problems.append(f"{self.worker.errors} cycles failed (see the log)")
        status.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        if self.managed and not self._active:  # a lifecycle state, not a problem
            problems.insert(0, "inactive: outputs paused, inputs buffering")
        status.message = "; ".join(problems) or "ok"
        values = {
            **({"lifecycle_state": "active" if self._active else "inactive"} if self.managed else {}),
            "cycle_rate_hz": f"{rate:.2f}", "latency_ms_p50": f"{np.percentile(lat, 50):.2f}",
            "latency_ms_max": f"{lat.max():.2f}", "cycles": str(self.cycles), "input_cycles": str(self.input_cycles),
            "skipped_ticks": str(self.skipped_ticks), "failed_cycles": str(self.worker.errors),
            "warm_up_ms": f"{self.warm_up_ms:.1f}", "max_agents": str(self.core.cfg.max_agents),
            "capped_agents_last_cycle": str(self.last_truncated),
            "cheap_agents_last_cycle": str(self.last_cheap),
            "reused_agents_last_cycle": str(self.last_reused),
            "reuse_max_age_s": f"{self.core.cfg.reuse_max_age_s:g}",
            "reused_forecasts": str(self.core.reused_forecasts),
            "ego": "known" if selection is not None and selection.ego_known else "absent",
            "priority": selection.priority if selection is not None else PRIORITY_RECENT,
            "cycle_budget_ms": f"{self.core.cfg.cycle_budget_ms:g}",
            "cost_per_agent_ms": "n/a" if cost is None else f"{cost:.3f}",
            "cycle_fixed_ms": "n/a" if self.core.fixed_ms is None else f"{self.core.fixed_ms:.2f}",
            "tracks": str(len(self.core.buffer)), "lanes": str(self.core.num_lanes),
            "predicted_agents": str(self.last_agents), "evicted_tracks": str(self.core.buffer.evicted),
            "clock_resets": str(self.core.clock_resets), "settled_cycles": str(self.core.settled_cycles),
            "truncated_agents": str(self.core.truncated_agents),
            **self._routing_values(),
            **{k: f"{v:.2f}" for k, v in self._last_timings.items()},
            **{f"dropped_{k}": str(v) for k, v in sorted(self.core.dropped.items())},
        }
        gc_stats = self._gc_monitor.take()
        values.update({"gc_collections": "/".join(str(n) for n in gc_stats.collections),
                       "gc_pause_ms_max": f"{gc_stats.max_ms:.1f}", "gc_pause_generation": str(gc_stats.max_generation),
                       "gc_frozen_objects": str(self._gc_freeze.frozen_objects if self._gc_freeze.active else 0)})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)


    def _routing_values(self) -> dict[str, str]:
        """Diagnostics of short-history routing (history_routing.py)."""
        fc = self.core.forecaster
        if not isinstance(fc, RoutedForecaster):
            return {"short_history_below_steps": "0 (off)"}
        return {"short_history_below_steps": str(fc.below_steps),
                "short_history_agents_last_cycle": str(self.last_short),
                "short_history_forecasts": str(fc.short_total)}


class PredictorNode(_Predictor, Node):
    """The plain node (``managed:=false``, the default): reads its parameters, loads and
    warms the model, subscribes and publishes, all at construction. A bad parameter or
    model raises :class:`StartupError`."""

    def __init__(self, **kwargs) -> None:
        Node.__init__(self, NODE_NAME, **kwargs)
        self._init_predictor()
        self._configure(self._read_parameters())
        self._activate()


class ManagedPredictorNode(_Predictor, LifecycleNode):
    """The managed node (``managed:=true``): an rclpy lifecycle node that starts
    ``unconfigured``; ``~/change_state`` (``ros2 lifecycle set``) drives it:
    configure = read the parameters, load and warm the model, subscribe (inputs buffer);
    activate = publish; deactivate = stop publishing (inputs keep buffering);
    cleanup = free the model and the subscriptions; shutdown = release and let main() exit.
    A failing configure (bad parameter, missing model) logs one line and returns FAILURE:
    the node stays ``unconfigured`` and keeps answering."""

    managed = True

    def __init__(self, **kwargs) -> None:
        LifecycleNode.__init__(self, NODE_NAME, **kwargs)
        self._guard_change_state()
        self._init_predictor()
        try:  # declared now so that `ros2 param` lists them while unconfigured
            self._read_parameters()
        except StartupError:
            pass  # reported by configure, which declares and checks them again
        self.get_logger().info("managed node, unconfigured: configure (ros2 lifecycle set "
                               f"{self.get_fully_qualified_name()} configure) loads the model")

    def _guard_change_state(self) -> None:
        """This rclpy raises out of the executor, which ends the process, when ChangeState
        names by id a transition the current state does not have (ros2/rclpy#1209, fixed
        upstream by #1319): answer success=False then, as for an unknown label."""
        service = getattr(self, "_service_change_state", None)
        machine = getattr(self, "_state_machine", None)
        if service is None or machine is None:
            return
        change_state = service.callback

        def guarded(request: ChangeState.Request, response: ChangeState.Response) -> ChangeState.Response:
            transition = request.transition
            if not transition.label and transition.id not in {t[0] for t in machine.available_transitions}:
                self.get_logger().warning(f"change_state: no transition {transition.id} from state "
                                          f"'{machine.current_state[1]}'")
                response.success = False
                return response
            return change_state(request, response)

        service.callback = guarded

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure(self._read_parameters())
        except StartupError as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        except Exception as exc:  # a bug: say where, but the node stays up (unconfigured)
            self.get_logger().error(f"configure failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info("inactive: subscribed, inputs buffering; activate to publish")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_activate(state)  # enables the lifecycle publishers
        if ret == TransitionCallbackReturn.SUCCESS:
            self._activate()
            self.get_logger().info("active: publishing")
        return ret

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.get_logger().info("inactive: outputs paused, inputs buffering")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_cleanup(state)
        self._release()
        gc.collect()  # the model's tensors (and an ONNX session) go now, not at some later collection
        self.get_logger().info("unconfigured: model and subscriptions released")
        return ret

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        ret = super().on_shutdown(state)
        self._release()
        self.get_logger().info(f"shutting down (from {state.label})")
        if not self.finished.done():
            self.finished.set_result(state.label)
        return ret

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.get_logger().error(f"error in a transition from {state.label}: releasing, back to unconfigured")
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _create_output_publisher(self, msg_type, topic: str, qos: QoSProfile):
        return self.create_lifecycle_publisher(msg_type, topic, qos)

    def _destroy_output_publisher(self, publisher) -> None:
        self.destroy_lifecycle_publisher(publisher)


def managed_requested(context: Context | None = None) -> bool:
    """The ``managed`` parameter, before the node exists (it decides the node's class).

    Read by a probe node of the same name (and so the same remapped name and namespace):
    rcl resolves its overrides exactly as it will the real node's (``-p managed:=true``,
    ``-p eqdrive_predictor:managed:=true``, ``--params-file`` with ``/**`` keys), which a
    hand-written pre-parse of the arguments would not. The probe has no parameter or type
    description services, no rosout and no /clock subscription, and lives a few ms."""
    (p,) = (p for p in PARAMS if p.name == "managed")
    probe = Node(NODE_NAME, context=context, enable_rosout=False, start_parameter_services=False,
                 parameter_overrides=[Parameter("start_type_description_service", value=False),
                                      Parameter("use_sim_time", value=False)])
    try:
        return bool(probe.declare_parameter(p.name, p.default, descriptor(p)).value)
    except Exception as exc:
        raise StartupError(f"parameter {p.name}: {exc}") from None
    finally:
        probe.destroy_node()


def _spin_predictor(node: "PredictorNode | ManagedPredictorNode", executor: Executor) -> None:
    """Spin until SIGINT or, for the managed node, the lifecycle shutdown (then a little
    longer, so the ChangeState reply gets out). Not ``spin_until_future_complete`` on a
    future that never completes: it adds a done-callback to it on every wake-up (the plain
    node's memory grew 0.3 MB a minute that way)."""
    executor.add_node(node)
    while rclpy.ok() and not node.finished.done():
        executor.spin_once(timeout_sec=SPIN_SLICE_S)
    deadline = time.monotonic() + SHUTDOWN_LINGER_S
    while node.finished.done() and rclpy.ok() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=SPIN_SLICE_S / 5)


def main(args: list[str] | None = None) -> int:
    """Entry point of the ``predictor`` executable. Exit 0 on SIGINT and after the lifecycle
    shutdown transition (``managed:=true``), 1 on start-up errors."""
    return run_executable(NODE_NAME, lambda: ManagedPredictorNode() if managed_requested() else PredictorNode(),
                          _spin_predictor, args)


def executable() -> NoReturn:
    """The installed ``predictor``: :func:`main`, then the quick exit (``exit_process``)."""
    exit_process(main())


if __name__ == "__main__":
    executable()
