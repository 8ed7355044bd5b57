"""Long soak of the predictor node as a user runs it: one row a minute (prints figures; not a test).

The same three processes as bench/bench_e2e.py, over localhost DDS, started the same way:
a tracker (Python, rclpy; agents on real HD lanes, one Odometry per agent per 0.1 s step),
the predictor through its installed executable (<venv>/lib/eqdrive_ros/predictor) and a
planner (Python, rclpy; the predictions, and in mode ``paths`` every Path too). After the
warm-up it runs for ``--minutes`` and prints, for every minute as it ends:

* the rate at the planner (complete cycles per second of the cycles stamped in that minute),
* the end-to-end latency p50 / p99 (ms; observation stamp -> the planner holding the step's
  complete predictions), Paths lost per cycle (mode ``paths``),
* the ticks the node skipped in that minute (its /diagnostics counter ``skipped_ticks``),
* the node's resident memory (VmRSS of the predictor process, MB = 2^20 bytes, sampled every
  ``--rss-every`` s: the minute's last sample and its max),
* the CPU share of node / planner / tracker (1.0 = one core).

At the end: the RSS trend (first vs last minute, and the least-squares slope in MB/min over
all samples of the measured minutes) and the per-minute table again as markdown;
``--json OUT`` writes the rows and every RSS sample (also rewritten after every minute).

The planner appends every cycle to a file once the cycle is a few seconds old, and the soak
reads that file as it goes, so nothing is held until the end: a minute's row is printed a few
seconds after the minute ends (longer when cycles reach the planner late, up to a minute).
Ctrl-C stops the processes in order (the tracker, then the planner and the node) and still
prints what was measured, the interrupted minute marked as partial (and ``--json`` written).

The environment is the Makefile's ROS_ENV: DDS on localhost only, a domain id of this run
(``--domain-id``, default pid % 100 + 1), ROS logs in the run's work directory,
rmw_fastrtps_cpp, the venv's ament index. Run it with the venv's python after `make install`:

    . .venv/bin/activate
    python bench/soak.py                                  # 128 agents, 10 minutes, predictions
    python bench/soak.py --mode paths --minutes 30 --json out/soak.json
    python bench/soak.py --agents 16 --minutes 2 --minute-s 15   # a quick check of the script
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

try:
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_e2e as e2e  # the tracker, the planner's node, the node command and the cycle statistics
except ImportError as exc:
    raise SystemExit(f"{exc}: run `make install` and this script with the venv's python "
                     "(. .venv/bin/activate; python bench/soak.py)")

SOAK = Path(__file__).resolve()
NS = e2e.NS
SETTLE_S = 4.0  # the planner writes a cycle out once its stamp is this old (a cycle later than this is late)
FLUSH_S = 0.5  # how often the planner appends to its file
REPORT_DELAY_S = SETTLE_S + FLUSH_S + 1.5  # a minute is reported this long after it ends, at least,
MAX_REPORT_DELAY_S = 60.0  # and at most: longer when cycles reach the planner late (an overloaded node)
TAIL_S = 1.0  # the tracker publishes this long after the last minute
STARTUP_TIMEOUT_S = 120.0
SOAK_MODES = ("predictions", "paths", "paths-drain")


# --- the planner process: bench_e2e's planner node, its cycles appended to a file as they settle ----
def write_out(out, cycles: dict[int, dict], diagnostics: list, before_ns: int | None) -> None:
    """Append the diagnostics received so far and the cycles stamped before ``before_ns``
    (all of them if None) to ``out`` as JSON lines, and forget them."""
    lines = [json.dumps({"diag": t, "values": v}) for t, v in diagnostics]
    diagnostics.clear()
    for t0 in [t for t in cycles if before_ns is None or t < before_ns]:
        lines.append(json.dumps({"cycle": t0, **cycles.pop(t0)}))
    if lines:
        out.write("\n".join(lines) + "\n")
        out.flush()


def run_planner(args: argparse.Namespace) -> int:
    import rclpy

    rclpy.init()
    node, cycles, diagnostics = e2e.planner_node(args.mode)
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    with open(args.out, "a") as out:
        next_flush = time.monotonic() + FLUSH_S
        while not stop:
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() >= next_flush:
                write_out(out, cycles, diagnostics, time.time_ns() - int(SETTLE_S * NS))
                next_flush = time.monotonic() + FLUSH_S
        write_out(out, cycles, diagnostics, None)
    node.destroy_node()
    rclpy.shutdown()
    return 0


# --- the orchestrator -----------------------------------------------------------
class Aborted(Exception):
    """A process of the soak ended on its own: stop, and report what was measured."""


@dataclass
class Minute:
    minute: int
    start_s: float  # from the end of the warm-up
    seconds: float  # of stamps covered (shorter for an interrupted minute)
    partial: bool
    rate_hz: float
    latency_p50_ms: float
    latency_p99_ms: float
    paths_lost_per_cycle: float | None  # None: the planner takes the predictions only
    cycles: int  # cycles of this minute the planner saw
    complete: int
    cycles_missing_agents: int
    skipped_ticks: int  # -1: no diagnostics around this minute
    rss_mb: float  # the minute's last sample
    rss_max_mb: float
    cpu_node: float
    cpu_planner: float
    cpu_tracker: float


def rss_mb(pid: int) -> float:
    """VmRSS of a process in MB (2^20 bytes); NaN if it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        pass
    return float("nan")


