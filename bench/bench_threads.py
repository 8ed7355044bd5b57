"""What running two network calls at once costs on this machine (figures, not asserts).

The node splits its batch over two threads (``model_split`` 2, and short-history routing
balanced over them): ONNX Runtime releases the GIL, so the parts run at once on the two
cores. This times, on the node's batch of real Argoverse 1 agents (bench_routing.py), one
thread per ONNX Runtime call, interleaved repeats in one run:

* one call of all ``--agents`` rows, and one call of half of them alone;
* two half calls at once, into one session (what ``model_split`` does) and into two;
* the routed layout (bench_routing.py's short rows plus main rows up to half the batch on
  one thread, the other half of the main rows on the other) and its first thread alone.

p50 / p90 / max per layout: the tail of the two-at-once rows against the one-call rows is
what a second busy core costs a cycle, before any tracker or planner wants the cores.

    PYTHONPATH=. .venv/bin/python bench/bench_threads.py [--agents 128] [--repeats 30]
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np
import torch

from bench_routing import DATA, node_batch
from eqdrive_ros.history_routing import observed_steps
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.resources import default_model_path, default_short_history_model_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    main_fc = Forecaster.from_checkpoint(default_model_path(), backend="onnx", threads=1)
    second = Forecaster.from_checkpoint(default_model_path(), backend="onnx", threads=1)  # its own session
    short_fc = Forecaster.from_checkpoint(default_short_history_model_path(), backend="onnx", threads=1)
    batch = node_batch(main_fc, args.agents, DATA / "forecasting", DATA / "hd_map")
    n = len(batch)
    half = n // 2
    first, last = batch.select(np.arange(half)), batch.select(np.arange(half, n))
    is_short = observed_steps(batch) < main_fc.model.cfg.t_in
    rows_short, rows_main = np.flatnonzero(is_short), np.flatnonzero(~is_short)
    lead = max(half - len(rows_short), 0)  # as RoutedForecaster balances them
    short_rows, lead_rows = batch.select(rows_short), batch.select(rows_main[:lead])
    rest_rows = batch.select(rows_main[lead:])
    pool = ThreadPoolExecutor(max_workers=1)

    def at_once(here: Callable[[], object], there: Callable[[], object]) -> None:
        pending = pool.submit(there)
        here()
        pending.result()

    def routed_first() -> None:
        short_fc.predict_one_call(short_rows)
        if lead:
            main_fc.predict_one_call(lead_rows)

    layouts: dict[str, Callable[[], object]] = {
        f"one call of {n}": lambda: main_fc.predict_one_call(batch),
        f"one call of {half}, alone": lambda: main_fc.predict_one_call(first),
        f"2 x {half} at once, one session": lambda: at_once(lambda: main_fc.predict_one_call(first),
                                                            lambda: main_fc.predict_one_call(last)),
        f"2 x {half} at once, two sessions": lambda: at_once(lambda: main_fc.predict_one_call(first),
                                                             lambda: second.predict_one_call(last)),
        f"routed: {len(rows_short)} short + {lead} | {n - len(rows_short) - lead}":
            lambda: at_once(routed_first, lambda: main_fc.predict_one_call(rest_rows)),
        "routed first thread alone": routed_first,
    }
    print(f"{n} agents of real Argoverse 1 scenes ({len(rows_short)} with a short history); ONNX Runtime, "
          f"one thread per call; {args.repeats} interleaved repeats")
    for fn in layouts.values():  # warm up every session and shape
        for _ in range(3):
            fn()
    times: dict[str, list[float]] = {name: [] for name in layouts}
    for _ in range(args.repeats):
        for name, fn in layouts.items():
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    for name, ts in times.items():
        print(f"{name:36s} p50 {statistics.median(ts):6.1f} ms  p90 {np.percentile(ts, 90):6.1f}  max {max(ts):6.1f}")
    pool.shutdown()
    for fc in (main_fc, second, short_fc):
        fc.close()


if __name__ == "__main__":
    main()
