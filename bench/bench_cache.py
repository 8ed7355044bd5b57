"""Feature-cache build speed on the shared Argoverse 1 scenes (prints figures; not a test).

Reads every scene, builds every full-length-track sample with the navmap lanes, in
parallel worker processes, without using an existing cache.

    python bench/bench_cache.py [--limit N] [--workers W]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.data.directory import list_scene_sources
from eqdrive_ros.training.samples import build_samples

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "argoverse1"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--limit", type=int)
    ap.add_argument("--workers", type=int)
    args = ap.parse_args()
    if not (SHARED / "forecasting").is_dir():
        print(f"skipped: {SHARED} not found (real data lives in ../shared/data beside the repo)")
        return
    sources = list_scene_sources(SHARED / "forecasting", limit=args.limit)
    start = time.perf_counter()
    samples = build_samples(sources, SHARED / "navmap", SceneConfig(), workers=args.workers, progress=False)
    seconds = time.perf_counter() - start
    print(f"feature cache: {len(sources)} scenes -> {len(samples)} samples in {seconds:.1f} s "
          f"({len(sources) / seconds:.0f} scenes/s, {len(samples.skipped)} skipped); target <= 120 s for 3,000 scenes")


if __name__ == "__main__":
    main()
