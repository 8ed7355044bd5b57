"""What inference settings cost the node's forward (figures, not asserts).

Times the shipped model on the node's batch from real Argoverse 1 scenes (bench_routing.py:
every track seen at t0 with at least 2 observed steps, the first ``--agents`` rows) with
the checkpoint's own inference settings and with each ``--variant``, interleaved in one
run (a slow spell hits every variant alike), one thread, one call per cycle (no split).
``--synthetic``: bench_model.py's generated scenes instead (the issue's figure), the
focal-only network alone.

    PYTHONPATH=. .venv/bin/python bench/bench_settings.py \\
        --variant mid:goal_select_midpoints=true,goal_select_moves=64 [--backend onnx]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from bench_model import synthetic_batch
from bench_routing import DATA, node_batch
from eqdrive_ros.backends import make_backend
from eqdrive_ros.inference import Forecaster, apply_inference_settings
from eqdrive_ros.model import load_checkpoint
from eqdrive_ros.model.config import INFERENCE_KEYS
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.resources import default_model_path


def parse_variant(text: str) -> tuple[str, dict[str, object]]:
    """'name:key=value,key=value' -> (name, the inference settings; values as ``--set`` reads them)."""
    name, _, body = text.partition(":")
    overrides = parse_settings([item for item in body.split(",") if item])
    bad = sorted(set(overrides) - set(INFERENCE_KEYS))
    if bad:
        raise SystemExit(f"--variant {text}: {bad} are not inference settings ({', '.join(INFERENCE_KEYS)})")
    return name, overrides


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=V[,KEY=V]",
                    help="inference settings to time beside the checkpoint's own (repeatable)")
    ap.add_argument("--model", type=Path, default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--backend", choices=("onnx", "torch"), default="onnx")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--synthetic", action="store_true",
                    help="time bench_model.py's generated batch of --agents scenes (focal-only network) instead")
    ap.add_argument("--data", type=Path, default=DATA / "forecasting")
    ap.add_argument("--map", type=Path, default=DATA / "hd_map")
    args = ap.parse_args()
    torch.set_num_threads(1)
    path = args.model or default_model_path()
    variants = [("checkpoint's settings", {})] + [parse_variant(v) for v in args.variant]
    runs, closers = {}, []
    for name, overrides in variants:
        model = load_checkpoint(path)[0]
        apply_inference_settings(model, overrides)
        if args.synthetic:
            backend = make_backend(args.backend, model, 1)
            tensors = synthetic_batch(model.cfg, args.agents)[:4]
            runs[name] = lambda b=backend, t=tensors: b(*t)
        else:
            fc = Forecaster(model, backend=args.backend, threads=1)
            closers.append(fc)
            runs[name] = fc.predict
    if args.synthetic:
        print(f"{args.agents} generated scenes (bench_model.py); {path.name}, backend {args.backend}, 1 thread")
        batch = None
    else:
        batch = node_batch(closers[0], args.agents, args.data, args.map)
        print(f"{len(batch)} agents of real Argoverse 1 scenes; {path.name}, backend {args.backend}, 1 thread")
    call = (lambda fn: fn()) if args.synthetic else (lambda fn: fn(batch))
    with torch.inference_mode():
        for fn in runs.values():  # warm up every session
            for _ in range(3):
                call(fn)
    times: dict[str, list[float]] = {name: [] for name in runs}
    with torch.inference_mode():
        for _ in range(args.repeats):
            for name, fn in runs.items():
                start = time.perf_counter()
                call(fn)
                times[name].append((time.perf_counter() - start) * 1e3)
    base = statistics.median(times[variants[0][0]])
    for (name, overrides), ts in zip(variants, times.values()):
        p50 = statistics.median(ts)
        what = ", ".join(f"{k}={v}" for k, v in overrides.items()) or "-"
        print(f"{name:24s} p50 {p50:6.1f} ms  p90 {np.percentile(ts, 90):6.1f} ms  ({p50 / base:.2f}x)  {what}")
    for fc in closers:
        fc.close()


if __name__ == "__main__":
    main()
