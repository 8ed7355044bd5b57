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
from dataclasses import dataclass
from typing import Callable

import numpy as np
from rclpy.serialization import deserialize_message
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.client import Predictions, decode_predictions
from eqdrive_ros.ros.encoders import encode_prediction_markers

MODES = 6
POINTS = 31
T0_NS = 1_700_000_000 * 1_000_000_000
FRAME = "map"


@dataclass(frozen=True)
class Cycle:
    """One cycle's forecasts and the MarkerArray the node would publish for them."""

    ids: list[str]  # [A]
    xy: np.ndarray  # [A, H, P, 2] map frame
    probs: np.ndarray  # [A, H], ranked
    raw: bytes


def make_cycle(agents: int, seed: int = 0) -> Cycle:
    """``agents`` tracks around a city-frame origin (seeded per size: the same data whatever
    --agents lists)."""
    rng = np.random.default_rng((seed, agents))
    start = rng.uniform(-200.0, 200.0, (agents, 1, 1, 2)) + np.array([2550.0, 1200.0])
    steps = rng.normal(0.0, 1.0, (agents, MODES, POINTS, 2)).cumsum(axis=2)
    xy = start + steps  # [A, H, P, 2]
    probs = -np.sort(-rng.dirichlet(np.ones(MODES), agents), axis=1)  # [A, H]
    ids = [f"track-{i:05d}" for i in range(agents)]
    return Cycle(ids, xy, probs, encode_prediction_markers(ids, xy, probs, T0_NS, FRAME))


def check(pred: Predictions, cycle: Cycle, how: str) -> None:
    """The decoded cycle is what was encoded (probabilities travel as 6-decimal text)."""
    n = len(cycle.ids)
    problems = [name for name, ok in (
        ("track ids", pred.track_ids == cycle.ids),
        ("stamp", pred.stamp_ns == T0_NS),
        ("frame", pred.frame_id == FRAME),
        ("points", pred.xy.shape == cycle.xy.shape and np.allclose(pred.xy, cycle.xy, rtol=0.0, atol=1e-9)),
        ("probabilities", pred.probs.shape == cycle.probs.shape
         and np.allclose(pred.probs, cycle.probs, rtol=0.0, atol=1e-6)),
    ) if not ok]
    if problems:
        raise SystemExit(f"{how} at {n} agents decoded other {', '.join(problems)} than were encoded: "
                         "not a benchmark of the same result")


def time_ms(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return (time.perf_counter() - t) * 1e3


def positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: must be at least 1")
    return value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=positive, default=60, help="timed calls of each kind per size (default 60)")
    ap.add_argument("--agents", type=positive, nargs="+", default=[128, 256], help="sizes (default 128 256)")
    args = ap.parse_args()
    print("ms, p50 / p90, interleaved in one run:\n")
    print("| agents | decode_predictions(raw) | rclpy deserialize_message | deserialize + decode_predictions(msg) "
          "| p50 raw / rclpy |")
    print("|---|---|---|---|---|")
    for agents in args.agents:
        cycle = make_cycle(agents)
        raw = cycle.raw
        check(decode_predictions(raw), cycle, "decode_predictions(raw)")  # also the warm-up of each kind
        check(decode_predictions(deserialize_message(raw, MarkerArray)), cycle, "deserialize + decode_predictions")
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
