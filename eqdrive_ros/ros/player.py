"""Play a scene bag into a predictor over DDS and record what it publishes.

Real rclpy publishers send the bag's raw CDR bytes (no per-message Python objects) on
their own topics with the QoS the bag offers, paced by bag time (``rate`` × real time),
and /clock from the bag, so a predictor with ``use_sim_time:=true`` runs on bag time.
The predictor is either already running or spawned here (``spawn``). Its
``~/output/predictions`` (and optionally ``~/output/paths``) are recorded into an MCAP,
stamped with the bag time at which they arrived.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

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
    out = open(log_path, "w") if log_path else subprocess.DEVNULL
    return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=dict(os.environ))


class _Recorder:
    """Raw subscriptions that append (bag time, bytes) to a BagWriter from the spin thread."""

    def __init__(self, node, writer: BagWriter | None, topics: list[str], clock: list[int]):
        self.writer, self.clock, self.count = writer, clock, 0
        self.lock = threading.Lock()
        for topic in topics:
            node.create_subscription(MSG_CLASSES[topic], topic, self._callback(topic), _qos(topic), raw=True)

    def _callback(self, topic: str):
        def on_message(raw: bytes) -> None:
            with self.lock:
                self.count += 1
                if self.writer is not None:
                    self.writer.write(topic, self.clock[0], raw)
        return on_message


def pubs_for(node) -> dict:
    return {t: node.create_publisher(MSG_CLASSES[t], t, _qos(t)) for t in INPUT_TOPICS}


def _publish_all(node, pubs: dict, messages: list[tuple[str, int, bytes]], recorder: _Recorder, clock_now: list[int],
                 proc: subprocess.Popen | None, bag_path: Path, cfg: PlayConfig, stats: PlayStats, progress: bool,
                 predictor_log: Path | None) -> None:
    deadline = time.monotonic() + cfg.discovery_timeout_s
    while pubs[TRACKS].get_subscription_count() == 0 or node.count_publishers(PREDICTIONS) == 0:
        if proc is not None and proc.poll() is not None:
            raise BagError(bag_path, f"the spawned predictor exited with code {proc.returncode}"
                           + (f" (see {predictor_log})" if predictor_log else ""))
        if time.monotonic() > deadline:
            raise BagError(bag_path, f"no predictor subscribed to {TRACKS} within {cfg.discovery_timeout_s:.0f} s: "
                           "start one with use_sim_time:=true, or pass --spawn")
        time.sleep(0.05)
    time.sleep(0.5)  # let the recorder's subscriptions match the predictor's publishers
    first, last = messages[0][1], messages[-1][1]
    step = 100_000_000
    tail = [(CLOCK, t, encode_clock(t)) for t in range(last + step, last + int(cfg.tail_s * 1e9) + 1, step)]
    wall0 = time.monotonic()
    bar = tqdm(total=len(messages) + len(tail), desc="play", unit="msg", disable=not progress)
    lag_ns = int(cfg.clock_lag_s * 1e9)
    schedule = sorted(((stamp + (lag_ns if topic == CLOCK else 0), i) for i, (topic, stamp, _) in
                       enumerate(messages + tail)))
    timeline = messages + tail
    for due, i in schedule:
        topic, stamp, raw = timeline[i]
        wait = wall0 + (due - first) / 1e9 / cfg.rate - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if topic == CLOCK:
            clock_now[0] = stamp
        pubs[topic].publish(raw)
        stats.published += 1
        bar.update()
    bar.close()
    time.sleep(cfg.drain_s)
    stats.wall_s = time.monotonic() - wall0
    stats.bag_s = ((tail[-1][1] if tail else last) - first) / 1e9
    with recorder.lock:
        stats.recorded = recorder.count


def play(bag_path: Path, record: Path | None = None, record_paths: bool = False, spawn: bool = False,
         predictor_args: list[str] | None = None, cfg: PlayConfig | None = None, progress: bool = True,
         predictor_log: Path | None = None) -> PlayStats:
    """Play ``bag_path`` over DDS (see the module docstring)."""
    cfg = cfg or PlayConfig()
    if not cfg.rate > 0:
        raise ValueError("rate must be > 0")
    stats = PlayStats()
    with SceneBag(bag_path) as bag:
        bag.require(TRACKS, CLOCK)
        messages = list(bag.messages([t for t in INPUT_TOPICS if t in bag.topics]))
    if not messages:
        raise BagError(bag_path, "the bag holds no messages")
    proc = spawn_predictor(predictor_args or [], predictor_log) if spawn else None
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("eqdrive_bag_player", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    clock_now = [messages[0][1]]
    out_topics = [PREDICTIONS] + ([PATHS] if record_paths else [])
    writer = BagWriter(record, out_topics) if record else None
    failure: BaseException | None = None
    try:
        if writer:
            writer.__enter__()
        recorder = _Recorder(node, writer, out_topics, clock_now)
        _publish_all(node, pubs_for(node), messages, recorder, clock_now, proc, bag_path, cfg, stats, progress,
                     predictor_log)
    except BaseException as exc:
        failure = exc
        raise
    finally:
        executor.shutdown(timeout_sec=1.0)
        spinner.join(timeout=5.0)  # a spin thread alive at exit aborts the process
        node.destroy_node()
        rclpy.shutdown(context=context)
        if proc is not None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        if writer:  # after the executor stopped: nothing writes any more
            writer.__exit__(type(failure) if failure else None, failure, None)
    return stats
