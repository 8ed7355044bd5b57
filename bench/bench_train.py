"""Training throughput and memory, and what a full-dataset epoch would take (prints
figures; not a test).

On the shared Argoverse 1 scenes with the HD map: the feature cache build (scenes/s and
samples/s with the worker processes), training steps at batch 128 and 512 (samples/s,
forward + backward + clip + AdamW, the shipped model's config), peak resident memory of
this process and of the cache workers, and the projected wall time of one epoch over the
full Argoverse 1 training split (205,942 scenes) from those figures. ``--device cuda``
prints the same figures on a GPU.

    python bench/bench_train.py [--scenes 400] [--workers 2] [--device auto]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.inference import model_inputs, scene_config_for
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.model.loss import eqdrive_loss
from eqdrive_ros.training.device import resolve_device
from eqdrive_ros.training.samples import build_samples
from eqdrive_ros.data.directory import list_scene_sources

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "argoverse1"
FULL_AV1_TRAIN_SCENES = 205_942
GRAD_CLIP = 5.0


def peak_rss_mb(who: int) -> float:
    """Peak RSS (MB) of this process or of its largest waited-for child (Linux: KiB)."""
    return resource.getrusage(who).ru_maxrss / 1024


def train_steps(samples, device: torch.device, batch: int, steps: int, warmup: int = 2) -> float:
    """Samples/s of full training steps at ``batch`` on ``device``."""
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig()).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    times = []
    for i in range(warmup + steps):
        rows = np.sort(rng.choice(len(samples), size=min(batch, len(samples)), replace=False))
        start = time.perf_counter()
        x = model_inputs(samples.batch, rows).to(device)
        out = model(x.agents, x.agent_mask, x.lanes, x.lane_mask, focal_future=x.future[:, 0])
        loss = eqdrive_loss(out, x.future, x.future_mask, model.cfg.beta, cfg=model.cfg).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return len(rows) / float(np.median(times))


RSS_CHILD = """
import sys, numpy as np
from pathlib import Path
from eqdrive_ros.inference import model_inputs, scene_config_for
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.training.samples import cached_samples
data, hd_map, cache, fmt, steps = sys.argv[1:6]
samples = cached_samples([Path(data)], Path(hd_map), scene_config_for(EqDriveConfig()), Path(cache),
                         workers=2, progress=False, cache_format=fmt)
train = samples.subset(np.flatnonzero(~samples.is_focal | samples.is_focal))  # every row, as the trainer's subset
rng = np.random.default_rng(0)
for _ in range(int(steps)):  # read batches the way the trainer does (the model is not the point here)
    x = model_inputs(train.batch, np.sort(rng.choice(len(train), 128, replace=False)))
status = {l.split(":")[0]: int(l.split()[1]) for l in open("/proc/self/status") if l.split(":")[0] in
          ("VmHWM", "RssAnon", "RssFile")}  # KiB: peak RSS; now: private memory, mapped file pages
print(len(samples), status["VmHWM"] / 1024, status["RssAnon"] / 1024, status["RssFile"] / 1024)
"""


def trainer_rss(cache_dir: Path, fmt: str, steps: int) -> tuple[int, float, float, float]:
    """(samples, peak RSS, private RSS, file-backed RSS; MB) of a process that opens the
    cache (built before) and reads ``steps`` random training batches from it."""
    import subprocess

    args = [str(SHARED / "forecasting"), str(SHARED / "hd_map"), str(cache_dir), fmt, str(steps)]
    subprocess.run([sys.executable, "-c", RSS_CHILD, *args], check=True, capture_output=True)  # build the cache
    out = subprocess.run([sys.executable, "-c", RSS_CHILD, *args], check=True, capture_output=True, text=True).stdout
    n, peak, anon, file = out.split()
    return int(n), float(peak), float(anon), float(file)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=400, help="scenes to build the cache from")
    ap.add_argument("--workers", type=int, default=None, help="cache worker processes (default: CPU count)")
    ap.add_argument("--steps", type=int, default=8, help="timed training steps per batch size")
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 512])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--no-rss", dest="rss", action="store_false",
                    help="skip the trainer-memory comparison of the two cache formats (all shared scenes)")
    args = ap.parse_args()
    if not (SHARED / "forecasting").is_dir():
        print(f"skipped: {SHARED} not found (real data lives in ../shared/data beside the repo)")
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    sources = list_scene_sources(SHARED / "forecasting", limit=args.scenes)
    cfg = scene_config_for(EqDriveConfig())
    start = time.perf_counter()
    samples = build_samples(sources, SHARED / "hd_map", cfg, workers=args.workers, progress=False)
    build_s = time.perf_counter() - start
    per_scene = len(samples) / len(sources)
    sample_bytes = sum(getattr(samples.batch, f).nbytes for f in ("agents", "agent_mask", "lanes", "lane_mask",
                                                                   "future", "future_mask")) / len(samples)
    print(f"device {device}; torch threads {torch.get_num_threads()}; {len(sources)} scenes (HD map)")
    print()
    print(f"feature cache: {len(sources)} scenes -> {len(samples)} samples in {build_s:.1f} s: "
          f"{len(sources) / build_s:.1f} scenes/s, {len(samples) / build_s:.0f} samples/s "
          f"({per_scene:.1f} samples per scene, {sample_bytes / 1024:.1f} KiB per sample)")
    rates = {}
    for b in args.batches:
        rates[b] = train_steps(samples, device, b, args.steps)
        print(f"training steps at batch {b}: {rates[b]:.0f} samples/s")
    print(f"peak RSS: this process {peak_rss_mb(resource.RUSAGE_SELF):.0f} MB, cache workers (largest) "
          f"{peak_rss_mb(resource.RUSAGE_CHILDREN):.0f} MB")
    full_samples = FULL_AV1_TRAIN_SCENES * per_scene
    print()
    print(f"projected for the full Argoverse 1 training split ({FULL_AV1_TRAIN_SCENES:,} scenes, ~{full_samples:,.0f} "
          f"samples, ~{full_samples * sample_bytes / 1e9:.1f} GB of features):")
    print(f"  cache build once: {FULL_AV1_TRAIN_SCENES / (len(sources) / build_s) / 3600:.1f} h with "
          f"{args.workers or 'all'} workers here")
    for b, r in rates.items():
        print(f"  one epoch at batch {b}: {full_samples / r / 3600:.1f} h")
    if args.rss:
        import tempfile

        print()
        print("peak RSS of a process that opens the feature cache of all shared scenes and reads 200 random "
              "training batches of 128:")
        with tempfile.TemporaryDirectory(prefix="eqdrive-bench-cache-") as tmp:
            for fmt in ("npz", "shards"):
                n, peak, anon, file = trainer_rss(Path(tmp), fmt, 200)
                print(f"  {fmt:6s}: peak {peak:,.0f} MB for {n:,} samples; at the end {anon:,.0f} MB private "
                      f"+ {file:,.0f} MB of mapped file pages (page cache: reclaimed under memory pressure)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
