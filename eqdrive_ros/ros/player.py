"""Play a scene bag into a predictor over DDS and record what it publishes.

Real rclpy publishers send the bag's raw CDR bytes (no per-message Python objects) on
their own topics with the QoS the bag offers, paced by bag time (``rate`` × real time),
and /clock from the bag, so a predictor with ``use_sim_time:=true`` runs on bag time.
With ``lockstep`` the bag time advances instead as soon as the predictor has answered
each step that had tracks (a prediction stamped at or after it): as fast as the node
goes, and every step predicted on its complete burst whatever the machine's speed, so
the recording scores like the offline replay.
The predictor is either already running or spawned here (``spawn``). Its
``~/output/predictions`` (and optionally ``~/output/paths``) are recorded into an MCAP,
stamped with the bag time at which they arrived.
"""

from __future__ import annotations

import logging
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import rclpy
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from tqdm import tqdm
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import SceneBag
from eqdrive_ros.bags.topics import CENTERLINES, CLOCK, INPUT_TOPICS, PATHS, PREDICTIONS, QOS, SCENE_INFO, TRACKS
from eqdrive_ros.bags.writer import BagWriter
from eqdrive_ros.ros.encoders import encode_clock

LOG = logging.getLogger(__name__)
RECORD_DEPTH = 10_000
MSG_CLASSES = {CLOCK: Clock, SCENE_INFO: String, CENTERLINES: MarkerArray, TRACKS: Odometry,
               PREDICTIONS: MarkerArray, PATHS: PathMsg}


@dataclass(frozen=True)
class PlayConfig:
    rate: float = 1.0  # bag seconds per wall second
    discovery_timeout_s: float = 30.0  # wait this long for the predictor to subscribe
    tail_s: float = 1.0  # bag-time seconds of /clock after the last message (last cycles)
    drain_s: float = 1.0  # wall seconds to wait for the last outputs
    # Each /clock goes out this much bag time after the messages of its step: rclpy's
    # executor takes one message per subscription per wait, so a clock arriving with a
    # burst of tracks would let the node's timer run on half a burst.
    clock_lag_s: float = 0.05
    # lockstep: after a step's tracks and /clock, wait for the predictor's answer to it
    lockstep: bool = False
    answer_timeout_s: float = 30.0  # lockstep: the predictor must answer a step within this (wall)
    lockstep_gap_s: float = 0.005  # lockstep: wall time between a step's tracks and its /clock


@dataclass
class PlayStats:
    published: int = 0
    recorded: int = 0
    wall_s: float = 0.0
    bag_s: float = 0.0


def _qos(topic: str) -> QoSProfile:
    q = QOS[topic]
    return QoSProfile(
        depth=q.depth, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if q.durability.name == "TRANSIENT_LOCAL" else DurabilityPolicy.VOLATILE)


def spawn_predictor(extra_ros_args: list[str], log_path: Path | None) -> subprocess.Popen:
    """Start ``predictor`` (this Python's) on sim time; its output goes to ``log_path``."""
    cmd = [sys.executable, "-m", "eqdrive_ros.ros.node", "--ros-args", "-p", "use_sim_time:=true", *extra_ros_args]
    if log_path is None:
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=dict(os.environ))
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))


def stop_predictor(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def marker_array_stamp_ns(raw: bytes) -> int | None:
    """Header stamp of the first marker of a serialized visualization_msgs/MarkerArray
    (the predictor's DELETEALL, stamped like the cycle), None for an empty array."""
    if len(raw) < 16 or struct.unpack_from("<I", raw, 4)[0] == 0:
        return None
    sec, nanosec = struct.unpack_from("<iI", raw, 8)
    return sec * 1_000_000_000 + nanosec


class Answers:
    """The newest stamp among the predictor's ``~/output/predictions`` seen so far: feed
    each raw message to :meth:`observe` (any thread), wait with :meth:`wait_for`."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.newest_ns: int | None = None

    def observe(self, raw: bytes) -> None:
        stamp = marker_array_stamp_ns(raw)
        with self._cond:
            if stamp is not None and (self.newest_ns is None or stamp > self.newest_ns):
                self.newest_ns = stamp
                self._cond.notify_all()

    def wait_for(self, stamp_ns: int, timeout_s: float) -> bool:
        """Until a prediction stamped at or after ``stamp_ns`` came; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self.newest_ns is not None and self.newest_ns >= stamp_ns, timeout_s)


