"""Scene build CPU time, lane-graph cache off vs on (prints figures; not a test).

For 128 / 256 agents placed like bench_node.py's ``make_core`` does (driving along random
lanes of the benchmark map at 3-15 m/s, real Argoverse 1 lanes when ../shared is present)
and advancing speed x 0.1 s each cycle: the CPU time (time.process_time) of one
``SceneBuilder.build`` without and with the lane-graph cache, on the same inputs in the
same run (asserted identical), p50 / p90 over ``--cycles`` cycles after the first one (the
cache's cold build, reported on its own), and the cache's hit rate.

With ``--baseline-rev REV``: the same cycles through the scene code of git revision REV and
of the working tree, both imported into this process and timed call for call, interleaved
(a slow spell of the machine hits both alike): ``TrackBuffer.window`` on buffers holding
their full history (every track at ``max_observations``, as in a node that has run for a
while) and the cached ``SceneBuilder.build`` on each tree's own LaneMap of the same lanes,
each output asserted identical to the other tree's. With ../shared present also the scenes
of a dataset as training and evaluation build them: ``--dataset-scenes`` real Argoverse 1
scenes (every 10th file, in file order: the two cities alternate) on each tree's city HD
maps, one scene per track seen at t0, asserted identical.

    python bench/bench_scene.py [--cycles N] [--baseline-rev REV [--dataset-scenes N]]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np

from bench_e2e import ROOT, baseline_tree
from bench_node import NS, T0, bench_lanes, make_core
from bench_revisions import import_tree
from eqdrive_ros.core.predictor_core import CycleInput, PredictorCore
from eqdrive_ros.core.scene_builder import SceneBatch, SceneBuilder

STEP_NS = NS // 10  # a cycle: 0.1 s
HISTORY_STEPS = 20  # make_core observes every agent at 20 steps
AGENT_COUNTS = (128, 256)
SCENE_MODULES = ("eqdrive_ros.core.scene_builder", "eqdrive_ros.core.track_buffer", "eqdrive_ros.core.lane_map",
                 "eqdrive_ros.data.records", "eqdrive_ros.training.samples", "eqdrive_ros.data.argoverse1")
AV1 = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "argoverse1"
DATASET_STRIDE = 10  # every 10th scene file: spread over both cities and many streets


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


def same_window(a, b) -> bool:  # two trees' AgentWindows
    return (a.track_ids == b.track_ids and np.array_equal(a.valid, b.valid)
            and np.array_equal(a.xy, b.xy, equal_nan=True))


def compare_revisions(rev: str, cycles: int, dataset_scenes: int) -> None:
    """The scene code of ``rev`` against the working tree's, interleaved (see the docstring)."""
    with tempfile.TemporaryDirectory() as scratch:
        old_root = baseline_tree(rev, Path(scratch) / "rev")
        trees: dict[str, dict[str, ModuleType]] = {rev: import_tree(old_root, SCENE_MODULES),
                                                   "working tree": import_tree(ROOT, SCENE_MODULES)}
    if dataset_scenes > 0 and (AV1 / "forecasting").is_dir():
        compare_dataset(trees, dataset_scenes)
        print()
    _, lane_xy = bench_lanes()
    print(f"ms per call (time.process_time), p50 over {cycles} cycles, each tree on its own inputs:")
    print()
    print(f"| agents | window {rev} / working tree | speed-up | build {rev} / working tree | speed-up |")
    print("|---|---|---|---|---|")
    for agents in AGENT_COUNTS:
        core, _ = make_core(None, agents, np.random.default_rng(0))
        cfg = core.scene_cfg
        sides = {}
        for name, mods in trees.items():
            records, maps = mods["eqdrive_ros.data.records"], mods["eqdrive_ros.core.lane_map"]
            lane_map = maps.LaneMap([records.Centerline(f"lanes/{i}", xy) for i, xy in enumerate(lane_xy)])
            tb = mods["eqdrive_ros.core.track_buffer"]
            buffer = tb.TrackBuffer(tb.BufferConfig(step_s=core.buffer.cfg.step_s, history_steps=cfg.t_in))
            builder = mods["eqdrive_ros.core.scene_builder"].SceneBuilder(cfg)
            sides[name] = (buffer, builder, lane_map)
        settle = core.buffer.cfg.max_observations  # untimed cycles until every history is full
        first = core.prepare(T0 + (HISTORY_STEPS - 1) * STEP_NS).window
        for buffer, _, _ in sides.values():
            for k in range(HISTORY_STEPS):
                for i, track_id in enumerate(first.track_ids):
                    buffer.add(track_id, T0 + k * STEP_NS, float(first.xy[i, k, 0]), float(first.xy[i, k, 1]))
        times: dict[str, dict[str, list[float]]] = {name: {"window": [], "build": []} for name in sides}
        for c in range(1, settle + cycles + 1):
            t_ns = T0 + (HISTORY_STEPS - 1 + c) * STEP_NS
            inp = advance(core, t_ns)
            last = inp.window.xy[:, -1]
            out = {}
            for name, (buffer, builder, lane_map) in sides.items():
                for i, track_id in enumerate(inp.window.track_ids):
                    buffer.add(track_id, t_ns, float(last[i, 0]), float(last[i, 1]))
                t_window, window = cpu_ms(lambda: buffer.window(t_ns))
                focal = window.eligible_focals(cfg.min_valid_steps)
                t_build, batch = cpu_ms(lambda: builder.build(window, focal, lane_map))
                out[name] = (window, batch)
                if c > settle:
                    times[name]["window"].append(t_window)
                    times[name]["build"].append(t_build)
            (w_old, b_old), (w_new, b_new) = out.values()
            assert same_window(w_old, w_new), f"cycle {c}: the windows differ"
            assert same(b_old, b_new), f"cycle {c}: the scenes differ"
        p50 = {name: {k: float(np.percentile(v, 50)) for k, v in t.items()} for name, t in times.items()}
        old, new = p50[rev], p50["working tree"]
        print(f"| {agents} | {old['window']:.2f} / {new['window']:.2f} | {old['window'] / new['window']:.2f}x | "
              f"{old['build']:.2f} / {new['build']:.2f} | {old['build'] / new['build']:.2f}x |")


