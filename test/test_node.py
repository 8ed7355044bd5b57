"""The predictor node over real DDS on localhost, started through its executable."""

from __future__ import annotations

import math
import signal
from contextlib import contextmanager
from typing import Iterator
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import Marker, MarkerArray

from eqdrive_ros.client import decode_predictions
from ros_harness import PREDICTOR, NodeProcess, RosHarness

NS = 1_000_000_000
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
TOPIC = "/eqdrive_predictor"
START_TIMEOUT = 30.0


class Client:
    """Test-side publishers/subscribers for one node under test."""

    def __init__(self, harness: RosHarness, prefix: str = TOPIC, predictions_topic: str | None = None):
        n = harness.node
        self.h = harness
        self.tracks = n.create_publisher(Odometry, f"{prefix}/input/tracks", RELIABLE)
        self.lanes = n.create_publisher(MarkerArray, f"{prefix}/input/centerlines", LATCHED)
        self.ego = n.create_publisher(Odometry, f"{prefix}/input/ego", RELIABLE)
        self.predictions: list[MarkerArray] = []
        self.paths: list[PathMsg] = []
        self.diagnostics: list[DiagnosticArray] = []
        n.create_subscription(MarkerArray, predictions_topic or f"{prefix}/output/predictions", self.predictions.append, 10)
        n.create_subscription(PathMsg, f"{prefix}/output/paths", self.paths.append, 1000)
        n.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)

    def wait_connected(self) -> None:
        ok = self.h.spin_until(lambda: self.tracks.get_subscription_count() > 0 and self.lanes.get_subscription_count() > 0
                               and len(self.predictions) > 0, START_TIMEOUT)
        assert ok, "node did not come up (no subscription / no empty prediction)"

    def send(self, track_id: str, t_ns: int, x: float, y: float, frame: str = "map") -> None:
        m = Odometry()
        m.header.frame_id = frame
        m.header.stamp = Time(sec=t_ns // NS, nanosec=t_ns % NS)
        m.child_frame_id = track_id
        m.pose.pose.position.x = x
        m.pose.pose.position.y = y
        m.pose.pose.orientation.w = 1.0
        self.tracks.publish(m)

    def send_ego(self, t_ns: int, x: float, y: float, frame: str = "map") -> None:
        m = Odometry()
        m.header.frame_id = frame
        m.header.stamp = Time(sec=t_ns // NS, nanosec=t_ns % NS)
        m.child_frame_id = "base_link"
        m.pose.pose.position.x = x
        m.pose.pose.position.y = y
        m.pose.pose.orientation.w = 1.0
        self.ego.publish(m)

    def send_lanes(self, lanes: dict[int, list[tuple[float, float]]], frame: str = "map") -> None:
        arr = MarkerArray()
        clear = Marker(action=Marker.DELETEALL)
        arr.markers.append(clear)
        for lane_id, pts in lanes.items():
            m = Marker(ns="lanes", id=lane_id, type=Marker.LINE_STRIP, action=Marker.ADD)
            m.header.frame_id = frame
            m.points = [Point(x=float(x), y=float(y)) for x, y in pts]
            arr.markers.append(m)
        self.lanes.publish(arr)

    def send_history(self, now_ns: int, cars: dict[str, tuple[float, float, float, float]], steps: int = 20) -> int:
        """Each car (x0, y0, vx, vy) observed at 10 Hz up to now; returns the last stamp."""
        for k in range(steps):
            t = now_ns - (steps - 1 - k) * NS // 10
            for tid, (x0, y0, vx, vy) in cars.items():
                dt = (k - steps + 1) * 0.1
                self.send(tid, t, x0 + vx * dt, y0 + vy * dt)
        return now_ns

    def prediction_with(self, ids: set[str], after: int, stamp: int | None = None) -> MarkerArray | None:
        """The newest prediction since index ``after`` of exactly ``ids`` (at ``stamp``)."""
        for msg in reversed(self.predictions[after:]):
            got = {m.ns for m in msg.markers[1:]}
            if got == ids and (stamp is None or decode_predictions(msg).stamp_ns == stamp):
                return msg
        return None

    def last_diagnostics(self) -> dict[str, str]:
        if not self.diagnostics:
            return {}
        return {kv.key: kv.value for kv in self.diagnostics[-1].status[0].values}


@contextmanager
def node_in_namespace(ns: str, tiny_model: Path, log: Path, *params: str) -> Iterator[tuple[NodeProcess, Client]]:
    """A predictor started under ``/ns`` with the tiny model and ``params`` (-p NAME:=VALUE),
    and a client for it; both stopped afterwards."""
    args = [a for p in params for a in ("-p", p)]
    proc = NodeProcess("-p", f"model_path:={tiny_model}", *args, "-r", f"__ns:=/{ns}", log=log)
    harness = RosHarness(f"eqdrive_test_{ns}")
    try:
        yield proc, Client(harness, prefix=f"/{ns}{TOPIC}")
    finally:
        harness.close()
        proc.stop()


@pytest.fixture(scope="module")
def running(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory):
    log = tmp_path_factory.mktemp("node") / "node.log"
    proc = NodeProcess("-p", f"model_path:={tiny_model}", "-p", "max_tracks:=300", log=log)
    harness = RosHarness("eqdrive_test_client")
    client = Client(harness)
    try:
        client.wait_connected()
        yield proc, client
    finally:
        harness.close()
        proc.stop()


def _now_ns() -> int:
    return time.time_ns()


def test_executable_is_in_the_ament_lib_dir() -> None:
    assert PREDICTOR.exists(), "pip/dev install must provide <prefix>/lib/eqdrive_ros/predictor"


def test_empty_result_when_no_agents(running) -> None:
    _, client = running
    # Before any track arrived the node already published, every cycle: DELETEALL only.
    first = client.predictions[0]
    assert len(first.markers) == 1 and first.markers[0].action == Marker.DELETEALL
    assert decode_predictions(first).track_ids == []


def test_predicts_straight_car_ahead_with_ranked_modes(running) -> None:
    _, client = running
    client.send_lanes({1: [(900.0, 500.0), (1300.0, 500.0)]})
    before = len(client.predictions)
    n_paths_before = len(client.paths)
    now = _now_ns()
    t0 = client.send_history(now, {"car": (1000.0, 500.0, 10.0, 0.0), "parked": (1010.0, 496.0, 0.0, 0.0)})
    # Cycles may predict the earlier steps of the history too, as their bursts complete.
    assert client.h.spin_until(lambda: client.prediction_with({"car", "parked"}, before, t0) is not None, 10.0)
    msg = client.prediction_with({"car", "parked"}, before, t0)
    pred = decode_predictions(msg)
    assert pred.frame_id == "map" and pred.stamp_ns == t0
    assert pred.xy.shape == (2, 6, 31, 2)
    np.testing.assert_allclose(pred.probs.sum(1), 1.0, atol=1e-3)  # texts carry 4 decimals
    assert np.all(np.diff(pred.probs, axis=1) <= 1e-9), "ranks must be by descending probability"
    car = pred.track_ids.index("car")
    np.testing.assert_allclose(pred.xy[car, :, 0], [[1000.0, 500.0]] * 6, atol=1e-6)  # poses[0] = current
    ahead = pred.xy[car, :, -1, 0] - 1000.0
    assert np.all(ahead > 10.0), f"a car at 10 m/s must be predicted ahead of itself, got {ahead}"
    assert np.all(np.abs(pred.xy[car, :, -1, 1] - 500.0) < 15.0)
    for m in msg.markers[1:]:
        assert m.header.frame_id == "map" and m.type == Marker.LINE_STRIP and 0 <= m.id < 6
        assert 0.0 < m.color.a <= 1.0
    # The Paths of that cycle: 12 of them, 31 poses, stamped t0 + 0.1 k, yaw along the path.
    assert client.h.spin_until(lambda: sum(1 for p in client.paths[n_paths_before:]
                                            if p.header.stamp.sec * NS + p.header.stamp.nanosec == t0) >= 12, 5.0)
    paths = [p for p in client.paths[n_paths_before:] if p.header.stamp.sec * NS + p.header.stamp.nanosec == t0][:12]
    for p in paths:
        assert p.header.frame_id == "map" and len(p.poses) == 31
        for k in (0, 1, 30):
            st = p.poses[k].header.stamp
            assert st.sec * NS + st.nanosec == t0 + k * NS // 10
            assert p.poses[k].header.frame_id == "map"
    car_paths = paths[car * 6 : car * 6 + 6]
    for h, p in enumerate(car_paths):
        np.testing.assert_allclose([p.poses[30].pose.position.x, p.poses[30].pose.position.y], pred.xy[car, h, 30], atol=1e-6)
        q = p.poses[10].pose.orientation
        yaw = 2 * math.atan2(q.z, q.w)
        d = pred.xy[car, h, 11] - pred.xy[car, h, 10]
        assert abs(math.remainder(yaw - math.atan2(d[1], d[0]), 2 * math.pi)) < 1e-6


def test_bad_input_is_dropped_counted_and_harmless(running) -> None:
    proc, client = running
    now = _now_ns()
    client.send_history(now, {"good": (2000.0, 0.0, 5.0, 0.0)})
    client.send("good", now, 2000.0, 0.0)  # duplicate stamp
    client.send("good", now - NS // 20, 1999.0, 0.0)  # out of order
    client.send("good", now + NS // 20, float("nan"), 0.0)
    client.send("good", now + NS // 20, 0.0, float("inf"))
    client.send("", now, 1.0, 1.0)
    client.send("elsewhere", now, 1.0, 1.0, frame="odom")
    client.tracks.publish(b"\x00\x01\x00\x00not an odometry")  # raw bytes: a malformed message
    client.send_lanes({7: [(0.0, 0.0)], 8: [(float("nan"), 0.0), (1.0, float("nan"))], 9: [(0.0, 0.0), (50.0, 0.0)]})
    want = {"dropped_duplicate": 1, "dropped_out_of_order": 1, "dropped_non_finite": 2,
            "dropped_empty_id": 1, "dropped_wrong_frame": 1, "dropped_bad_centerline": 2, "dropped_malformed": 1}

    def counted() -> bool:
        d = client.last_diagnostics()
        return all(int(d.get(k, 0)) >= v for k, v in want.items())

    assert client.h.spin_until(counted, 8.0), client.last_diagnostics()
    assert proc.alive()
    # Seven track messages were dropped within a second: logged, but throttled (one line per 5 s).
    assert 1 <= proc.output().count("dropping track messages") <= 2, proc.output()
    # The good track is still predicted and its buffer was not poisoned by the NaNs.
    before = len(client.predictions)
    assert client.h.spin_until(lambda: any("good" in {m.ns for m in p.markers} for p in client.predictions[before:]), 5.0)
    pred = decode_predictions(next(p for p in client.predictions[before:] if "good" in {m.ns for m in p.markers}))
    assert np.isfinite(pred.xy).all()
    assert int(client.last_diagnostics()["lanes"]) == 1


def test_flood_of_track_ids_keeps_memory_bounded(running) -> None:
    proc, client = running
    now = _now_ns()
    for i in range(10_000):
        client.send(f"flood-{i}", now, 5000.0 + i, 0.0)
        if i % 500 == 0:
            client.h.executor.spin_once(timeout_sec=0)
    assert client.h.spin_until(lambda: int(client.last_diagnostics().get("evicted_tracks", 0)) > 0, 10.0)
    client.h.spin_for(1.5)
    d = client.last_diagnostics()
    assert int(d["tracks"]) <= 300  # max_tracks
    assert proc.alive()
    assert d["cycles"] and int(d["cycles"]) > 0


def test_remapping_and_params_file(tiny_model: Path, tmp_path: Path) -> None:
    params = tmp_path / "p.yaml"
    params.write_text(f"/**/eqdrive_predictor:\n  ros__parameters:\n    frame_id: odom\n    rate_hz: 5.0\n"
                      f"    model_path: {tiny_model}\n")
    proc = NodeProcess("--params-file", str(params), "-r", "__ns:=/remap_test",
                       "-r", f"/remap_test{TOPIC}/output/predictions:=/remapped/preds", log=tmp_path / "n.log")
    harness = RosHarness("eqdrive_test_remap")
    try:
        client = Client(harness, prefix=f"/remap_test{TOPIC}", predictions_topic="/remapped/preds")
        client.wait_connected()
        now = _now_ns()
        for k in range(20):
            client.send("r", now - (19 - k) * NS // 10, 3.0 * k, 0.0, frame="odom")
        before = len(client.predictions)
        assert harness.spin_until(lambda: client.prediction_with({"r"}, before) is not None, 10.0), proc.output()
        assert client.prediction_with({"r"}, before).markers[1].header.frame_id == "odom"
    finally:
        harness.close()
        code, _ = proc.stop()
    assert code == 0


@pytest.mark.parametrize(
    "args, expect",
    [
        (["-p", "rate_hz:=500.0"], "rate_hz"),
        (["-p", "track_timeout_s:=-1.0"], "track_timeout_s"),  # out of range: no hint on how to write a double
        (["-p", "model_path:=/nonexistent/model.pt"], "cannot load the model"),
        (["-p", "history_steps:=30"], "history_steps"),
        (["-p", "cycle_budget_ms:=60"], "write a decimal number, e.g. cycle_budget_ms:=60.0"),  # an integer to ROS
    ],
)
def test_invalid_start_up_is_a_clear_error(args: list[str], expect: str, tiny_model: Path, tmp_path: Path) -> None:
    if expect != "cannot load the model":
        args = args + ["-p", f"model_path:={tiny_model}"]
    proc = subprocess.run([str(PREDICTOR), "--ros-args", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert expect in proc.stderr + proc.stdout
    assert "Traceback" not in proc.stderr
    if expect == "track_timeout_s":
        assert "write a decimal number" not in proc.stderr + proc.stdout


def test_corrupt_model_file_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    proc = subprocess.run([str(PREDICTOR), "--ros-args", "-p", f"model_path:={bad}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "cannot load the model" in proc.stderr and "Traceback" not in proc.stderr


def test_sigint_shuts_down_cleanly_within_2s(tiny_model: Path, tmp_path: Path) -> None:
    proc = NodeProcess("-p", f"model_path:={tiny_model}", "-r", "__ns:=/sigint_test", log=tmp_path / "s.log")
    harness = RosHarness("eqdrive_test_sigint")
    try:
        client = Client(harness, prefix=f"/sigint_test{TOPIC}")
        client.wait_connected()
    finally:
        harness.close()
    code, seconds = proc.stop(signal.SIGINT)
    assert code == 0, proc.output()
    assert seconds < 2.0


def test_sim_time_and_clock_jump_back(tiny_model: Path, tmp_path: Path) -> None:
    """use_sim_time: stamps follow /clock; a jump back (bag loop) clears the buffers."""
    from rosgraph_msgs.msg import Clock

    proc = NodeProcess("-p", f"model_path:={tiny_model}", "-p", "use_sim_time:=true", "-r", "__ns:=/simtime",
                       log=tmp_path / "sim.log")
    harness = RosHarness("eqdrive_test_simtime")
    try:
        client = Client(harness, prefix=f"/simtime{TOPIC}")
        clock = harness.node.create_publisher(Clock, "/clock", 10)
        sim = 1000 * NS

        def run_clock(base_ns: int, steps: range) -> None:
            """Publish /clock at base + 0.1 s·k for k in steps, letting the node tick."""
            for k in steps:
                t_ns = base_ns + k * NS // 10
                clock.publish(Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS)))
                harness.spin_for(0.03)

        assert harness.spin_until(lambda: client.tracks.get_subscription_count() > 0, START_TIMEOUT), proc.output()
        run_clock(sim, range(25))
        t0 = client.send_history(sim + 24 * NS // 10, {"s": (0.0, 0.0, 4.0, 0.0)})
        run_clock(sim, range(25, 60))
        pred = client.prediction_with({"s"}, 0, t0)
        assert pred is not None, proc.output()
        assert decode_predictions(pred).stamp_ns == t0
        # Jump back by 500 s: the old track must disappear, new ones be accepted at once.
        before = len(client.predictions)
        back = sim - 500 * NS
        run_clock(back, range(10))
        t1 = client.send_history(back + 30 * NS // 10, {"fresh": (0.0, 50.0, 3.0, 0.0)})
        run_clock(back, range(10, 50))
        got = [decode_predictions(p) for p in client.predictions[before:]]
        assert any(g.track_ids == ["fresh"] and g.stamp_ns == t1 for g in got), [g.track_ids for g in got]
        assert not any("s" in g.track_ids for g in got[-5:])
    finally:
        harness.close()
        code, _ = proc.stop()
    assert code == 0


def test_in_process_node_declares_described_ranged_parameters_and_skips_ticks_on_overrun(tiny_model: Path) -> None:
    """PredictorNode in this process: every parameter carries its description and range,
    and a timer cycle that takes longer than the period skips the next tick (never queues);
    the cycle runs on its own thread, so the executor stays free meanwhile."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from eqdrive_ros.core.params import PARAMS
    from eqdrive_ros.ros.node import PredictorNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = PredictorNode(context=context, parameter_overrides=[
        Parameter("model_path", value=str(tiny_model)), Parameter("rate_hz", value=20.0)])
    try:
        descriptors = {p.name: d for p, d in zip(PARAMS, node.describe_parameters([p.name for p in PARAMS]))}
        for p in PARAMS:
            d = descriptors[p.name]
            assert d.description == p.description and d.read_only
            if p.low is not None:
                (rng,) = d.floating_point_range or d.integer_range
                assert (rng.from_value, rng.to_value) == (p.low, p.high), p.name

        real_next_t0 = node.core.next_t0
        threads = set()

        def slow_next_t0(*args, **kwargs):  # 80 ms cycles against a 50 ms period
            threads.add(threading.get_ident())
            time.sleep(0.08)
            return real_next_t0(*args, **kwargs)

        node.core.next_t0 = slow_next_t0
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert node.skipped_ticks >= 5  # about every other tick
        assert node.cycles <= 2.0 / 0.08 + 1  # cycles never pile up behind each other
        assert threads and threading.get_ident() not in threads  # cycles ran off the executor thread
        executor.shutdown()
        node.core.next_t0 = real_next_t0
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_timer_does_not_repeat_the_last_step_while_the_next_is_arriving(tiny_model: Path) -> None:
    """A timer tick that comes while the next step's burst is incomplete (on sim time each
    step's /clock comes right after its tracks) predicts nothing, and the next step is
    predicted once complete; with nothing arriving the timer repeats the last step."""
    import rclpy
    from rclpy.parameter import Parameter

    from eqdrive_ros.ros.node import PredictorNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = PredictorNode(context=context, parameter_overrides=[Parameter("model_path", value=str(tiny_model))])
    try:
        node.timer.cancel()  # the test calls the planning step itself, and records what it asks the worker
        requests: list[tuple[str, float | None]] = []
        node.worker.request = lambda reason, at=None: requests.append((reason, at))
        step, t0 = NS // 10, 1_000 * NS
        cars = ("a", "b", "c")
        for k in range(20):
            for car in cars:
                node.core.on_track(car, t0 + k * step, k * 1.0, 0.0, "map", received_s=time.monotonic())
        last = t0 + 19 * step
        wall = time.monotonic() + 1.0  # the burst is long complete
        assert node._plan(frozenset({"timer"}), last, wall).t0_ns == last
        node.core.on_track("a", last + step, 20.0, 0.0, "map", received_s=time.monotonic())  # b, c still to come
        now = time.monotonic()
        assert node._plan(frozenset({"timer"}), last + step, now) is False
        assert requests == [("input", pytest.approx(now + node.settle_s, abs=0.05))]
        for car in cars[1:]:
            node.core.on_track(car, last + step, 20.0, 0.0, "map", received_s=time.monotonic())
        later = time.monotonic() + 1.0
        assert node._plan(frozenset({"input"}), last + step, later).t0_ns == last + step
        # input stopped: after TIMER_QUIET periods the timer repeats the last step
        assert node._plan(frozenset({"timer"}), last + 3 * step, later + 1.0).t0_ns == last + step
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_timer_stands_by_for_a_newer_stamp_within_a_step_while_input_cycles_flow(tiny_model: Path) -> None:
    """Objects stamped at their own detection times: while input-triggered cycles flow, a
    timer tick whose newest stamp is less than INPUT_MIN_GAP periods after the last cycle's
    t0 predicts nothing (it had doubled the rate: 12 cycles a second at 10 Hz); one a step
    later is predicted, and so is the same t0 once the input has stopped (TIMER_QUIET)."""
    import rclpy
    from rclpy.parameter import Parameter

    from eqdrive_ros.ros.node import INPUT_MIN_GAP, PredictorNode

    context = rclpy.Context()
    rclpy.init(context=context)
    node = PredictorNode(context=context, parameter_overrides=[Parameter("model_path", value=str(tiny_model))])
    try:
        node.timer.cancel()
        node.worker.request = lambda reason, at=None: None
        step, t0 = NS // 10, 1_000 * NS
        for k in range(20):
            for i, car in enumerate(("a", "b", "c")):  # stamps 0, 30, 60 ms into each step
                node.core.on_track(car, t0 + k * step + i * 30_000_000, k * 1.0, 3.0 * i, "map", received_s=0.0)
        last = t0 + 19 * step + 60_000_000
        wall = time.monotonic() + 1.0  # every burst long over
        assert node._plan(frozenset({"input"}), last, wall).t0_ns == last
        node.core.on_track("a", last + 40_000_000, 20.0, 0.0, "map", received_s=0.0)  # 0.4 periods on
        assert node._plan(frozenset({"timer"}), last + 40_000_000, wall) is False
        assert 0.4 < INPUT_MIN_GAP
        node.core.on_track("b", last + step, 20.0, 3.0, "map", received_s=0.0)
        assert node._plan(frozenset({"timer"}), last + step, wall).t0_ns == last + step
        # the next sweep's burst (stamps 0, 30, 60 ms into the step) still arriving: a timer tick
        # inside it predicts nothing (not the part that came) and asks for the input cycle
        node.core.on_track("c", last + step + 20_000_000, 20.0, 6.0, "map", received_s=0.0)
        node._last_input_cycle_ns = last + step + 20_000_000  # input cycles flowing (as if it had taken that)
        start = last + 2 * step  # the next sweep: its objects stamped 0, 30, 60 ms on
        now = time.monotonic()
        requests: list[tuple[str, float | None]] = []
        node.worker.request = lambda reason, at=None: requests.append((reason, at))
        for i, car in enumerate(("a", "b")):  # "c" still to come
            node.core.on_track(car, start + i * 30_000_000, 30.0, 3.0 * i, "map", received_s=now + 1e-3 * i)
        assert node.core.burst_continues and start >= last + step + INPUT_MIN_GAP * step  # not "soon"
        assert node._plan(frozenset({"timer"}), start + 30_000_000, now + 2e-3) is False
        assert node._plan(frozenset({"input"}), start + 30_000_000, now + 2e-3) is False  # not the part either
        assert requests and {r for r, _ in requests} == {"input"}
        node.core.on_track("c", start + 60_000_000, 30.0, 6.0, "map", received_s=now + 2e-3)
        assert node._plan(frozenset({"input"}), start + 60_000_000, now + 1.0).t0_ns == start + 60_000_000
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_shipped_params_file_and_latched_lanes_for_a_late_node(tiny_model: Path, tmp_path: Path) -> None:
    """Lanes published before the node starts reach it (transient_local), and the node
    starts with the shipped config/predictor.yaml."""
    h = RosHarness("eqdrive_test_latched")
    client = Client(h)
    client.send_lanes({1: [(0.0, 0.0), (50.0, 0.0)], 2: [(0.0, 4.0), (50.0, 4.0)]})
    params = Path(__file__).resolve().parents[1] / "config" / "predictor.yaml"
    proc = NodeProcess("--params-file", str(params), "-p", f"model_path:={tiny_model}", log=tmp_path / "node.log")
    try:
        client.wait_connected()
        assert h.spin_until(lambda: client.last_diagnostics().get("lanes") == "2", 10.0), proc.output()
    finally:
        proc.stop()
        h.close()


def test_more_agents_than_max_agents_are_capped_and_said_so(tiny_model: Path, tmp_path: Path) -> None:
    with node_in_namespace("capped", tiny_model, tmp_path / "capped.log", "max_agents:=2",
                           "reuse_max_age_s:=0.0") as (_, client):
        client.wait_connected()
        t0 = client.send_history(_now_ns(), {f"car{i}": (100.0 * i, 0.0, 5.0, 0.0) for i in range(4)})
        assert client.h.spin_until(lambda: any(decode_predictions(p).stamp_ns == t0 for p in client.predictions),
                                   10.0)
        pred = next(decode_predictions(p) for p in client.predictions if decode_predictions(p).stamp_ns == t0)
        assert len(pred.track_ids) == 4  # every agent is in the output ...
        assert pred.kinds == ["model", "model", "cv", "cv"]  # ... the model took the 2 most recently seen
        assert pred.track_ids[:2] == ["car2", "car3"]

        def said() -> bool:
            return bool(client.diagnostics) and "capped at max_agents=2" in client.diagnostics[-1].status[0].message

        assert client.h.spin_until(said, 5.0), client.last_diagnostics()
        assert client.last_diagnostics()["capped_agents_last_cycle"] == "2"


def _six_cars_beside_an_ego(client: "Client", proc: NodeProcess, cars: dict, bad_egos: bool = False,
                            steps: int = 20):
    """2 s of ``cars`` (id -> x0, y0, vx, vy at t0) and an ego beside car0 published with
    every step (``bad_egos``: a few in the wrong frame and non-finite too, best effort);
    returns the node's predictions message of t0 (the last step)."""
    assert client.h.spin_until(lambda: client.ego.get_subscription_count() > 0, START_TIMEOUT)
    now = _now_ns()
    for k in range(steps):
        t = now - (steps - 1 - k) * NS // 10
        client.send_ego(t, -10.0, 0.0)
        if bad_egos and k in (5, 10, 15):
            client.send_ego(t, 400.0, 0.0, frame="odom")  # wrong frame: dropped, counted
            client.send_ego(t, math.nan, 0.0)  # non-finite: dropped, counted
        for tid, (x0, y0, vx, vy) in cars.items():
            dt = (k - steps + 1) * 0.1
            client.send(tid, t, x0 + vx * dt, y0 + vy * dt)
        client.h.spin_for(0.02)

    def at_t0() -> list:
        return [m for m in client.predictions if decode_predictions(m).stamp_ns == now]

    if not client.h.spin_until(lambda: bool(at_t0()), 10.0):
        got = [(decode_predictions(m).stamp_ns - now) / 1e6 for m in client.predictions]
        raise AssertionError(f"no prediction stamped t0; stamps received (ms after t0): {got}\n{proc.output()}")
    return at_t0()[-1]


def test_agents_nearest_the_ego_are_predicted_by_the_model(tiny_model: Path, tmp_path: Path) -> None:
    """max_agents 3, 6 agents, no rotation (reuse_max_age_s 0): the 3 nearest a published
    ego get the model's forecast, the other 3 (the most recently seen, which the model would
    take without an ego) arrive with the constant-velocity forecast, marked "cv" in the
    marker text."""
    with node_in_namespace("ego", tiny_model, tmp_path / "ego.log", "max_agents:=3",
                           "reuse_max_age_s:=0.0") as (proc, client):
        client.wait_connected()
        cars = {f"car{i}": (60.0 * i, 0.0, 5.0, 0.0) for i in range(6)}  # car5 reports last each step
        msg = _six_cars_beside_an_ego(client, proc, cars, bad_egos=True)
        pred = decode_predictions(msg)
        kinds = dict(zip(pred.track_ids, pred.kinds))
        assert {t for t, k in kinds.items() if k == "model"} == {"car0", "car1", "car2"}, kinds
        assert {t for t, k in kinds.items() if k == "cv"} == {"car3", "car4", "car5"}, kinds
        texts = {(m.ns, m.id): m.text for m in msg.markers[1:]}
        assert texts[("car4", 0)] == "1.000000 cv" and texts[("car4", 3)] == "0.000000 cv"
        assert not texts[("car0", 0)].endswith("cv") and float(texts[("car0", 0)]) > 0
        i = pred.track_ids.index("car5")  # constant velocity: 5 m/s along x, 0.5 m a step
        np.testing.assert_allclose(pred.xy[i, :, 10] - pred.xy[i, :, 0], np.tile([5.0, 0.0], (6, 1)), atol=1e-6)
        np.testing.assert_array_equal(pred.probs[i], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0])

        def reported() -> bool:
            d = client.last_diagnostics()
            return (d.get("ego") == "known" and d.get("cheap_agents_last_cycle") == "3"
                    and "dropped_wrong_frame" in d and "dropped_non_finite" in d)

        assert client.h.spin_until(reported, 5.0), client.last_diagnostics()
        d = client.last_diagnostics()
        assert d["priority"] == "ego distance" and d["predicted_agents"] == "3"
        assert d["cycle_budget_ms"] == "60"  # the default
        assert d["cost_per_agent_ms"] == "n/a"  # 3 agents a cycle: below the budget's floor, no estimate from them
        assert float(d["cycle_fixed_ms"]) > 0  # but every whole cycle (its track window, output) is measured
        assert int(d["gc_frozen_objects"]) > 10_000  # gc_freeze (default): torch, rclpy, the model
        assert len(d["gc_collections"].split("/")) == 3 and float(d["gc_pause_ms_max"]) >= 0
        assert int(d["dropped_wrong_frame"]) >= 1 and int(d["dropped_non_finite"]) >= 1
        status = client.diagnostics[-1].status[0]
        assert status.level == DiagnosticStatus.WARN and "constant-velocity" in status.message
        assert "nearest the ego" in status.message
        assert proc.alive()


def test_over_the_cap_the_slots_rotate_and_left_out_agents_get_their_recent_forecast(
        tiny_model: Path, tmp_path: Path) -> None:
    """The default (reuse_max_age_s 2.0), max_agents 3, 6 agents and an ego beside car0:
    2 slots stay with the nearest (car0, car1), the third rotates through the others, and
    an agent left out of a cycle gets its model forecast of a recent cycle, re-based to t0
    and marked "prev" in the marker text; /diagnostics counts them."""
    with node_in_namespace("rotate", tiny_model, tmp_path / "rotate.log", "max_agents:=3") as (proc, client):
        client.wait_connected()
        cars = {f"car{i}": (60.0 * i, 0.0, 5.0, 0.0) for i in range(6)}
        msg = _six_cars_beside_an_ego(client, proc, cars)
        pred = decode_predictions(msg)
        kinds = dict(zip(pred.track_ids, pred.kinds))
        assert kinds["car0"] == kinds["car1"] == "model", kinds
        others = [kinds[f"car{i}"] for i in range(2, 6)]
        assert others.count("model") == 1 and set(others) <= {"model", "prev", "cv"}, kinds
        assert "prev" in others, kinds  # the rotation has come round by the last of 20 steps
        reused = next(tid for tid, k in kinds.items() if k == "prev")
        texts = {(m.ns, m.id): m.text for m in msg.markers[1:]}
        assert texts[(reused, 0)].endswith(" prev") and float(texts[(reused, 0)].split()[0]) > 0
        i = pred.track_ids.index(reused)
        x_now = cars[reused][0]  # where the agent is at t0: every mode starts there
        np.testing.assert_allclose(pred.xy[i, :, 0], np.tile([x_now, 0.0], (6, 1)), atol=1e-3)
        assert np.isclose(pred.probs[i].sum(), 1.0, atol=1e-4)

        def reported() -> bool:
            d = client.last_diagnostics()
            return int(d.get("reused_forecasts", "0")) > 0 and d.get("ego") == "known"

        assert client.h.spin_until(reported, 5.0), client.last_diagnostics()
        d = client.last_diagnostics()
        assert d["reuse_max_age_s"] == "2" and int(d["reused_agents_last_cycle"]) >= 1
        assert "recent model forecast (prev)" in client.diagnostics[-1].status[0].message
        assert proc.alive()
