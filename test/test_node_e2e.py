"""The predictor between a tracker process and a planner process, as users run it.

Real DDS on localhost, the installed executable, the shipped model, and the tracker and
planner of bench/bench_e2e.py (rclpy, one Odometry per agent per 0.1 s step; a planner
taking the predictions and every Path). The tracker runs in lockstep: it drives the node's
sim time (/clock) and sends the next step once the node answered the last, so the checks
count messages and no step is lost to a slow or stalled machine. At real time the same
processes are bench/bench_e2e.py's (rate, latency, skipped ticks: figures, not asserts).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from ros_harness import NodeProcess

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_e2e.py"
NS = 1_000_000_000
STEP_NS = NS // 10
AGENTS = 32
MODES = 6
SECONDS = 5.0
WARM_UP_S = 1.5  # the first steps: tracks still filling their history


def test_every_step_predicted_complete_and_every_path_received(tmp_path: Path) -> None:
    # input_settle_ms 100 instead of 20: under the whole suite's load the tracker's burst of 32
    # messages once took longer than 20 ms, and the node rightly predicted the 19 that had
    # arrived; this test is about complete cycles reaching the planner, not the settle time
    node = NodeProcess("-p", "input_settle_ms:=100.0", "-p", "use_sim_time:=true", log=tmp_path / "node.log")
    out = tmp_path / "planner.json"
    planner = subprocess.Popen([sys.executable, str(BENCH), "planner", "--mode", "paths", "--out", str(out)])
    tracker = subprocess.Popen([sys.executable, str(BENCH), "tracker", "--agents", str(AGENTS), "--seconds",
                                str(SECONDS), "--lockstep"], stdout=subprocess.PIPE, text=True)
    try:
        start = tracker.stdout.readline()
        assert start.startswith("START"), node.output()
        first_ns = int(start.split()[1])
        assert tracker.wait(timeout=120) == 0, node.output()
        subprocess.run(["sleep", "1.0"])  # the last cycles reach the planner
    finally:
        for p in (planner, tracker):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        planner.wait(timeout=20)
        code, _ = node.stop()
    assert code == 0, node.output()
    data = json.loads(out.read_text())
    cycles = {int(k): v for k, v in data["cycles"].items()}
    # The last step is left out, as at real time (once input stops, the timer repeats it).
    steps = range(first_ns + int(WARM_UP_S * NS), first_ns + (int(SECONDS * 10) - 1) * STEP_NS, STEP_NS)
    missing = [t for t in steps if t not in cycles]
    assert not missing, f"{len(missing)} of {len(steps)} steps never predicted"
    for t in steps:
        c = cycles[t]
        assert c["agents"] == AGENTS, (t - first_ns, c)
        assert c["paths"] == AGENTS * MODES, (t - first_ns, c)
    after_warm_up = [d for t, d in data["diagnostics"] if t >= steps[0]]
    assert len(after_warm_up) >= 2, "no /diagnostics received"
    assert after_warm_up[-1]["failed_cycles"] == "0"
    # every predicted step is one cycle of the node's count. Which path ran it is not asserted:
    # on sim time a step's /clock follows its tracks, so the timer predicts the step when its
    # burst is already complete and the input path when it completes later (an idle machine
    # once gave 0 input cycles in 50 steps, every one complete and received)
    assert int(after_warm_up[-1]["cycles"]) >= len(steps)
    # the shipped pair: every track is new at the start, so the short-history model answered
    # the first 2 s of cycles (history_routing.py; the warm-up's are not counted)
    assert after_warm_up[-1]["short_history_below_steps"] == "20"
    assert int(after_warm_up[-1]["short_history_forecasts"]) >= AGENTS
    assert "warm-up cycle" in node.output()
