"""The network's forward at a git revision against the working tree, in one run (figures).

Both revisions' ``eqdrive_ros`` are imported into one process (the older one under its own
module objects), each with the model shipped at its revision, and timed call for call,
interleaved, one thread: a slow spell of the machine hits both alike, so the ratio is
measured, not remembered. Backends: ``torch`` (the focal-only forward) and ``onnx`` (each
revision exports its own graph into a scratch cache). Batches: ``bench_model.py``'s
generated scenes and, with ``../shared`` present, the node's batch of real Argoverse 1
agents (``bench_routing.py``), both of ``--agents`` rows.

    PYTHONPATH=. .venv/bin/python bench/bench_revisions.py --rev 35b0957 [--backend onnx torch]
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Callable

import numpy as np
import torch

from bench_e2e import BASELINE_MODEL, ROOT, baseline_tree
from bench_model import synthetic_batch
from bench_routing import DATA

Inputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def import_tree(root: Path, names: tuple[str, ...] = ("eqdrive_ros.backends", "eqdrive_ros.model")
                ) -> dict[str, ModuleType]:
    """Import ``names`` of ``root``'s eqdrive_ros (by default the backends and checkpoint
    loading) and take its modules out of ``sys.modules`` again, so that another tree's
    package can be imported beside it."""
    for name in [k for k in sys.modules if k == "eqdrive_ros" or k.startswith("eqdrive_ros.")]:
        del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        for name in names:  # what is timed
            importlib.import_module(name)
        modules = {k: v for k, v in sys.modules.items() if k == "eqdrive_ros" or k.startswith("eqdrive_ros.")}
    finally:
        sys.path.remove(str(root))
    for name in modules:
        del sys.modules[name]
    return modules


def backend_of(modules: dict[str, ModuleType], checkpoint: Path, name: str, cache: Path) -> Callable[..., object]:
    model = modules["eqdrive_ros.model"].load_checkpoint(checkpoint)[0].eval()
    return modules["eqdrive_ros.backends"].make_backend(name, model, 1, cache)


def real_inputs(agents: int) -> Inputs | None:
    """The node's batch of real agents as the network's four input tensors (float32 metres,
    each scene relative to its own origin as the Forecaster passes it), or None without data."""
    if not (DATA / "forecasting").is_dir():
        return None
    from eqdrive_ros.inference import Forecaster, model_inputs
    from eqdrive_ros.resources import default_model_path
    from bench_routing import node_batch

    fc = Forecaster.from_checkpoint(default_model_path())
    batch = node_batch(fc, agents, DATA / "forecasting", DATA / "hd_map")
    inputs = model_inputs(batch)
    return inputs.agents, inputs.agent_mask, inputs.lanes, inputs.lane_mask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rev", default="HEAD", help="git revision to compare the working tree with (default HEAD)")
    ap.add_argument("--backend", nargs="+", choices=("torch", "onnx"), default=["onnx", "torch"])
    ap.add_argument("--agents", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as scratch:
        old_root = baseline_tree(args.rev, Path(scratch) / "rev")
        trees = {args.rev: (import_tree(old_root), old_root / BASELINE_MODEL),
                 "working tree": (import_tree(ROOT), ROOT / BASELINE_MODEL)}
        sys.path.insert(0, str(ROOT))  # the working tree's package for the batches
        batches = {"generated": synthetic_batch(trees["working tree"][0]["eqdrive_ros.model"]
                                                .load_checkpoint(ROOT / BASELINE_MODEL)[0].cfg, args.agents)[:4]}
        real = real_inputs(args.agents)
        if real is not None:
            batches["real agents"] = real
        print(f"one thread, {args.repeats} interleaved calls per cell, p50 / p90 ms; {args.rev} against the working tree")
        print()
        print(f"| backend | batch ({args.agents} rows) | {args.rev} | working tree | ratio (p50) |")
        print("|---|---|---|---|---|")
        for name in args.backend:
            runs = {label: backend_of(mods, ckpt, name, Path(scratch) / f"cache-{i}")
                    for i, (label, (mods, ckpt)) in enumerate(trees.items())}
            for what, inputs in batches.items():
                times: dict[str, list[float]] = {label: [] for label in runs}
                with torch.inference_mode():
                    for fn in runs.values():
                        for _ in range(3):
                            fn(*inputs)
                    for _ in range(args.repeats):
                        for label, fn in runs.items():
                            start = time.perf_counter()
                            fn(*inputs)
                            times[label].append((time.perf_counter() - start) * 1e3)
                cells = [f"{statistics.median(t):.1f} / {np.percentile(t, 90):.1f}" for t in times.values()]
                old, new = (statistics.median(t) for t in times.values())
                print(f"| {name} | {what} | {cells[0]} | {cells[1]} | {new / old:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