class _Recorder:
    """Raw subscriptions that append (bag time, bytes) to a BagWriter from the spin thread,
    and pass the predictions to ``answers`` (lockstep)."""

    def __init__(self, node, writer: BagWriter | None, topics: list[str], clock: list[int]):
        self.writer, self.clock, self.count = writer, clock, 0
        self.lock = threading.Lock()
        self.answers = Answers()
        for topic in topics:  # deep queues: a cycle publishes 6 Paths per agent at once
            qos = _qos(topic)
            qos.depth = RECORD_DEPTH
            node.create_subscription(MSG_CLASSES[topic], topic, self._callback(topic), qos, raw=True)

    def _callback(self, topic: str):
        def on_message(raw: bytes) -> None:
            with self.lock:
                self.count += 1
                if self.writer is not None:
                    self.writer.write(topic, self.clock[0], raw)
            if topic == PREDICTIONS:
                self.answers.observe(raw)
        return on_message


def _timeline(bag: SceneBag, lag_ns: int, tail_ns: int, step_ns: int) -> Iterator[tuple[int, str, int, bytes]]:
    """(due bag time, topic, stamp, raw) in due order, streamed: each /clock is due
    ``lag_ns`` after its stamp; then /clock for ``tail_ns`` past the last message."""
    clocks: list[tuple[int, int, bytes]] = []  # pending (due, stamp, raw), in order
    last = None
    for topic, stamp, raw in bag.messages([t for t in INPUT_TOPICS if t in bag.topics]):
        while clocks and clocks[0][0] <= stamp:
            due, t, r = clocks.pop(0)
            yield due, CLOCK, t, r
        if topic == CLOCK:
            clocks.append((stamp + lag_ns, stamp, raw))
        else:
            yield stamp, topic, stamp, raw
        last = stamp
    for due, t, r in clocks:
        yield due, CLOCK, t, r
    if last is not None:
        for t in range(last + step_ns, last + tail_ns + 1, step_ns):
            yield t + lag_ns, CLOCK, t, encode_clock(t)


def _require_alive(proc: subprocess.Popen | None, bag_path: Path, predictor_log: Path | None) -> None:
    if proc is not None and proc.poll() is not None:
        raise BagError(bag_path, f"the spawned predictor exited with code {proc.returncode}"
                       + (f" (see {predictor_log})" if predictor_log else ""))


def _wait_for_predictor(node, pubs: dict, proc: subprocess.Popen | None, bag_path: Path, cfg: PlayConfig,
                        predictor_log: Path | None) -> None:
    deadline = time.monotonic() + cfg.discovery_timeout_s
    while pubs[TRACKS].get_subscription_count() == 0 or node.count_publishers(PREDICTIONS) == 0:
        _require_alive(proc, bag_path, predictor_log)
        if time.monotonic() > deadline:
            raise BagError(bag_path, f"no predictor subscribed to {TRACKS} within {cfg.discovery_timeout_s:.0f} s: "
                           "start one with use_sim_time:=true, or pass --spawn")
        time.sleep(0.05)
    time.sleep(0.5)  # let the recorder's subscriptions match the predictor's publishers


