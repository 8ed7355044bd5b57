"""What a planner pays to read one cycle's predictions (prints figures; not a test).

For 128 and 256 agents (6 modes of 31 points each, the node's MarkerArray as
``encode_prediction_markers`` writes it): p50 / p90 ms of

* ``eqdrive_ros.client.decode_predictions`` on the raw CDR bytes (``raw=True``
  subscription: what the README's planner does),
* rclpy's ``deserialize_message`` into a MarkerArray object (what a plain subscription
  does before the callback runs), and that plus ``decode_predictions`` of the object,

interleaved in one run, so a slow spell of the machine hits all three alike; the ratios
are the figures to compare across machines.

    python bench/bench_client.py [--repeats N]
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np
from rclpy.serialization import deserialize_message
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.client import decode_predictions
from eqdrive_ros.ros.encoders import encode_prediction_markers

MODES = 6
POINTS = 31
T0_NS = 1_700_000_000 * 1_000_000_000


def cycle_bytes(agents: int, rng: np.random.Generator) -> bytes:
    """One cycle's MarkerArray for ``agents`` tracks around a city-frame origin."""
    start = rng.uniform(-200.0, 200.0, (agents, 1, 1, 2)) + np.array([2550.0, 1200.0])
    steps = rng.normal(0.0, 1.0, (agents, MODES, POINTS, 2)).cumsum(axis=2)
    xy = start + steps  # [A, H, P, 2]
    probs = rng.dirichlet(np.ones(MODES), agents)  # [A, H]
    probs = -np.sort(-probs, axis=1)
    ids = [f"track-{i:05d}" for i in range(agents)]
    return encode_prediction_markers(ids, xy, probs, T0_NS, "map")


def time_ms(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=60, help="timed calls of each kind per size (default 60)")
    ap.add_argument("--agents", type=int, nargs="+", default=[128, 256])
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print("ms, p50 / p90, interleaved in one run:\n")
    print("| agents | decode_predictions(raw) | rclpy deserialize_message | deserialize + decode_predictions(msg) "
          "| raw / rclpy |")
    print("|---|---|---|---|---|")
    for agents in args.agents:
        raw = cycle_bytes(agents, rng)
        want = decode_predictions(raw)
        got = decode_predictions(deserialize_message(raw, MarkerArray))
        if got.track_ids != want.track_ids or not np.allclose(got.xy, want.xy, rtol=0.0, atol=1e-9):
            raise SystemExit("the two decode paths disagree: not a benchmark of the same result")
        kinds: dict[str, list[float]] = {"raw": [], "rclpy": [], "both": []}
        for _ in range(args.repeats):
            kinds["raw"].append(time_ms(lambda: decode_predictions(raw)))
            kinds["rclpy"].append(time_ms(lambda: deserialize_message(raw, MarkerArray)))
            kinds["both"].append(time_ms(lambda: decode_predictions(deserialize_message(raw, MarkerArray))))
        p = {k: (float(np.percentile(v, 50)), float(np.percentile(v, 90))) for k, v in kinds.items()}
        cells = " | ".join(f"{p[k][0]:.2f} / {p[k][1]:.2f}" for k in ("raw", "rclpy", "both"))
        print(f"| {agents} | {cells} | {p['raw'][0] / p['rclpy'][0]:.3f} |")


if __name__ == "__main__":
    main()
