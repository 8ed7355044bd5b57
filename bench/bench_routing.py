"""What short-history routing costs a node cycle (figures, not asserts).

Builds the node's batch from real Argoverse 1 scenes: every track seen at t0 with at least
2 observed steps, as the node predicts them (``../shared/data``, the HD map), takes the
first ``--agents`` rows, and times the forward of the shipped model alone against the
routed pair (history_routing.py: the rows with fewer than 20 observed steps go to the
short-history model) on the same batch, interleaved in one run, one thread.

    PYTHONPATH=. .venv/bin/python bench/bench_routing.py [--agents 128] [--backend onnx]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.core.params import defaults
from eqdrive_ros.core.scene_builder import SceneBatch, SceneBuilder, window_from_scene
from eqdrive_ros.data.argoverse1 import read_av1_csv
from eqdrive_ros.history_routing import RoutedForecaster, forecaster_from_params, observed_steps
from eqdrive_ros.inference import scene_config_for
from eqdrive_ros.training.samples import LaneMaps

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "argoverse1"
NODE_MIN_STEPS = 2  # the node predicts a track from its second pose on


def node_batch(forecaster, agents: int, data: Path, map_dir: Path) -> SceneBatch:
    """The first ``agents`` rows of every scene's tracks seen at t0 (scene file order)."""
    cfg = scene_config_for(forecaster.model.cfg)
    builder, maps, parts, rows = SceneBuilder(cfg), LaneMaps(map_dir), [], 0
    for path in sorted(data.glob("*.csv*"), key=lambda p: int(p.name.split(".")[0])):
        scene = read_av1_csv(path)
        window = window_from_scene(scene, cfg)
        focal = np.flatnonzero(window.valid[:, -1] & (window.valid.sum(axis=1) >= NODE_MIN_STEPS))
        if len(focal) == 0:
            continue
        parts.append(builder.build(window, focal, maps.for_scene(scene)))
        rows += len(focal)
        if rows >= agents:
            break
    return SceneBatch.concat(parts).select(np.arange(min(agents, rows)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--backend", choices=("onnx", "torch"), default="onnx")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--data", type=Path, default=DATA / "forecasting")
    ap.add_argument("--map", type=Path, default=DATA / "hd_map")
    args = ap.parse_args()
    torch.set_num_threads(1)
    routed, _ = forecaster_from_params({**defaults(), "backend": args.backend})
    if not isinstance(routed, RoutedForecaster):
        raise SystemExit("the shipped short-history model is missing (models/eqdrive_av1_short.pt)")
    batch = node_batch(routed, args.agents, args.data, args.map)
    short = int((observed_steps(batch) < routed.below_steps).sum())
    print(f"{len(batch)} agents of real Argoverse 1 scenes, {short} ({short / len(batch):.0%}) with fewer than "
          f"{routed.below_steps} observed steps; backend {args.backend}, 1 thread")
    parallel = RoutedForecaster(routed.main, routed.short, routed.below_steps, parallel=True)
    runs = {"shipped model alone": routed.main.predict, "routed (main + short-history)": routed.predict,
            "routed, balanced over 2 threads": parallel.predict}
    for fn in runs.values():  # warm up both sessions
        for _ in range(3):
            fn(batch)
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.repeats):
        for name, fn in runs.items():  # interleaved: a slow spell hits both
            start = time.perf_counter()
            fn(batch)
            times[name].append((time.perf_counter() - start) * 1e3)
    base = statistics.median(times["shipped model alone"])
    for name, ts in times.items():
        p50 = statistics.median(ts)
        print(f"{name:32s} p50 {p50:6.1f} ms  p90 {np.percentile(ts, 90):6.1f} ms  ({p50 / base:.2f}x)")


if __name__ == "__main__":
    main()