def _publish_all(bag: SceneBag, pubs: dict, clock_now: list[int], cfg: PlayConfig, stats: PlayStats,
                 progress: bool, recorder: _Recorder, proc: subprocess.Popen | None,
                 predictor_log: Path | None) -> None:
    step = 100_000_000
    total = sum(bag.topics[t].msgcount for t in INPUT_TOPICS if t in bag.topics)
    bar = tqdm(total=total, desc="play", unit="msg", disable=not progress)
    first = bag.start_ns
    wall0 = time.monotonic()
    last_stamp = first
    tracks_pending = False  # lockstep: tracks went out since the last /clock
    for due, topic, stamp, raw in _timeline(bag, int(cfg.clock_lag_s * 1e9), int(cfg.tail_s * 1e9), step):
        if cfg.lockstep:
            if topic == CLOCK:
                time.sleep(cfg.lockstep_gap_s)
        else:
            wait = wall0 + (due - first) / 1e9 / cfg.rate - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        if topic == CLOCK:
            clock_now[0] = stamp
        pubs[topic].publish(raw)
        stats.published += 1
        last_stamp = stamp
        bar.update()
        if topic == TRACKS:
            tracks_pending = True
        elif topic == CLOCK and cfg.lockstep and tracks_pending:
            tracks_pending = False
            _await_answer(recorder, stamp, cfg, bag.path, proc, predictor_log)
    bar.close()
    time.sleep(cfg.drain_s)
    stats.wall_s = time.monotonic() - wall0
    stats.bag_s = (last_stamp - first) / 1e9


def _await_answer(recorder: _Recorder, stamp_ns: int, cfg: PlayConfig, bag_path: Path,
                  proc: subprocess.Popen | None, predictor_log: Path | None) -> None:
    """Lockstep: wait for the prediction of the step at ``stamp_ns`` (a clear error if the
    predictor died or stays silent)."""
    deadline = time.monotonic() + cfg.answer_timeout_s
    while not recorder.answers.wait_for(stamp_ns, 0.5):
        _require_alive(proc, bag_path, predictor_log)
        if time.monotonic() > deadline:
            raise BagError(bag_path, f"--lockstep: the predictor did not answer the step at bag time "
                           f"{stamp_ns / 1e9:.1f} s within {cfg.answer_timeout_s:.0f} s: lockstep needs a predictor on "
                           "use_sim_time:=true that predicts every step (rate_hz 10) on ~/output/predictions")


def play(bag_path: Path, record: Path | None = None, record_paths: bool = False, spawn: bool = False,
         predictor_args: list[str] | None = None, cfg: PlayConfig | None = None, progress: bool = True,
         predictor_log: Path | None = None) -> PlayStats:
    """Play ``bag_path`` over DDS (see the module docstring)."""
    cfg = cfg or PlayConfig()
    if not cfg.rate > 0:
        raise ValueError("rate must be > 0")
    stats = PlayStats()
    out_topics = [PREDICTIONS] + ([PATHS] if record_paths else [])
    with ExitStack() as stack:  # unwinds in reverse: writer last, after everything stopped
        bag = stack.enter_context(SceneBag(bag_path))
        bag.require(TRACKS, CLOCK)
        writer = stack.enter_context(BagWriter(record, out_topics, recording=True)) if record else None
        args = list(predictor_args or [])
        if cfg.lockstep:  # a scoring replay: every agent by the model, whatever this machine's speed (last: it wins)
            args += ["-p", "cycle_budget_ms:=0.0"]
        proc = spawn_predictor(args, predictor_log) if spawn else None
        if proc is not None:
            stack.callback(stop_predictor, proc)
        context = rclpy.Context()
        rclpy.init(context=context)
        stack.callback(rclpy.try_shutdown, context=context)
        node = rclpy.create_node("eqdrive_bag_player", context=context)
        stack.callback(node.destroy_node)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        clock_now = [bag.start_ns]
        recorder = _Recorder(node, writer, out_topics, clock_now)
        pubs = {t: node.create_publisher(MSG_CLASSES[t], t, _qos(t)) for t in INPUT_TOPICS}
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()

        def stop_spinning() -> None:
            executor.shutdown(timeout_sec=1.0)
            spinner.join(timeout=5.0)  # a spin thread alive at exit aborts the process

        stack.callback(stop_spinning)
        _wait_for_predictor(node, pubs, proc, bag_path, cfg, predictor_log)
        _publish_all(bag, pubs, clock_now, cfg, stats, progress, recorder, proc, predictor_log)
        with recorder.lock:
            stats.recorded = recorder.count
    return stats
