"""Does the forecaster's memory grow over many cycles? (figures, not asserts)

The node's forecaster as its parameters build it (``forecaster_from_params``: the shipped
model, short-history routing, ``model_split``), run ``--calls`` times on the node's batch of
real Argoverse 1 agents (bench_routing.py), each call on a random subset of 100 to all
rows (the batch shapes vary from cycle to cycle as the tracks come and go), with the
process's resident memory (VmRSS, MB = 2^20 bytes) printed ten times along the way.
``--fixed``: every call on the whole batch (one shape). ``--onnx-option``: an ONNX Runtime
session option set off for every session (``enable_mem_pattern``, ``enable_cpu_mem_arena``).

    PYTHONPATH=. .venv/bin/python bench/bench_memory.py [--calls 3000] [--fixed]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bench_routing import DATA, node_batch
from eqdrive_ros.core.params import defaults
from eqdrive_ros.history_routing import RoutedForecaster, forecaster_from_params

MIN_ROWS = 100  # the smallest random subset


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def switch_off(option: str) -> None:
    """Every ONNX Runtime session made from now on has ``option`` False."""
    import onnxruntime as ort

    base = ort.SessionOptions

    class Options(base):  # type: ignore[misc, valid-type]
        def __init__(self) -> None:
            super().__init__()
            setattr(self, option, False)

    ort.SessionOptions = Options


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--fixed", action="store_true", help="every call on the whole batch")
    ap.add_argument("--onnx-option", choices=("enable_mem_pattern", "enable_cpu_mem_arena"), action="append",
                    default=[], help="set this ONNX Runtime session option off (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    for option in args.onnx_option:
        switch_off(option)
    forecaster, _ = forecaster_from_params(defaults())
    main_model = forecaster.main if isinstance(forecaster, RoutedForecaster) else forecaster
    batch = node_batch(main_model, args.agents, DATA / "forecasting", DATA / "hd_map")
    rng = np.random.default_rng(args.seed)
    every = max(args.calls // 10, 1)
    print(f"{len(batch)} agents; {'one shape' if args.fixed else f'{MIN_ROWS}..{len(batch)} random rows'} per call; "
          f"ONNX options off: {', '.join(args.onnx_option) or 'none'}; RSS at start {rss_mb():.1f} MB")
    start = time.perf_counter()
    for i in range(args.calls):
        k = len(batch) if args.fixed else int(rng.integers(min(MIN_ROWS, len(batch)), len(batch) + 1))
        rows = np.sort(rng.choice(len(batch), k, replace=False))
        forecaster.predict(batch.select(rows))
        if (i + 1) % every == 0:
            print(f"{i + 1:6d} calls  RSS {rss_mb():7.1f} MB  ({time.perf_counter() - start:.0f} s)", flush=True)
    forecaster.close()


if __name__ == "__main__":
    main()
