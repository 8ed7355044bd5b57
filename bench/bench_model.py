"""Benchmark the EqDrive model on this CPU (figures, not asserts).

Prints the parameter table, inference forward p50/p90 (ms) at several batch sizes under
``torch.inference_mode()``, and the training step time (forward + backward + AdamW) at
batch 64. Optionally a torch.profiler table of the B=64 inference forward.

``--backend`` also times what the node runs (backends.py): the focal-only forward in
torch and with ONNX Runtime, each beside the full forward in the same run (ratios).

    PYTHONPATH=. .venv/bin/python bench/bench_model.py [--threads 2] [--profile] [--paper]
    PYTHONPATH=. .venv/bin/python bench/bench_model.py --threads 1 --batches 128 --backend both

The architecture is the shipped model's (its checkpoint's config, random weights);
``--paper`` takes ``EqDriveConfig()`` instead, ``--set`` overrides either. A third of the
lane slots are valid, as on real Argoverse 1 scenes (3.3 candidates of 10 on average).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from eqdrive_ros.model import EqDrive, EqDriveConfig, eqdrive_loss, parameter_summary


LANE_FRACTION = 0.33  # valid lane candidates per slot on the real scenes (model card)


def synthetic_batch(cfg: EqDriveConfig, B: int, seed: int = 0, lane_fraction: float = LANE_FRACTION):
    g = torch.Generator().manual_seed(seed)
    A, T, L, K = cfg.num_agents, cfg.t_in, cfg.num_lanes, cfg.lane_points
    start = torch.randn(B, A, 1, 2, generator=g) * 15.0
    vel = torch.randn(B, A, 1, 2, generator=g) * 1.0
    steps = torch.arange(T + cfg.t_out, dtype=torch.float32)[None, None, :, None]
    full = start + vel * steps + 0.05 * torch.randn(B, A, T + cfg.t_out, 2, generator=g).cumsum(2)
    origin = full[:, :1, T - 1:T]
    full = full - origin
    agents, future = full[:, :, :T], full[:, :, T:]
    agent_mask = torch.rand(B, A, T, generator=g) > 0.1
    agent_mask[:, 0, -1] = True
    lane_start = torch.randn(B, L, 1, 2, generator=g) * 20.0
    lane_dir = torch.nn.functional.normalize(torch.randn(B, L, 1, 2, generator=g), dim=-1)
    lanes = lane_start + lane_dir * torch.linspace(-40, 40, K)[None, None, :, None]
    lane_mask = torch.rand(B, L, generator=g) < lane_fraction
    lane_mask[:, 0] = True
    future_mask = torch.ones(B, A, cfg.t_out, dtype=torch.bool)
    return agents, agent_mask, lanes, lane_mask, future, future_mask


def timed(fn, repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def time_backends(model: EqDrive, args: argparse.Namespace) -> None:
    """p50 of the full forward, the focal-only forward in torch and (with onnx) in ONNX
    Runtime, interleaved per repeat so that all three see the same machine load."""
    import tempfile

    from eqdrive_ros.backends import make_backend

    names = ["torch", "onnx"] if args.backend == "both" else [args.backend]
    with tempfile.TemporaryDirectory() as scratch:
        shipped = not args.paper and not args.set
        backends = {n: make_backend(n, model, args.threads, None if shipped else scratch) for n in names}
        print("\nfocal-only inference (what the node runs), p50 ms, interleaved repeats:")
        print(f"{'B':>5} {'full fwd':>9} " + " ".join(f"{n + ' focal':>12}" for n in names) + "   ratios to full")
        for B in args.batches:
            batch = synthetic_batch(model.cfg, B)[:4]
            fns = {"full": lambda: model(*batch), **{n: (lambda b=b: b(*batch)) for n, b in backends.items()}}
            times: dict[str, list[float]] = {k: [] for k in fns}
            with torch.inference_mode():
                for fn in fns.values():
                    for _ in range(3):
                        fn()
                for _ in range(args.repeats):
                    for k, fn in fns.items():
                        t0 = time.perf_counter()
                        fn()
                        times[k].append((time.perf_counter() - t0) * 1e3)
            p50 = {k: statistics.median(v) for k, v in times.items()}
            ratios = " ".join(f"{n} {p50[n] / p50['full']:.2f}" for n in names)
            print(f"{B:>5} {p50['full']:>9.2f} " + " ".join(f"{p50[n]:>12.2f}" for n in names) + f"   {ratios}")


def print_profile(model: EqDrive, cfg: EqDriveConfig) -> None:
    """A torch.profiler table of the B=64 inference forward, with the model's stage labels."""
    from torch.profiler import ProfilerActivity, profile
    model.eval()
    model.profile_sections = True
    batch = synthetic_batch(cfg, 64)
    n = 10
    with torch.inference_mode():
        for _ in range(5):
            model(*batch[:4])
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(n):
                model(*batch[:4])
    model.profile_sections = False
    events = prof.key_averages()
    print("\nforward stages at B=64 (torch.profiler, inflated by profiling overhead):")
    for e in events:
        if e.key.startswith("eqdrive."):
            print(f"  {e.key[8:]:12s} {e.cpu_time_total / n / 1e3:6.2f} ms")
    print(events.table(sort_by="self_cpu_time_total", row_limit=25))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16, 64, 128])
    ap.add_argument("--train-batch", type=int, default=64)
    ap.add_argument("--profile", action="store_true", help="print a torch.profiler table (B=64 inference)")
    ap.add_argument("--members", type=int, default=3, help="also time an ensemble of this many models (1: no)")
    ap.add_argument("--tune-malloc", action="store_true",
                    help="eqdrive_ros.model.runtime.tune_malloc() first (keeps freed memory mapped)")
    ap.add_argument("--paper", action="store_true", help="EqDriveConfig() instead of the shipped model's config")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an EqDriveConfig field (repeatable), e.g. --set decoder_layers=1")
    ap.add_argument("--backend", choices=("torch", "onnx", "both"),
                    help="also time the node's focal-only inference in this backend (both: torch and onnx)")
    ap.add_argument("--no-train", action="store_true", help="skip the training-step timing")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.tune_malloc:
        from eqdrive_ros.model.runtime import tune_malloc
        print(f"tune_malloc: {tune_malloc()}")
    torch.manual_seed(0)

    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        if not hasattr(EqDriveConfig(), key):
            ap.error(f"--set {item}: EqDriveConfig has no field {key!r}")
        default = getattr(EqDriveConfig(), key)
        overrides[key] = (value.lower() in ("1", "true", "yes")) if isinstance(default, bool) else type(default)(value)
    base = EqDriveConfig()
    if not args.paper:
        from eqdrive_ros.model import load_checkpoint
        from eqdrive_ros.resources import default_model_path
        base = load_checkpoint(default_model_path())[0].cfg
        print(f"architecture of {default_model_path()}")
    cfg = base.replace(**overrides)
    model = EqDrive(cfg)
    if not args.paper:  # the shipped weights where the architecture is the shipped one (ONNX graph cache)
        from eqdrive_ros.inference import apply_inference_settings
        from eqdrive_ros.model.config import INFERENCE_KEYS

        if all(k in INFERENCE_KEYS for k in overrides):
            model = load_checkpoint(default_model_path())[0]
            apply_inference_settings(model, overrides)
    n_params = sum(p.numel() for p in model.parameters())
    print(parameter_summary(model))
    print(f"\nparameters: {n_params:,} ({n_params / 1e6:.3f} M)  threads: {torch.get_num_threads()}")

    model.eval()
    print("\ninference forward (torch.inference_mode, eval):")
    print(f"{'B':>5} {'p50 ms':>9} {'p90 ms':>9} {'scenes/s':>10}")
    for B in args.batches:
        batch = synthetic_batch(cfg, B)
        with torch.inference_mode():
            ts = timed(lambda: model(*batch[:4]), args.repeats, warmup=5)
        p50 = statistics.median(ts)
        print(f"{B:>5} {p50:>9.2f} {pct(ts, 0.9):>9.2f} {B / p50 * 1e3:>10.0f}")

    if args.backend:
        time_backends(model, args)

    if args.members > 1:  # an ensemble: members one after another + the pooled mode selection
        import numpy as np

        from eqdrive_ros.ensemble import select_modes

        members = [model] + [EqDrive(cfg).eval() for _ in range(args.members - 1)]
        batch = synthetic_batch(cfg, 64)

        def ensemble() -> None:
            outs = [m(*batch[:4]) for m in members]
            traj = np.concatenate([o.traj[:, 0].numpy() for o in outs], axis=1)
            probs = np.concatenate([o.probs.numpy() for o in outs], axis=1) / len(outs)
            select_modes(traj, probs, cfg.num_modes)

        with torch.inference_mode():
            ts = timed(ensemble, args.repeats, warmup=3)
        print(f"\nensemble of {args.members} at B=64 (forwards + pooled mode selection): p50 "
              f"{statistics.median(ts):.2f} ms, p90 {pct(ts, 0.9):.2f} ms")

    if args.profile:
        print_profile(model, cfg)
    if args.no_train:
        return
    model.train()
    B = args.train_batch
    batch = synthetic_batch(cfg, B, seed=1)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-2)

    def fwd_only() -> None:
        model(*batch[:4])

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        out = model(*batch[:4], focal_future=batch[4][:, 0])
        loss = eqdrive_loss(out, batch[4], batch[5], cfg.beta, cfg=cfg).total
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    ts_f = timed(fwd_only, max(10, args.repeats // 2), warmup=3)
    ts = timed(step, max(10, args.repeats // 2), warmup=3)
    p50 = statistics.median(ts)
    print(f"\ntraining (train mode, dropout {cfg.dropout}) at B={B}: forward with autograd p50 "
          f"{statistics.median(ts_f):.1f} ms; step (fwd+bwd+clip+AdamW) p50 {p50:.1f} ms, "
          f"p90 {pct(ts, 0.9):.1f} ms  (~{B / p50 * 1e3:.0f} samples/s)")


if __name__ == "__main__":
    main()