def cpu_seconds(pid: int) -> float:
    try:
        return e2e.cpu_seconds(pid)
    except (FileNotFoundError, ProcessLookupError):
        return float("nan")


def resolve_pid(pid: int) -> int:
    """The process doing the work: ``pid`` itself, or, if it is a shell that started it
    rather than exec'ing it, that shell's child (the ament shim execs today)."""
    for _ in range(3):
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        except (FileNotFoundError, ProcessLookupError):
            return pid
        if comm not in ("sh", "dash", "bash") or len(children) != 1:
            return pid
        pid = int(children[0])
    return pid


def ros_environment(domain_id: int, log_dir: Path) -> dict[str, str]:
    """The Makefile's ROS_ENV for the processes of this run."""
    ament = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    path = [p for p in os.environ.get("PATH", "").split(os.pathsep) if p]
    venv_bin = str(Path(sys.prefix) / "bin")
    return {
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_DOMAIN_ID": str(domain_id),
        "ROS_LOG_DIR": str(log_dir),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "AMENT_PREFIX_PATH": os.pathsep.join(([sys.prefix] if sys.prefix not in ament else []) + ament),
        "VIRTUAL_ENV": sys.prefix,
        "PATH": os.pathsep.join(([venv_bin] if venv_bin not in path else []) + path),
    }


try:
    _LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
except OSError:
    _LIBC = None


def _child_setup() -> None:
    # The children run in their own session (start_new_session), so that a Ctrl-C in the
    # terminal reaches the soak only, which stops them in order; and they get SIGTERM if
    # the soak itself dies (PR_SET_PDEATHSIG), so none is left behind.
    if _LIBC is not None:
        _LIBC.prctl(1, signal.SIGTERM)


def start(cmd: list[str], log: Path, **kw) -> subprocess.Popen:
    with open(log, "w") as f:  # the child holds its own descriptor
        return subprocess.Popen(cmd, stderr=f, **({"stdout": f} | kw), start_new_session=True,
                                preexec_fn=_child_setup)


def stop(procs: list[subprocess.Popen], timeout: float = 20.0) -> None:
    """SIGINT each running process, wait for all, kill any left after ``timeout``."""
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except FileNotFoundError:
        return ""
    return "\n".join("    " + t for t in text)


