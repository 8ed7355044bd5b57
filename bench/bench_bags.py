"""Bag tool throughput on real Argoverse 1 scenes (prints figures; not a test).

Converts N scenes of ../shared/data/argoverse1 into one bag (--concat), replays it through
the node's logic offline at the scored ticks, and scores it: scenes/s for each stage and
the end-to-end wall time. ``--scenes 0`` runs all of them (3,087 here; target <= 10 min).

    python bench/bench_bags.py [--scenes 500]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

from eqdrive_ros.bags.converter import convert
from eqdrive_ros.bags.offline import replay_offline
from eqdrive_ros.bags.reader import SceneBag
from eqdrive_ros.bags.scoring import METHOD, score
from eqdrive_ros.bags.topics import PREDICTIONS
from eqdrive_ros.bags.writer import BagWriter
from eqdrive_ros.core.params import defaults, offline_core_config
from eqdrive_ros.core.predictor_core import PredictorCore
from eqdrive_ros.data.directory import list_scene_sources
from eqdrive_ros.history_routing import forecaster_from_params

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "argoverse1"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=500, help="AV1 scenes to use (0 = all)")
    ap.add_argument("--data", type=Path, default=SHARED)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ticks", choices=("scored", "all"), default="scored",
                    help="offline replay ticks: only the scored cycles (default) or every 0.1 s")
    args = ap.parse_args()
    if not (args.data / "forecasting").is_dir():
        print(f"skipped: no Argoverse 1 data at {args.data}")
        return 0
    torch.set_num_threads(args.threads)
    sources = list_scene_sources(args.data / "forecasting", limit=args.scenes or None)
    with tempfile.TemporaryDirectory() as tmp:
        scenes = Path(tmp) / "scenes"
        scenes.mkdir()
        for src in sources:  # a folder holding just these scenes (symlinks)
            (scenes / src.name).symlink_to(src.resolve())
        bag, rec = Path(tmp) / "av1.bag", Path(tmp) / "av1.predictions"
        t0 = time.perf_counter()
        result = convert([scenes], bag, args.data / "navmap", concat=True, progress=False)
        t1 = time.perf_counter()
        values = defaults()  # as `eqdrive-bag replay --offline` with the node's defaults (short-history routing)
        core = PredictorCore(forecaster_from_params(values)[0], offline_core_config(values))
        with SceneBag(bag) as b, BagWriter(rec, [PREDICTIONS]) as w:
            stats = replay_offline(b, core, w, ticks=args.ticks, progress=False)
        t2 = time.perf_counter()
        report = score(rec, bag)
        t3 = time.perf_counter()
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
    n = result.scenes
    print(f"{n} AV1 scenes ({result.messages:,} messages, bag {size_mb:.1f} MB), torch threads {args.threads}")
    print()
    print("| stage | wall s | scenes/s |")
    print("|---|---|---|")
    for name, dt in (("convert (--concat)", t1 - t0), (f"replay --offline --ticks {args.ticks}", t2 - t1),
                     ("score", t3 - t2), ("end to end", t3 - t0)):
        print(f"| {name} | {dt:.1f} | {n / dt:.1f} |")
    summary = report.report.summary[METHOD]
    print()
    print(f"{stats.cycles} cycles, {stats.predicted_agents:,} agent predictions; scored {len(report.report.scene_ids)} "
          f"scenes: minADE {summary['minADE']:.3f} minFDE {summary['minFDE']:.3f} MR {summary['MR']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