def compare_dataset(trees: dict[str, dict[str, ModuleType]], scenes: int) -> None:
    """Real scenes in file order through each tree's SceneBuilder (one per tree, as a training
    chunk or an evaluation holds it) on its own city maps: CPU ms per scene, outputs equal."""
    files = sorted((AV1 / "forecasting").glob("*.csv*"), key=lambda f: int(f.name.split(".")[0]))
    files = files[::DATASET_STRIDE][:scenes]
    sides = {}
    for name, mods in trees.items():
        sb, samples = mods["eqdrive_ros.core.scene_builder"], mods["eqdrive_ros.training.samples"]
        sides[name] = (sb, sb.SceneBuilder(sb.SceneConfig()), samples.LaneMaps(AV1 / "hd_map"),
                       mods["eqdrive_ros.data.argoverse1"])
    times: dict[str, list[float]] = {name: [] for name in sides}
    cities = []
    for path in files:
        out = []
        for name, (sb, builder, maps, av1) in sides.items():
            scene = av1.read_av1_csv(path)
            lane_map = maps.for_scene(scene)  # each city's map built once, untimed
            window = sb.window_from_scene(scene, builder.cfg)
            focal = window.eligible_focals(builder.cfg.min_valid_steps)
            t, batch = cpu_ms(lambda: builder.build(window, focal, lane_map))
            times[name].append(t)
            out.append(batch)
        assert same(*out), f"{path.name}: the scenes differ"
        cities.append(scene.city)
    switches = sum(a != b for a, b in zip(cities, cities[1:]))
    (old_name, old), (_, new) = times.items()
    print()
    print(f"{len(files)} real Argoverse 1 scenes in file order ({switches} switches between cities), CPU ms a scene, "
          f"every track seen at t0:")
    print()
    print(f"| | {old_name} | working tree | ratio |")
    print("|---|---|---|---|")
    for label, fn in (("mean", np.mean), ("p50", np.median)):
        print(f"| {label} | {fn(old):.2f} | {fn(new):.2f} | {fn(new) / fn(old):.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--baseline-rev", help="git revision whose scene code to time against the working tree's")
    ap.add_argument("--dataset-scenes", type=int, default=300,
                    help="with --baseline-rev: real scenes to build as a dataset does (0: none; needs ../shared)")
    args = ap.parse_args()
    if args.baseline_rev:
        compare_revisions(args.baseline_rev, args.cycles, args.dataset_scenes)
        return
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
