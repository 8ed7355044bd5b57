"""Predictor cycle latency and encoder speed (prints figures; not a test).

For 16 / 64 / 128 agents: p50/p99 of one full cycle of the node logic, split into
buffer+scene, model, serialize and publish (real rclpy publishers on localhost DDS with a
subscriber attached), and the CDR encoder against building rclpy message objects +
serialize_message for the same Paths and MarkerArray, measured side by side.

    make bench            # or: python bench/bench_node.py [--model CKPT] [--cycles N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import rclpy
import torch
from nav_msgs.msg import Path as PathMsg
from rclpy.qos import QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.backends import BACKENDS, DEFAULT_BACKEND
from eqdrive_ros.core.predictor_core import CoreConfig, PredictorCore
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.resources import default_model_path
from eqdrive_ros.ros.encoders import encode_paths, encode_prediction_markers
from eqdrive_ros.ros.reference import reference_markers, reference_paths

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


REAL_MAP = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "argoverse1" / "hd_map"
REAL_CENTRE = np.array([2550.0, 1200.0])  # a busy part of Pittsburgh (city frame)
MAP_RADIUS_M = 250.0


def bench_lanes() -> tuple[str, list[np.ndarray]]:
    """Lanes for the benchmark: the real Argoverse 1 HD lanes of a 500 m square of
    Pittsburgh (short lanes, junctions: the candidate search does real work) when
    ../shared is present, else a generated grid of 20 m lane pieces, both directions,
    chained straight on (successors by coincident endpoints)."""
    if REAL_MAP.is_dir():
        from eqdrive_ros.data.map_store import MapStore

        lanes = [c.xy for c in MapStore(REAL_MAP).centerlines("PIT")
                 if np.abs(c.xy - REAL_CENTRE).max() < MAP_RADIUS_M]
        return "real Argoverse 1 HD lanes (PIT, 500 m square)", lanes
    lanes = []
    for k in range(-5, 6):  # roads every 40 m along x and y, one lane per direction 1.8 m right
        for a in np.arange(-200.0, 200.0, 20.0):
            for sign in (1.0, -1.0):
                xs = np.array([a, a + 20.0]) if sign > 0 else np.array([a + 20.0, a])
                lanes.append(np.stack([xs, np.full(2, 40.0 * k - 1.8 * sign)], -1) + REAL_CENTRE)
                lanes.append(np.stack([np.full(2, 40.0 * k + 1.8 * sign), xs], -1) + REAL_CENTRE)
    return "generated lane grid (no ../shared)", lanes


def make_core(model: Path | None, agents: int, rng: np.random.Generator, backend: str = "torch",
              threads: int = 1) -> tuple[PredictorCore, int]:
    if model is not None and model.exists():
        fc = Forecaster.from_checkpoint(model, backend=backend, threads=threads)
    else:
        torch.manual_seed(0)
        fc = Forecaster(EqDrive(EqDriveConfig()))
    core = PredictorCore(fc, CoreConfig(max_agents=1024))
    _, lanes = bench_lanes()
    for i, xy in enumerate(lanes):
        core.set_lane("lanes", i, xy, "map")
    # agents driving along random lanes at 3-15 m/s
    pick = rng.integers(0, len(lanes), agents)
    for a, li in enumerate(pick):
        xy = lanes[li]
        d = xy[-1] - xy[0]
        heading = d / max(float(np.hypot(*d)), 1e-6)
        end = xy[0] + d * rng.uniform(0.2, 0.9) + rng.normal(0, 0.3, 2)
        speed = rng.uniform(3.0, 15.0)
        for k in range(20):
            t = T0 + k * NS // 10
            x, y = end - heading * speed * 0.1 * (19 - k)
            core.on_track(f"agent-{a:04d}", t, float(x), float(y), "map")
    return core, len(lanes)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=default_model_path())
    ap.add_argument("--cycles", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--backend", choices=BACKENDS, default=DEFAULT_BACKEND,
                    help="how the network runs (default: the node's, %(default)s); the node's model_split and "
                         "short-history routing are not used here: one forward of the main model per cycle")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rclpy.init()
    node = rclpy.create_node("eqdrive_bench")
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    paths_pub = node.create_publisher(PathMsg, "bench/paths", qos)
    markers_pub = node.create_publisher(MarkerArray, "bench/predictions", qos)
    sink = rclpy.create_node("eqdrive_bench_sink")
    sink.create_subscription(PathMsg, "bench/paths", lambda m: None, qos, raw=True)
    sink.create_subscription(MarkerArray, "bench/predictions", lambda m: None, qos, raw=True)
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(sink)
    model_name = args.model if args.model.exists() else "random paper-config model (no shipped weights found)"
    print(f"model: {model_name}; backend {args.backend} asked for, {args.threads} threads; {args.cycles} cycles per size")
    print(f"lanes: {bench_lanes()[0]}")
    print()
    print("ms, p50 / p99:")
    print()
    print("| agents | cycle | buffer+scene | model | serialize | publish |")
    print("|---|---|---|---|---|---|")
    encoder_rows = []
    for agents in (16, 64, 128):
        core, _ = make_core(args.model, agents, rng, args.backend, args.threads)
        t0 = T0 + 19 * NS // 10
        rows: dict[str, list[float]] = {k: [] for k in ("cycle", "scene", "model", "serialize", "publish")}
        for c in range(args.cycles + 3):
            start = time.perf_counter()
            result = core.step(t0)
            n, h, p, _ = result.xy.shape
            s0 = time.perf_counter()
            paths = encode_paths(result.xy.reshape(-1, p, 2), result.stamp_ns, NS // 10, "map")
            markers = encode_prediction_markers(result.track_ids, result.xy, result.probs, result.stamp_ns, "map")
            s1 = time.perf_counter()
            for b in paths:
                paths_pub.publish(b)
            markers_pub.publish(markers)
            s2 = time.perf_counter()
            executor.spin_once(timeout_sec=0)
            if c >= 3:  # warm-up
                rows["cycle"].append((s2 - start) * 1e3)
                rows["scene"].append(result.timings_ms["scene_ms"])
                rows["model"].append(result.timings_ms["model_ms"])
                rows["serialize"].append((s1 - s0) * 1e3)
                rows["publish"].append((s2 - s1) * 1e3)
        assert n == agents, (n, agents)
        cells = [f"{pct(rows[k], 50):.1f} / {pct(rows[k], 99):.1f}" for k in ("cycle", "scene", "model", "serialize", "publish")]
        print(f"| {agents} | " + " | ".join(cells) + " |")
        # Encoder vs rclpy objects, same data, same run.
        flat = result.xy.reshape(-1, p, 2)
        reps = 5
        a = time.perf_counter()
        for _ in range(reps):
            encode_paths(flat, result.stamp_ns, NS // 10, "map")
            encode_prediction_markers(result.track_ids, result.xy, result.probs, result.stamp_ns, "map")
        ours = (time.perf_counter() - a) / reps * 1e3
        a = time.perf_counter()
        for _ in range(reps):
            reference_paths(flat, result.stamp_ns, NS // 10, "map")
            reference_markers(result.track_ids, result.xy, result.probs, result.stamp_ns, "map")
        theirs = (time.perf_counter() - a) / reps * 1e3
        encoder_rows.append((agents, ours, theirs))
    print(f"(the network ran in {core.forecaster.backend_name})")
    print()
    print("| agents | CDR encoder ms | rclpy objects + serialize_message ms | speed-up |")
    print("|---|---|---|---|")
    for agents, ours, theirs in encoder_rows:
        print(f"| {agents} | {ours:.2f} | {theirs:.1f} | {theirs / ours:.0f}x |")
    executor.shutdown()
    sink.destroy_node()
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
