"""Scene build CPU time, lane-graph cache off vs on (prints figures; not a test).

For 128 / 256 agents placed like bench_node.py's ``make_core`` does (driving along random
lanes of the benchmark map at 3-15 m/s, real Argoverse 1 lanes when ../shared is present)
and advancing speed x 0.1 s each cycle: the CPU time (time.process_time) of one
``SceneBuilder.build`` without and with the lane-graph cache, on the same inputs in the
same run (asserted identical), p50 / p90 over ``--cycles`` cycles after the first one (the
cache's cold build, reported on its own), and the cache's hit rate.

    python bench/bench_scene.py [--cycles N]
"""

from __future__ import annotations

import argparse
import time
from typing import Callable

import numpy as np

from bench_node import NS, T0, bench_lanes, make_core
from eqdrive_ros.core.predictor_core import CycleInput, PredictorCore
from eqdrive_ros.core.scene_builder import SceneBatch, SceneBuilder

STEP_NS = NS // 10  # a cycle: 0.1 s
HISTORY_STEPS = 20  # make_core observes every agent at 20 steps
AGENT_COUNTS = (128, 256)


def advance(core: PredictorCore, t_ns: int) -> CycleInput:
    """Observe every agent at ``t_ns``, one cycle on from its last position at its last
    velocity (speed x 0.1 s along its heading), and take the cycle's input."""
    window = core.prepare(t_ns - STEP_NS).window
    last = window.xy[:, -1]  # [N, 2]
    nxt = last + (last - window.xy[:, -2])
    for i, track_id in enumerate(window.track_ids):
        core.on_track(track_id, t_ns, float(nxt[i, 0]), float(nxt[i, 1]), "map")
    return core.prepare(t_ns)


def cpu_ms(build: Callable[[], SceneBatch]) -> tuple[float, SceneBatch]:
    """CPU time (ms) of one build, and its result."""
    start = time.process_time()
    batch = build()
    return (time.process_time() - start) * 1e3, batch


def same(a: SceneBatch, b: SceneBatch) -> bool:
    return (a.focal_ids == b.focal_ids and all(np.array_equal(x, y) for x, y in (
        (a.origin, b.origin), (a.agent_index, b.agent_index), (a.agents, b.agents), (a.agent_mask, b.agent_mask),
        (a.lanes, b.lanes), (a.lane_mask, b.lane_mask))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=30)
    args = ap.parse_args()
    print(f"lanes: {bench_lanes()[0]}; CPU ms per SceneBuilder.build, {args.cycles} cycles after a cold one")
    print()
    print("| agents | uncached p50 / p90 | cached p50 / p90 | speed-up (p50) | cached cold build | cache hits |")
    print("|---|---|---|---|---|---|")
    for agents in AGENT_COUNTS:
        core, _ = make_core(None, agents, np.random.default_rng(0))
        uncached = SceneBuilder(core.scene_cfg, cache_entries=None)
        cached = SceneBuilder(core.scene_cfg)
        times: dict[str, list[float]] = {"uncached": [], "cached": []}
        cold = 0.0
        for c in range(args.cycles + 1):
            inp = advance(core, T0 + (HISTORY_STEPS - 1 + c) * STEP_NS) if c else core.prepare(
                T0 + (HISTORY_STEPS - 1) * STEP_NS)
            assert len(inp.focal) == agents, (len(inp.focal), agents)
            t_plain, plain = cpu_ms(lambda: uncached.build(inp.window, inp.focal, inp.lane_map))
            t_memo, memo = cpu_ms(lambda: cached.build(inp.window, inp.focal, inp.lane_map))
            assert same(plain, memo), f"cycle {c}: cached scene differs"
            if c == 0:
                cold = t_memo
                continue
            times["uncached"].append(t_plain)
            times["cached"].append(t_memo)
        cache = cached.lane_cache
        assert cache is not None
        p = {k: (float(np.percentile(v, 50)), float(np.percentile(v, 90))) for k, v in times.items()}
        rate = cache.hits / max(cache.hits + cache.misses, 1)
        print(f"| {agents} | {p['uncached'][0]:.2f} / {p['uncached'][1]:.2f} | {p['cached'][0]:.2f} / "
              f"{p['cached'][1]:.2f} | {p['uncached'][0] / p['cached'][0]:.1f}x | {cold:.2f} | "
              f"{100 * rate:.0f} % ({len(cache)} held) |")


if __name__ == "__main__":
    main()