def fmt(v: float, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def clean(obj):
    """NaN -> None, for strict JSON."""
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    return obj


class Soak:
    def __init__(self, args: argparse.Namespace, work: Path):
        self.args, self.work = args, work
        self.window_ns = int(args.minute_s * NS)
        self.expected_agents = min(args.agents, args.max_agents)
        self.stream = work / "planner.jsonl"
        self.procs: dict[str, subprocess.Popen] = {}
        self.node_pid = 0
        self.lo_ns = 0  # the end of the warm-up: minute 1 starts here (a stamp, ns)
        self.started = False
        self.closed = 0  # minutes closed (their CPU and RSS taken)
        self.closes: list[dict] = []
        self.rows: list[Minute] = []
        self.cycles: dict[int, dict] = {}  # not reported yet, by stamp
        self.diags: list[tuple[int, int, float]] = []  # (arrival ns, skipped_ticks, latency_ms_max)
        self.rss: list[tuple[int, float]] = []  # (wall ns, MB)
        self.latencies: list[float] = []  # all complete cycles' (the summary's percentiles)
        self.reported_ns = 0  # cycles stamped before this are reported
        self.late_records = 0
        self.lag_s = 0.0  # the latest arrival at the planner after a cycle's stamp, in the last minute reported
        self.tracker_late = -1
        self.buf, self.reader = "", None
        self.cpu_mark: tuple[float, list[float]] | None = None
        self.rss_mark = 0
        self.interrupted = False
        self.aborted = ""

    # -- the processes --
    def launch(self) -> None:
        a = self.args
        cmd, env = e2e.node_command("current", None, a.model, a.max_agents, a.param)
        self.procs["node"] = start(cmd, self.work / "node.log", env=env)
        self.procs["planner"] = start([sys.executable, str(SOAK), "planner", "--mode", a.mode, "--out",
                                       str(self.stream)], self.work / "planner.log")
        seconds = a.warmup + a.minutes * a.minute_s + TAIL_S
        self.procs["tracker"] = start([sys.executable, str(e2e.BENCH), "tracker", "--agents", str(a.agents),
                                       "--seconds", f"{seconds:.1f}", "--seed", str(a.seed)],
                                      self.work / "tracker.log", stdout=subprocess.PIPE, text=True)
        tracker = self.procs["tracker"]
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:  # the tracker says START once the node subscribed and the lanes are latched
            ready, _, _ = select.select([tracker.stdout], [], [], 0.5)
            if ready:
                line = tracker.stdout.readline()
                if line.startswith("START"):
                    break
                raise Aborted(f"the tracker did not start (exit code {tracker.poll()}):\n"
                              f"{tail(self.work / 'tracker.log')}\n  the node's log:\n{tail(self.work / 'node.log')}")
            for name in ("node", "planner"):
                if self.procs[name].poll() is not None:
                    raise Aborted(f"the {name} exited with code {self.procs[name].returncode} while starting:\n"
                                  f"{tail(self.work / f'{name}.log')}")
            if time.monotonic() > deadline:
                raise Aborted(f"nothing started within {STARTUP_TIMEOUT_S:.0f} s; the node's log:\n"
                              f"{tail(self.work / 'node.log')}")
        self.node_pid = resolve_pid(self.procs["node"].pid)
        self.lo_ns = int(line.split()[1]) + int(a.warmup * NS)

    def check(self) -> None:
        for name in ("node", "planner"):
            if self.procs[name].poll() is not None:
                raise Aborted(f"the {name} exited with code {self.procs[name].returncode}:\n"
                              f"{tail(self.work / f'{name}.log')}")
        tracker = self.procs["tracker"]
        if tracker.poll() not in (None, 0):
            raise Aborted(f"the tracker exited with code {tracker.returncode}:\n{tail(self.work / 'tracker.log')}")

    def report_delay(self) -> float:
        """How long after a minute's end its cycles are all in the planner's file: a cycle
        arrives up to ``lag_s`` after its stamp (the last minute's worst) and is written out
        within FLUSH_S."""
        return min(MAX_REPORT_DELAY_S, max(REPORT_DELAY_S, 1.5 * self.lag_s + FLUSH_S + 1.0))

    def cpu(self) -> tuple[float, list[float]]:
        pids = (self.node_pid, self.procs["planner"].pid, self.procs["tracker"].pid)
        return time.monotonic(), [cpu_seconds(p) for p in pids]

    def sample_rss(self, now_ns: int) -> None:
        self.rss.append((now_ns, rss_mb(self.node_pid)))

    # -- the planner's file --
    def read_stream(self) -> None:
        if self.reader is None:
            if not self.stream.exists():
                return
            self.reader = open(self.stream)
        self.buf += self.reader.read()
        *lines, self.buf = self.buf.split("\n")
        for line in lines:
            if not line:
                continue
            rec = json.loads(line)
            if "diag" in rec:
                v = rec["values"]
                self.diags.append((rec["diag"], int(v.get("skipped_ticks", -1)),
                                   float(v.get("latency_ms_max", "nan"))))
                continue
            t0 = rec.pop("cycle")
            if t0 < self.reported_ns:
                if t0 >= self.lo_ns:
                    self.late_records += 1  # a part of a cycle later than SETTLE_S, after its minute was reported
                continue
            c = self.cycles.get(t0)
            if c is None:
                self.cycles[t0] = rec
            else:  # a cycle written out in two parts (its last Paths came after SETTLE_S)
                c["agents"] = max(c["agents"], rec["agents"])
                c["paths"] += rec["paths"]
                c["pred_ns"] = max(c["pred_ns"], rec["pred_ns"])
                c["last_path_ns"] = max(c["last_path_ns"], rec["last_path_ns"])

    # -- the minutes --
    def close_minute(self, now_ns: int, partial: bool = False) -> None:
        """Take the CPU and RSS of the minute ending now."""
        self.sample_rss(now_ns)
        mark = self.cpu()
        (w0, c0), (w1, c1) = self.cpu_mark, mark
        share = [(b - a) / (w1 - w0) if w1 > w0 else float("nan") for a, b in zip(c0, c1)]
        samples = [mb for _, mb in self.rss[self.rss_mark:]]
        finite = [mb for mb in samples if not math.isnan(mb)]
        start_ns = self.lo_ns + self.closed * self.window_ns
        end_ns = start_ns + self.window_ns
        if partial:  # whole steps: the rate of a partial minute is not skewed by its edge
            end_ns = start_ns + min(self.window_ns, (now_ns - start_ns) // e2e.STEP_NS * e2e.STEP_NS)
        self.closes.append({"start_ns": start_ns, "end_ns": end_ns, "partial": partial, "cpu": share,
                            "rss": samples[-1], "rss_max": max(finite) if finite else float("nan")})
        self.cpu_mark, self.rss_mark = mark, len(self.rss)
        self.closed += 1

    def report(self, close: dict) -> Minute:
        a = self.args
        lo, hi = close["start_ns"], close["end_ns"]
        mine = {t: c for t, c in self.cycles.items() if lo <= t < hi}
        latencies, lost, missing, complete = e2e.cycle_stats(mine, lo, hi, a.mode, self.expected_agents)
        self.latencies += latencies
        self.lag_s = max((max(c["pred_ns"], c["last_path_ns"]) - t for t, c in mine.items()), default=0) / NS
        for t in [t for t in self.cycles if t < hi]:
            del self.cycles[t]
        self.reported_ns = hi
        before = [s for t, s, _ in self.diags if t < lo and s >= 0]
        inside = [s for t, s, _ in self.diags if lo <= t < hi and s >= 0]
        start_skipped = before[-1] if before else (inside[0] if inside else None)
        skipped = inside[-1] - start_skipped if inside and start_skipped is not None else -1
        lat = np.array(latencies) if latencies else np.array([np.nan])
        seconds = (hi - lo) / NS
        row = Minute(len(self.rows) + 1, (lo - self.lo_ns) / NS, seconds, close["partial"], complete / seconds,
                     float(np.percentile(lat, 50)), float(np.percentile(lat, 99)),
                     (float(np.mean(lost)) if lost else float("nan")) if a.mode != "predictions" else None,
                     sum(1 for c in mine.values() if c["agents"] >= 0), complete, missing, skipped,
                     close["rss"], close["rss_max"], *close["cpu"])
        self.rows.append(row)
        self.print_row(row)
        self.write_json()
        return row

    def print_header(self) -> None:
        print(f"{'minute':>6} {'rate Hz':>8} {'p50 ms':>7} {'p99 ms':>7} {'lost/cycle':>10} {'skipped':>7} "
              f"{'RSS MB':>8} {'max MB':>8}  CPU node / planner / tracker", flush=True)

    def print_row(self, r: Minute) -> None:
        label = f"{r.minute}*" if r.partial else str(r.minute)
        print(f"{label:>6} {r.rate_hz:8.2f} {fmt(r.latency_p50_ms, '7.0f'):>7} {fmt(r.latency_p99_ms, '7.0f'):>7} "
              f"{fmt(r.paths_lost_per_cycle, '10.1f'):>10} {r.skipped_ticks:7d} {fmt(r.rss_mb, '8.1f'):>8} "
              f"{fmt(r.rss_max_mb, '8.1f'):>8}  {fmt(r.cpu_node, '.2f')} / {fmt(r.cpu_planner, '.2f')} / "
              f"{fmt(r.cpu_tracker, '.2f')}" + (f"   (partial: {r.seconds:.0f} s)" if r.partial else ""), flush=True)

    def measure(self) -> None:
        a = self.args
        every_ns = int(a.rss_every * NS)
        next_rss = time.time_ns()
        pending: list[tuple[int, dict]] = []  # (report at, closed minute)
        self.print_header()
        while True:
            now = time.time_ns()
            if now >= next_rss:
                self.sample_rss(now)
                next_rss = now + every_ns
            if not self.started and now >= self.lo_ns:  # the warm-up is over
                self.cpu_mark, self.rss_mark, self.started = self.cpu(), len(self.rss), True
                self.sample_rss(now)
            if self.started and now >= self.lo_ns + (self.closed + 1) * self.window_ns:
                self.close_minute(now)
                at = now + int(self.report_delay() * NS)
                pending.append((max([at] + [t for t, _ in pending[-1:]]), self.closes[-1]))
            if self.closed == a.minutes:  # the last minute is reported once the planner has written all out
                return
            while pending and now >= pending[0][0]:
                self.read_stream()
                self.report(pending.pop(0)[1])
            self.check()
            due = [next_rss, self.lo_ns + (self.closed + 1) * self.window_ns if self.started else self.lo_ns]
            due += [t for t, _ in pending[:1]]
            time.sleep(min(0.5, max(0.01, (min(due) - time.time_ns()) / NS)))

    def finish(self) -> None:
        """Stop the tracker, let the last cycles reach the planner, stop the planner and the
        node, and report the minutes not reported yet (the one interrupted, partial)."""
        if (self.interrupted or self.aborted) and self.started and self.closed < self.args.minutes:
            now = time.time_ns()
            if now - (self.lo_ns + self.closed * self.window_ns) >= NS:
                self.close_minute(now, partial=now < self.lo_ns + (self.closed + 1) * self.window_ns)
        tracker = self.procs.get("tracker")
        if tracker is not None:
            if self.interrupted or self.aborted:
                stop([tracker], 10.0)
            else:
                try:
                    out, _ = tracker.communicate(timeout=TAIL_S + 30)
                    ends = [ln for ln in out.splitlines() if ln.startswith("END")]
                    self.tracker_late = int(ends[-1].split()[1]) if ends else -1
                except subprocess.TimeoutExpired:
                    stop([tracker], 10.0)
            if self.procs.get("planner") is not None and self.procs["planner"].poll() is None and self.started:
                # the last cycles reach the planner: SETTLE_S after a stop, as long as for any minute at the end
                settle = SETTLE_S if self.interrupted or self.aborted else self.report_delay() - FLUSH_S
                time.sleep(max(0.0, settle - TAIL_S))
        stop([p for k, p in self.procs.items() if k != "tracker"])
        if self.started:
            self.read_stream()
            for close in self.closes[len(self.rows):]:
                self.report(close)
        if self.reader is not None:
            self.reader.close()

    # -- the end --
    def summary(self) -> dict:
        rows = self.rows
        measured = [(t, mb) for t, mb in self.rss if t >= self.lo_ns and not math.isnan(mb)]
        out: dict = {"minutes_reported": len(rows), "interrupted": self.interrupted, "aborted": self.aborted or None,
                     "tracker_late_steps": self.tracker_late, "late_cycle_records": self.late_records}
        if rows:
            seconds = sum(r.seconds for r in rows)
            lat = np.array(self.latencies) if self.latencies else np.array([np.nan])
            skipped = [r.skipped_ticks for r in rows]
            out |= {"rate_hz": sum(r.complete for r in rows) / seconds,
                    "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p99_ms": float(np.percentile(lat, 99)),
                    "skipped_ticks": sum(skipped) if min(skipped) >= 0 else -1,
                    "rss_first_minute_mb": rows[0].rss_mb, "rss_last_minute_mb": rows[-1].rss_mb,
                    "rss_peak_mb": max((mb for _, mb in measured), default=float("nan")),
                    "node_slowest_cycle_ms": max((m for t, _, m in self.diags if t >= self.lo_ns and not math.isnan(m)),
                                                 default=float("nan"))}
        out["rss_samples_fitted"] = len(measured)
        out["rss_slope_mb_per_min"] = slope(measured, self.lo_ns)
        after_first = [(t, mb) for t, mb in measured if t >= self.lo_ns + self.window_ns]
        out["rss_slope_after_first_minute_mb_per_min"] = slope(after_first, self.lo_ns) if len(rows) >= 2 else None
        return out

    def print_summary(self) -> None:
        a, s = self.args, self.summary()
        print()
        if self.aborted:
            print(f"stopped early: {self.aborted}")
        if not self.rows:
            print("no minute measured" + (" (stopped during the warm-up)" if self.interrupted else ""))
            return
        n = len(self.rows)
        print(f"{n} minute(s){' (the last partial)' if self.rows[-1].partial else ''} of {a.minute_s:g} s: "
              f"{s['rate_hz']:.2f} Hz at the planner, latency p50 {fmt(s['latency_p50_ms'], '.0f')} / p99 "
              f"{fmt(s['latency_p99_ms'], '.0f')} ms, {s['skipped_ticks']} skipped ticks, the node's slowest cycle "
              f"{fmt(s['node_slowest_cycle_ms'], '.0f')} ms; tracker late steps {s['tracker_late_steps']}"
              + (f"; {s['late_cycle_records']} cycle parts reached the planner after their minute was reported "
                 f"(counted incomplete)" if s["late_cycle_records"] else ""))
        first, last = s["rss_first_minute_mb"], s["rss_last_minute_mb"]
        trend = (f"RSS of the node: minute 1 {fmt(first, '.1f')} MB -> minute {n} {fmt(last, '.1f')} MB "
                 f"({fmt(last - first, '+.1f')} MB), peak {fmt(s['rss_peak_mb'], '.1f')} MB; least-squares slope "
                 f"over {s['rss_samples_fitted']} samples {fmt(s['rss_slope_mb_per_min'], '+.2f')} MB/min")
        if s["rss_slope_after_first_minute_mb_per_min"] is not None:
            trend += (f"; after the first minute (the warm-up's growth left out) "
                      f"{fmt(s['rss_slope_after_first_minute_mb_per_min'], '+.2f')} MB/min")
        print(trend)
        print()
        print("| minute | rate at planner (Hz) | latency p50 / p99 (ms) | Paths lost per cycle | skipped ticks "
              "| node RSS (MB) last / max | CPU node / planner / tracker |")
        print("|---|---|---|---|---|---|---|")
        for r in self.rows:
            lost = "-" if r.paths_lost_per_cycle is None else \
                f"{fmt(r.paths_lost_per_cycle, '.1f')} of {self.expected_agents * e2e.MODES}"
            label = f"{r.minute} (partial, {r.seconds:.0f} s)" if r.partial else str(r.minute)
            print(f"| {label} | {r.rate_hz:.2f} | {fmt(r.latency_p50_ms, '.0f')} / {fmt(r.latency_p99_ms, '.0f')} "
                  f"| {lost} | {r.skipped_ticks} | {fmt(r.rss_mb, '.1f')} / {fmt(r.rss_max_mb, '.1f')} "
                  f"| {fmt(r.cpu_node, '.2f')} / {fmt(r.cpu_planner, '.2f')} / {fmt(r.cpu_tracker, '.2f')} |")

    def write_json(self) -> None:
        a = self.args
        if not a.json:
            return
        config = {"agents": a.agents, "minutes": a.minutes, "minute_s": a.minute_s, "mode": a.mode,
                  "max_agents": a.max_agents, "params": a.param, "warmup_s": a.warmup, "model": str(a.model),
                  "rss_every_s": a.rss_every, "seed": a.seed, "domain_id": a.domain_id}
        data = {"config": config, "rows": [asdict(r) for r in self.rows],
                "rss_samples": [{"t_s": (t - self.lo_ns) / NS, "rss_mb": mb} for t, mb in self.rss],
                "summary": self.summary()}
        tmp = Path(a.json).with_name(Path(a.json).name + ".tmp")
        tmp.write_text(json.dumps(clean(data), indent=1))
        tmp.replace(a.json)


def slope(samples: list[tuple[int, float]], t0_ns: int) -> float:
    """Least-squares slope (MB per minute) of (wall ns, MB) samples."""
    if len(samples) < 2 or samples[0][0] == samples[-1][0]:
        return float("nan")
    t = np.array([(s - t0_ns) / NS / 60 for s, _ in samples])
    return float(np.polyfit(t, np.array([mb for _, mb in samples]), 1)[0])


def _raise_interrupt(*_) -> None:
    raise KeyboardInterrupt


def run_soak(args: argparse.Namespace) -> int:
    if not os.access(e2e.PREDICTOR, os.X_OK):
        raise SystemExit(f"the installed predictor executable {e2e.PREDICTOR} is missing: run `make install` "
                         f"and run this script with the venv's python (. .venv/bin/activate)")
    try:
        from eqdrive_ros.resources import default_model_path
    except ImportError as e:
        raise SystemExit(f"eqdrive_ros is not importable ({e}): run `make install` and use the venv's python")
    args.model = args.model or default_model_path()
    if not Path(args.model).exists():
        raise SystemExit(f"no model at {args.model}")
    if args.domain_id is None:
        args.domain_id = os.getpid() % 100 + 1
    keep = args.logs is not None
    work = Path(args.logs) if keep else Path(tempfile.mkdtemp(prefix="eqdrive-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    (work / "planner.jsonl").unlink(missing_ok=True)
    os.environ.update(ros_environment(args.domain_id, work / "roslog"))
    print(f"soak: {args.agents} agents, max_agents {args.max_agents}, planner takes {args.mode}, {args.warmup:g} s "
          f"warm-up then {args.minutes} x {args.minute_s:g} s; node parameters {args.param or 'defaults'}; "
          f"model {args.model}; ROS_DOMAIN_ID {args.domain_id}; RSS every {args.rss_every:g} s"
          + (f"; logs in {work}" if keep else ""), flush=True)
    soak = Soak(args, work)
    signal.signal(signal.SIGTERM, _raise_interrupt)
    signal.signal(signal.SIGHUP, _raise_interrupt)
    try:
        try:
            soak.launch()
            print(f"node pid {soak.node_pid}; measuring from {args.warmup:g} s after the first step", flush=True)
            soak.measure()
        except KeyboardInterrupt:
            soak.interrupted = True
            print("\ninterrupted: stopping the processes (a few seconds) ...", flush=True)
        except Aborted as e:
            soak.aborted = str(e)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)  # the stop must finish: no process left behind
        soak.finish()
    finally:
        stop(list(soak.procs.values()), 10.0)
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_DFL if sig != signal.SIGINT else signal.default_int_handler)
    soak.print_summary()
    soak.write_json()
    if args.json:
        print(f"\nwrote {args.json}")
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
    return 130 if soak.interrupted else (1 if soak.aborted else 0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["planner"]:  # internal role, started by the soak itself
        p = argparse.ArgumentParser(prog="soak.py planner", allow_abbrev=False)
        p.add_argument("--mode", choices=SOAK_MODES, required=True)
        p.add_argument("--out", required=True)
        return run_planner(p.parse_args(argv[1:]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                 allow_abbrev=False)
    ap.add_argument("--agents", type=int, default=128, help="agents the tracker publishes (default 128)")
    ap.add_argument("--minutes", type=int, default=10, help="measured minutes after the warm-up (default 10)")
    ap.add_argument("--mode", choices=SOAK_MODES, default="predictions",
                    help="what the planner subscribes to: the predictions only (default), or every Path too "
                         "(paths: one callback per Path; paths-drain: each burst drained in one callback)")
    ap.add_argument("--max-agents", type=int, default=128, help="the node's max_agents parameter (default 128)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                    help="a node parameter (repeatable), e.g. torch_threads:=1")
    ap.add_argument("--json", metavar="OUT", help="also write the rows, every RSS sample and the summary here "
                                                  "(rewritten after every minute)")
    ap.add_argument("--minute-s", type=float, default=60.0,
                    help="seconds in a reported 'minute' (default 60; e.g. --minutes 2 --minute-s 15 to try the script)")
    ap.add_argument("--warmup", type=float, default=e2e.WARMUP_S,
                    help=f"seconds of traffic before measuring (default {e2e.WARMUP_S:g}, as bench_e2e)")
    ap.add_argument("--rss-every", type=float, default=5.0, help="seconds between RSS samples (default 5, at most 10)")
    ap.add_argument("--model", type=Path, default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the run (default: pid %% 100 + 1)")
    ap.add_argument("--logs", metavar="DIR", help="keep the node / planner / tracker logs and the planner's cycle "
                                                  "file here (default: a temporary directory, removed)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.agents < 1 or args.max_agents < 1:
        ap.error("--agents and --max-agents must be at least 1")
    if args.minutes < 1 or args.minute_s < 5:
        ap.error("--minutes must be at least 1 and --minute-s at least 5")
    if not 0 < args.rss_every <= 10:
        ap.error("--rss-every must be in (0, 10] seconds")
    if args.warmup < 0:
        ap.error("--warmup must be >= 0")
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        ap.error("--domain-id must be in 0..232 (0..101 are the safe ones on Linux)")
    return run_soak(args)


if __name__ == "__main__":
    sys.exit(main())
