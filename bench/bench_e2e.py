"""End-to-end node throughput as a user runs it (prints figures; not a test).

Three processes on this machine, over localhost DDS, as users write them:

* a **tracker** (Python, rclpy): one nav_msgs/Odometry message object per agent per
  0.1 s step, stamped with the step's time, agents driving along real HD lanes (latched
  centerlines on ``~/input/centerlines``);
* the **predictor**, started through its installed executable;
* a **planner** (Python, rclpy): subscribes to ``~/output/predictions`` (raw bytes,
  decoded by ``eqdrive_ros.client.decode_predictions``) and, in mode ``paths``, to every
  ``~/output/paths`` message too (raw, reader depth 5000, grouped by header stamp).

For 16 / 64 / 128 / 256 agents it reports, over the measured seconds after a warm-up:
the rate at the planner (complete cycles per second: the predictions and, in mode
``paths``, every Path of the cycle), end-to-end latency (observation stamp of a step ->
the planner holding that step's complete predictions) p50/p99, Paths lost per cycle,
cycles with agents missing, skipped ticks (from /diagnostics) and the CPU share of each
process (1.0 = one core of the two).

``--baseline-rev REV`` (default: the release before the end-to-end work) runs the node
of that git revision in the same run, side by side, so the ratio is measured, not
remembered. ``--baseline-rev none`` skips it.

    make bench    # or: python bench/bench_e2e.py [--agents 64 128] [--seconds 6]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tarfile
import io
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eqdrive_ros.core.forecast_kinds import KINDS
from eqdrive_ros.core.gc_pauses import CollectorFreeze

BENCH = Path(__file__).resolve()
ROOT = BENCH.parents[1]
PREDICTOR = Path(sys.prefix) / "lib" / "eqdrive_ros" / "predictor"
NODE = "/eqdrive_predictor"
NS = 1_000_000_000
STEP_NS = NS // 10
MODES = 6
BASELINE_REV = "010890b"  # main before issue 12 (the node whose figures the issue reports)
PLANNER_PATH_DEPTH = 5000
PLANNER_MODES = ("paths", "paths-drain", "predictions")
WARMUP_S = 3.0  # seconds of traffic before measuring


# --- the tracker process --------------------------------------------------------
def lane_tracks(agents: int, seed: int) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray, float, float]]]:
    """Lanes, and per agent (polyline, cumulative length, start s, speed) along one lane
    (wrapping at its end)."""
    sys.path.insert(0, str(BENCH.parent))
    from bench_node import bench_lanes  # the same lanes as the cycle benchmark

    _, lanes = bench_lanes()
    rng = np.random.default_rng(seed)
    lengths = np.array([np.hypot(*np.diff(xy, axis=0).T).sum() for xy in lanes])
    long_enough = np.flatnonzero(lengths > 25.0)
    tracks = []
    for li in rng.choice(long_enough, agents, replace=agents > len(long_enough)):
        xy = lanes[li]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        tracks.append((xy, s, float(rng.uniform(0, s[-1])), float(rng.uniform(3.0, 15.0))))
    return lanes, tracks


def position(track: tuple[np.ndarray, np.ndarray, float, float], t_s: float) -> tuple[float, float]:
    xy, s, s0, speed = track
    at = (s0 + speed * t_s) % s[-1]
    return float(np.interp(at, s, xy[:, 0])), float(np.interp(at, s, xy[:, 1]))


def track_id(agent: int, step: int, agents: int, churn: float) -> str:
    """The tracker's id of ``agent`` at ``step``. With ``churn`` > 0 each agent gets a new id
    ``churn`` times a second (staggered over the agents), as a tracker that loses and
    re-acquires cars, or cars entering the scene: every new id starts with a short history."""
    if churn <= 0:
        return f"agent_{agent}"
    period = max(int(round(10.0 / churn)), 1)  # steps between two renewals of one agent
    generation = (step + agent * period // max(agents, 1)) // period
    return f"agent_{agent}_{generation}"


def run_tracker(args: argparse.Namespace) -> int:
    """Real time (default): each step's burst at its wall time. ``--lockstep`` (the test's
    mode, for a node on use_sim_time): each burst, then /clock at the step, then wait
    until the predictor answered the step, so no step is lost to the machine's speed."""
    import threading

    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from visualization_msgs.msg import MarkerArray

    from eqdrive_ros.ros.encoders import encode_clock, encode_line_strips
    from eqdrive_ros.ros.player import Answers, PlayConfig

    lanes, tracks = lane_tracks(args.agents, args.seed)
    rclpy.init()
    node = rclpy.create_node("bench_tracker")
    pub = node.create_publisher(Odometry, f"{NODE}/input/tracks",
                                QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    lanes_pub = node.create_publisher(MarkerArray, f"{NODE}/input/centerlines",
                                      QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))
    answers = Answers()
    if args.lockstep:
        clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(MarkerArray, f"{NODE}/output/predictions", answers.observe,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE), raw=True)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
    lanes_pub.publish(encode_line_strips([("lanes", i) for i in range(len(lanes))], lanes, time.time_ns(), "map"))
    deadline = time.monotonic() + 60
    while (pub.get_subscription_count() == 0 or (args.lockstep and clock_pub.get_subscription_count() == 0)) \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    if pub.get_subscription_count() == 0:
        print("the predictor never subscribed", file=sys.stderr)
        return 1
    time.sleep(0.5)  # let the latched lanes arrive
    if args.gc_freeze:  # --clients-gc-freeze: as the predictor does (core/gc_pauses.py)
        CollectorFreeze().freeze()
    steps = int(round(args.seconds * 10))
    first = (time.time_ns() // STEP_NS + 2) * STEP_NS
    print(f"START {first}", flush=True)
    late, code = 0, 0
    spread_ns = int(round(args.stamp_spread_ms * 1e6))
    answer_ms: list[float] = []  # lockstep: /clock -> the step's prediction at the tracker
    msg = Odometry()
    for k in range(steps):
        t_ns = first + k * STEP_NS
        wait = (t_ns - time.time_ns()) / NS
        if not args.lockstep and wait > 0:
            time.sleep(wait)
        elif not args.lockstep:
            late += 1
        for a, track in enumerate(tracks):
            msg = Odometry()  # one message object per agent per step, as trackers do
            msg.header.frame_id = "map"
            # each object at its own detection time within the step's sweep, published at its end
            offset_ns = -(spread_ns * (len(tracks) - 1 - a) // max(len(tracks), 1))
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(t_ns + offset_ns, NS)
            msg.child_frame_id = track_id(a, k, args.agents, args.churn)
            msg.pose.pose.position.x, msg.pose.pose.position.y = position(track, k * 0.1 + offset_ns / NS)
            msg.pose.pose.orientation.w = 1.0
            pub.publish(msg)
        if args.lockstep:
            time.sleep(PlayConfig.lockstep_gap_s)  # as the lockstep bag player
            clock_pub.publish(encode_clock(t_ns))
            asked = time.monotonic()
            if not answers.wait_for(t_ns, 30.0):
                print(f"the predictor did not answer step {k} within 30 s", file=sys.stderr)
                code = 1
                break
            answer_ms.append((time.monotonic() - asked) * 1e3)
    print(f"END {late}", flush=True)
    if answer_ms:
        print(f"lockstep: {len(answer_ms)} steps answered in {np.median(answer_ms):.0f} ms (median), "
              f"{max(answer_ms):.0f} ms at most", file=sys.stderr, flush=True)
    time.sleep(0.5)
    if args.lockstep:
        executor.shutdown(timeout_sec=1.0)
        spinner.join(timeout=5.0)  # a spin thread alive at exit aborts the process
    node.destroy_node()
    rclpy.shutdown()
    return code


# --- the planner process --------------------------------------------------------
def planner_node(mode: str):
    """The planner's node, its subscriptions made (call after ``rclpy.init()``): returns
    ``(node, cycles, diagnostics)``, the last two filled as the node spins: ``cycles`` by
    the predictions' header stamp (ns) -> {agents, paths, pred_ns, last_path_ns} (wall-clock
    ns of the arrivals), ``diagnostics`` a list of (the node's clock when it published them,
    ns: the wall clock, or sim time; the node's key/values)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from visualization_msgs.msg import MarkerArray

    from eqdrive_ros.client import decode_predictions
    from eqdrive_ros.ros.decoders import stamp_of
    from eqdrive_ros.ros.drain import drain

    cycles: dict[int, dict[str, float]] = {}
    diagnostics: list[tuple[float, dict[str, str]]] = []

    def cycle(t0: int) -> dict[str, float]:
        return cycles.setdefault(t0, {"agents": -1, "paths": 0, "pred_ns": 0, "last_path_ns": 0})

    def on_predictions(raw: bytes) -> None:
        now = time.time_ns()
        pred = decode_predictions(raw)
        if len(pred):
            c = cycle(pred.stamp_ns)
            c["agents"], c["pred_ns"] = len(pred), now
            for kind in KINDS:  # how each agent's forecast was made: model, prev (re-based), cv
                c[kind] = pred.kinds.count(kind)

    def on_path(raw: bytes) -> None:
        c = cycle(stamp_of(raw))
        c["paths"] += 1
        c["last_path_ns"] = time.time_ns()

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name.startswith("eqdrive_predictor"):
                stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec  # the node's clock (sim time too)
                diagnostics.append((stamp, {kv.key: kv.value for kv in s.values}))

    node = rclpy.create_node("bench_planner")
    node.create_subscription(MarkerArray, f"{NODE}/output/predictions", on_predictions,
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    if mode in ("paths", "paths-drain"):
        qos = QoSProfile(depth=PLANNER_PATH_DEPTH, reliability=ReliabilityPolicy.RELIABLE)
        if mode == "paths":
            node.create_subscription(PathMsg, f"{NODE}/output/paths", on_path, qos, raw=True)
        else:  # the recipe of eqdrive_ros.ros.drain: a burst per executor wake-up
            def on_path_drained(raw: bytes) -> None:
                on_path(raw)
                for queued in drain(sub):
                    on_path(queued)

            sub = node.create_subscription(PathMsg, f"{NODE}/output/paths", on_path_drained, qos, raw=True)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)
    return node, cycles, diagnostics


def run_planner(args: argparse.Namespace) -> int:
    import rclpy

    rclpy.init()
    node, cycles, diagnostics = planner_node(args.mode)
    if args.gc_freeze:
        CollectorFreeze().freeze()
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.05)
    Path(args.out).write_text(json.dumps({"cycles": {str(k): v for k, v in cycles.items()}, "diagnostics": diagnostics}))
    node.destroy_node()
    rclpy.shutdown()
    return 0


# --- the Path history alone: bursts of pre-serialized Paths to a raw reader ------
BURST_CYCLES = 50
BURST_TOPIC = "/bench_e2e/paths_burst"


def run_burst_reader(args: argparse.Namespace) -> int:
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    got = [0]
    rclpy.init()
    node = rclpy.create_node("bench_burst_reader")
    node.create_subscription(PathMsg, BURST_TOPIC, lambda raw: got.__setitem__(0, got[0] + 1),
                             QoSProfile(depth=PLANNER_PATH_DEPTH, reliability=ReliabilityPolicy.RELIABLE), raw=True)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(got[0], flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def path_history_check(bursts: list[int], depths: list[int]) -> list[tuple[int, int, int, int]]:
    """(writer depth, burst, received, sent): one writer publishing ``burst`` serialized
    Paths every 0.1 s for BURST_CYCLES cycles to a raw reader in another process."""
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from eqdrive_ros.ros.encoders import encode_paths

    rows = []
    rclpy.init()
    try:
        for depth in depths:
            for burst in bursts:
                node = rclpy.create_node("bench_burst_writer")
                pub = node.create_publisher(PathMsg, BURST_TOPIC,
                                            QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE))
                msgs = encode_paths(np.random.default_rng(0).normal(size=(burst, 31, 2)), 1, STEP_NS, "map")
                reader = subprocess.Popen([sys.executable, str(BENCH), "burst-reader"], stdout=subprocess.PIPE, text=True)
                deadline = time.monotonic() + 60
                while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                    time.sleep(0.05)
                time.sleep(1.0)
                for _ in range(BURST_CYCLES):
                    start = time.monotonic()
                    for m in msgs:
                        pub.publish(m)
                    time.sleep(max(0.0, 0.1 - (time.monotonic() - start)))
                time.sleep(3.0)
                reader.send_signal(signal.SIGINT)
                received = int(reader.communicate(timeout=30)[0].split()[-1])
                rows.append((depth, burst, received, burst * BURST_CYCLES))
                node.destroy_node()
    finally:
        rclpy.shutdown()
    return rows


# --- the orchestrator -----------------------------------------------------------
def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (and its waited-for children) in seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(v) for v in fields[11:15]) / os.sysconf("SC_CLK_TCK")


@dataclass
class Row:
    variant: str
    mode: str
    agents: int
    rate_hz: float
    latency_p50_ms: float
    latency_p99_ms: float
    paths_lost_per_cycle: float
    cycles_missing_agents: int
    cycles: int
    skipped_ticks: int
    truncated: int
    cpu_node: float
    cpu_planner: float
    cpu_tracker: float
    tracker_late_steps: int
    node_timings: str  # the node's own /diagnostics: last cycle's stages (ms)
    cycle_max_ms: float  # the node's slowest cycle of the run (its first, cold ones included)
    forecasts: str = ""  # agents per cycle by forecast kind (mean over the measured cycles)


# the baseline node runs the model shipped at its revision, given as model_path (a revision
# with short-history routing then runs without its short-history model: the main model alone)
BASELINE_MODEL = "models/eqdrive_av1.pt"


def baseline_tree(rev: str, into: Path) -> Path:
    """The eqdrive_ros package and the shipped model of git revision ``rev`` extracted
    under ``into`` (the node as it was, with its own model: a newer checkpoint may carry
    settings the old code does not know)."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "eqdrive_ros", BASELINE_MODEL],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


def node_command(variant: str, baseline: Path | None, model: Path, max_agents: int,
                 params: list[str]) -> tuple[list[str], dict[str, str]]:
    ros_args = ["--ros-args", "-p", f"model_path:={model}", "-p", f"max_agents:={max_agents}"]
    for p in params:
        ros_args += ["-p", p]
    env = dict(os.environ)
    if variant == "baseline":  # sys.path[0] first: `python -c` would put the working directory before it
        code = (f"import sys; sys.path.insert(0, {str(baseline)!r}); import eqdrive_ros.ros.node as n; "
                f"assert n.__file__.startswith({str(baseline)!r}), n.__file__; "
                "print('baseline node from', n.__file__, flush=True); sys.exit(n.main())")
        return [sys.executable, "-c", code, *ros_args], env
    return [str(PREDICTOR), *ros_args], env


def busy_loop() -> int:
    """Other software on the same computer: a process that wants a whole core."""
    signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
    x = 0
    while True:
        x = (x * 1103515245 + 12345) % 2**31


def cycle_stats(cycles: dict, lo: int, hi: int, mode: str,
                expected_agents: int) -> tuple[list[float], list[int], int, int]:
    """Over the planner's cycles stamped in [lo, hi) ns: the end-to-end latencies (ms) of the
    complete ones, the Paths lost of each (modes with Paths; empty otherwise), how many had
    agents missing, and how many were complete."""
    latencies, lost, missing, complete = [], [], 0, 0
    for key, c in cycles.items():
        t0 = int(key)
        if not lo <= t0 < hi or c["agents"] < 0:
            continue
        want = c["agents"] * MODES
        done_ns = c["pred_ns"]
        if mode != "predictions":
            lost.append(max(0, want - int(c["paths"])))
            done_ns = max(done_ns, c["last_path_ns"])
        if c["agents"] < expected_agents:
            missing += 1
        if mode == "predictions" or int(c["paths"]) >= want:
            complete += 1
            latencies.append((done_ns - t0) / 1e6)
    return latencies, lost, missing, complete


def run_one(variant: str, mode: str, agents: int, args: argparse.Namespace, baseline: Path | None,
            work: Path) -> Row:
    tag = f"{variant}-{mode}-{agents}"
    load = [subprocess.Popen([sys.executable, str(BENCH), "busy"]) for _ in range(args.load)]
    model = baseline / BASELINE_MODEL if variant == "baseline" and baseline is not None and args.baseline_model \
        else args.model
    cmd, env = node_command(variant, baseline, model, args.max_agents, args.param)
    node_log = open(work / f"{tag}.node.log", "w")
    node = subprocess.Popen(cmd, stdout=node_log, stderr=subprocess.STDOUT, env=env)
    planner_out = work / f"{tag}.planner.json"
    freeze = ["--gc-freeze"] if args.clients_gc_freeze else []
    planner = subprocess.Popen([sys.executable, str(BENCH), "planner", "--mode", mode, "--out", str(planner_out),
                                *freeze])
    total = args.warmup + args.seconds
    tracker = subprocess.Popen([sys.executable, str(BENCH), "tracker", "--agents", str(agents), "--seconds",
                                str(total + 0.5), "--seed", str(args.seed), "--churn", str(args.churn),
                                "--stamp-spread-ms", str(args.stamp_spread_ms), *freeze],
                               stdout=subprocess.PIPE, text=True)
    try:
        line = tracker.stdout.readline()
        if not line.startswith("START"):
            raise SystemExit(f"{tag}: the tracker did not start (see {node_log.name})")
        first_ns = int(line.split()[1])
        time.sleep(max(0.0, (first_ns - time.time_ns()) / NS) + args.warmup)
        pids = (node.pid, planner.pid, tracker.pid)
        c0, w0 = [cpu_seconds(p) for p in pids], time.monotonic()
        time.sleep(args.seconds)
        c1, w1 = [cpu_seconds(p) for p in pids], time.monotonic()
        late = int(tracker.stdout.readline().split()[1])
        tracker.wait(timeout=30)
        time.sleep(1.0)  # the last cycles reach the planner
    finally:
        for p in (planner, node, tracker, *load):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (planner, node, tracker, *load):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        node_log.close()
    share = [(b - a) / (w1 - w0) for a, b in zip(c0, c1)]
    data = json.loads(planner_out.read_text())
    lo = first_ns + int(args.warmup * NS)
    hi = lo + int(args.seconds * NS)
    expected_agents = min(agents, args.max_agents)
    latencies, lost, missing, complete = cycle_stats(data["cycles"], lo, hi, mode, expected_agents)
    diags = [d for t, d in data["diagnostics"] if lo <= t <= hi + NS]
    skipped = int(diags[-1]["skipped_ticks"]) - int(diags[0]["skipped_ticks"]) if len(diags) > 1 else -1
    truncated = int(diags[-1].get("truncated_agents", 0)) if diags else -1
    stages = ("scene_ms", "model_ms", "serialize_ms", "publish_ms", "latency_ms_p50")
    timings = " ".join(f"{k[:-3]} {float(diags[-1][k]):.0f}" for k in stages if diags and k in diags[-1])
    gc_diags = [d for d in diags if "gc_pause_ms_max" in d]
    if len(gc_diags) > 1:  # the collector in the node (core/gc_pauses.py): longest pause, full collections
        full = int(gc_diags[-1]["gc_collections"].split("/")[-1]) - int(gc_diags[0]["gc_collections"].split("/")[-1])
        longest = max(float(d["gc_pause_ms_max"]) for d in gc_diags[1:])  # the windows after gc_diags[0], as full
        timings += f" gc max {longest:.0f} ms, {full} full"
    lat = np.array(latencies) if latencies else np.array([np.nan])
    measured = [c for key, c in data["cycles"].items() if lo <= int(key) < hi and c["agents"] >= 0]
    forecasts = " / ".join(f"{kind} {np.mean([c.get(kind, 0) for c in measured]):.0f}" for kind in KINDS
                           if measured and any(c.get(kind, 0) for c in measured))
    short = [int(d["short_history_agents_last_cycle"]) for d in diags if "short_history_agents_last_cycle" in d]
    if short and any(short):  # of the model's agents: by the short-history model (history_routing.py)
        forecasts += f" (short-history {np.mean(short):.0f})"
    return Row(variant, mode, agents, complete / args.seconds, float(np.percentile(lat, 50)),
               float(np.percentile(lat, 99)), float(np.mean(lost)) if lost else 0.0, missing, len(data["cycles"]),
               skipped, truncated, share[0], share[1], share[2], late, timings,
               max((float(d["latency_ms_max"]) for _, d in data["diagnostics"]), default=float("nan")), forecasts)


def run_bench(args: argparse.Namespace) -> int:
    from eqdrive_ros.resources import default_model_path

    args.baseline_model = args.model is None  # the baseline runs its own revision's model unless --model is given
    args.model = args.model or default_model_path()
    variants = ["current"]
    with tempfile.TemporaryDirectory(prefix="eqdrive-e2e-") as tmp:
        work = Path(tmp)
        baseline = None
        if args.baseline_rev != "none":
            baseline = baseline_tree(args.baseline_rev, work / "baseline")
            variants.insert(0, "baseline")
        print(f"model {args.model}; max_agents {args.max_agents}; {args.warmup:g} s warm-up, {args.seconds:g} s "
              f"measured per row; baseline = node at {args.baseline_rev}; node parameters {args.param or 'defaults'}; "
              f"tracker and planner {'frozen after start-up' if args.clients_gc_freeze else 'as written'} (gc); "
              f"{args.load} busy processes beside; tracker churn {args.churn:g} new ids per agent per s"
              + (f", stamps spread over {args.stamp_spread_ms:g} ms of each step" if args.stamp_spread_ms else ""))
        rows = []
        for agents in args.agents:
            for mode in args.modes:
                for variant in variants:
                    row = run_one(variant, mode, agents, args, baseline, work)
                    rows.append(row)
                    print(f"  {variant:8s} {mode:11s} {agents:4d} agents: {row.rate_hz:5.2f} Hz, latency p50 "
                          f"{row.latency_p50_ms:.0f} / p99 {row.latency_p99_ms:.0f} ms, lost {row.paths_lost_per_cycle:.1f}"
                          f" Paths/cycle, node CPU {row.cpu_node:.2f}; node diagnostics (ms): {row.node_timings}; "
                          f"agents per cycle: {row.forecasts or 'n/a'}", flush=True)
        print()
        print("| node | planner takes | agents | rate at planner (Hz) | latency p50 / p99 (ms) | Paths lost per cycle "
              "| cycles missing agents | skipped ticks | slowest cycle (ms) | CPU node / planner / tracker "
              "| forecasts per cycle |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            lost = f"{r.paths_lost_per_cycle:.1f} of {min(r.agents, args.max_agents) * MODES}" if r.mode != "predictions" else "-"
            print(f"| {r.variant} | {r.mode} | {r.agents} | {r.rate_hz:.2f} | {r.latency_p50_ms:.0f} / "
                  f"{r.latency_p99_ms:.0f} | {lost} | {r.cycles_missing_agents} | {r.skipped_ticks} | {r.cycle_max_ms:.0f} | "
                  f"{r.cpu_node:.2f} / {r.cpu_planner:.2f} / {r.cpu_tracker:.2f} | {r.forecasts or '-'} |")
        if args.json:
            Path(args.json).write_text(json.dumps([r.__dict__ for r in rows], indent=1))
    if args.history_check:
        from eqdrive_ros.ros.node import paths_qos

        new_depth = paths_qos(MODES, args.max_agents).depth
        print()
        print(f"Path history alone: one writer, {BURST_CYCLES} bursts of serialized Paths every 0.1 s, a raw reader "
              f"(depth {PLANNER_PATH_DEPTH}) in another process; writer depth 10 (before) and {new_depth} (now):")
        print()
        print("| writer depth | burst | Paths received |")
        print("|---|---|---|")
        for depth, burst, received, sent in path_history_check([MODES * 64, MODES * 128], [10, new_depth]):
            print(f"| {depth} | {burst} | {received:,} of {sent:,} ({100 * received / sent:.0f} %) |")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["tracker"]:  # internal roles, started by the benchmark itself
        t = argparse.ArgumentParser(prog="bench_e2e.py tracker", allow_abbrev=False)
        t.add_argument("--agents", type=int, required=True)
        t.add_argument("--seconds", type=float, required=True)
        t.add_argument("--seed", type=int, default=0)
        t.add_argument("--churn", type=float, default=0.0)
        t.add_argument("--stamp-spread-ms", type=float, default=0.0)
        t.add_argument("--lockstep", action="store_true",
                       help="publish /clock and wait for each step's prediction (a node on use_sim_time)")
        t.add_argument("--gc-freeze", action="store_true")
        return run_tracker(t.parse_args(argv[1:]))
    if argv[:1] == ["burst-reader"]:
        return run_burst_reader(argparse.Namespace())
    if argv[:1] == ["busy"]:
        return busy_loop()
    if argv[:1] == ["planner"]:
        p = argparse.ArgumentParser(prog="bench_e2e.py planner", allow_abbrev=False)
        p.add_argument("--mode", choices=PLANNER_MODES, required=True)
        p.add_argument("--out", required=True)
        p.add_argument("--gc-freeze", action="store_true")
        return run_planner(p.parse_args(argv[1:]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--agents", type=int, nargs="+", default=[16, 64, 128, 256])
    ap.add_argument("--modes", nargs="+", choices=PLANNER_MODES, default=list(PLANNER_MODES),
                    help="what the planner subscribes to: every Path too (one callback per Path, or draining "
                         "each burst in one callback), or the predictions only")
    ap.add_argument("--seconds", type=float, default=6.0, help="measured seconds per row")
    ap.add_argument("--warmup", type=float, default=WARMUP_S, help="seconds of traffic before measuring")
    ap.add_argument("--max-agents", type=int, default=128, help="the node's max_agents parameter")
    ap.add_argument("--model", type=Path, default=None,
                    help="checkpoint for both nodes (default: the shipped model, and the baseline its revision's)")
    ap.add_argument("--baseline-rev", default=BASELINE_REV, help="git revision of the baseline node, or none")
    ap.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a node parameter for both variants (repeatable), e.g. torch_threads:=1")
    ap.add_argument("--no-history-check", dest="history_check", action="store_false",
                    help="skip the Path-history measurement (bursts to a reader, writer depth 10 vs now)")
    ap.add_argument("--load", type=int, default=0,
                    help="also run this many busy processes (other software wanting a core each)")
    ap.add_argument("--clients-gc-freeze", action="store_true",
                    help="the tracker and the planner also gc.freeze() once started, as the predictor does "
                         "(gc_freeze): what a Python client's own full collections cost the latency")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--churn", type=float, default=0.0, metavar="PER_S",
                    help="new tracker ids per agent per second (0 = every agent keeps its id): 0.1 gives ~20 %% "
                         "of the tracks a short history at any time, about what the Argoverse scenes have")
    ap.add_argument("--stamp-spread-ms", type=float, default=0.0, metavar="MS",
                    help="the tracker stamps each agent at its own detection time, spread over this much of "
                         "each step (0 = every agent at the step's time), as a tracker of a spinning lidar does")
    ap.add_argument("--json", help="also write the rows here")
    return run_bench(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
