"""How good is a re-based recent forecast ("prev") against a fresh one and constant velocity?

Over the cap the node answers an agent left out of a cycle with its own model forecast of
a recent cycle, re-based to t0 (eqdrive_ros/core/forecast_reuse.py, ``reuse_max_age_s``),
instead of the constant-velocity forecast. This scores both against the fresh forecast on
real scenes: the Argoverse 2 scenarios (50 observed steps, so a forecast of 0.1-0.5 s
before t0 has its full 2 s history too, and 60 future steps). Every vehicle seen at
every step from the oldest forecast's history to t0 + 3 s is scored, at t0 = the last
observed step, with the node's PredictorCore (same scene build, same model).

    PYTHONPATH=. .venv/bin/python bench/bench_reuse.py [--data DIR] [--model PT] [--max-age 5]

Prints minADE / minFDE / MR (2 m) at 3 s per forecast age, and the paired change of minFDE
against the fresh forecast (mean ± standard error over agents).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.core.forecast_kinds import CV
from eqdrive_ros.core.forecast_reuse import ModelForecast, rebase
from eqdrive_ros.core.predictor_core import NS_PER_S, CoreConfig, PredictorCore
from eqdrive_ros.data.directory import list_scene_sources, read_scene
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.resources import default_model_path

DEFAULT_DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "argoverse2" / "forecasting"
STEP_NS = NS_PER_S // 10
MISS_M = 2.0
MOVING_MPS = 1.0  # the moving rows: faster than this over the first future step


def scene_rows(path: Path, forecaster: Forecaster, max_age: int) -> dict[str, list[np.ndarray]]:
    """Per forecast age d = 0 .. max_age and "cv": [n, H, 1 + T_out, 2] forecasts at t0 of
    the fully seen vehicles, and "truth" [n, T_out, 2]."""
    scene = read_scene(path)
    cfg = forecaster.model.cfg
    t0 = scene.num_observed - 1
    first = t0 - max_age - cfg.t_in + 1
    if first < 0 or t0 + cfg.t_out >= scene.num_steps:
        return {}
    core = PredictorCore(forecaster, CoreConfig(max_agents=4096, max_tracks=4096, reuse_max_age_s=0.0))
    for k, lane in enumerate(scene.lanes or []):
        core.set_lane("scene", k, lane.xy, "map")
    ids = list(scene.track_ids)
    full = scene.valid[:, first:t0 + cfg.t_out + 1].all(axis=1)
    if scene.object_types is not None:
        full &= np.array([t == "vehicle" for t in scene.object_types])
    keep = [ids[i] for i in np.flatnonzero(full)]
    if not keep:
        return {}
    results = {}
    for t in range(first, t0 + 1):
        stamp = t * STEP_NS
        for i in np.flatnonzero(scene.valid[:, t]):
            core.on_track(ids[i], stamp, float(scene.xy[i, t, 0]), float(scene.xy[i, t, 1]), "map")
        if t >= t0 - max_age:
            results[t] = core.step(stamp)
    out: dict[str, list[np.ndarray]] = {}
    now = results[t0]
    where = {tid: k for k, tid in enumerate(now.track_ids)}
    rows = [where[tid] for tid in keep if tid in where]
    keep = [now.track_ids[r] for r in rows]
    position = now.xy[rows, 0, 0]  # [n, 2] at t0
    for d in range(max_age + 1):
        res = results[t0 - d]
        at = {tid: k for k, tid in enumerate(res.track_ids)}
        fc = [ModelForecast((t0 - d) * STEP_NS, res.xy[at[tid]], res.probs[at[tid]]) for tid in keep]
        out[str(d)] = [np.stack([rebase(f, t0 * STEP_NS, STEP_NS, p) for f, p in zip(fc, position)])]
    window = core.buffer.window(t0 * STEP_NS)
    win_rows = [window.track_ids.index(tid) for tid in keep]
    out[CV] = [core.cheap_forecast(window, np.array(win_rows))[0]]
    index = [ids.index(tid) for tid in keep]
    out["truth"] = [scene.xy[index, t0 + 1:t0 + cfg.t_out + 1]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=None, help="Argoverse 2 scenario folders (default: the shared data's)")
    ap.add_argument("--model", type=Path, default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--max-age", type=int, default=5, help="oldest forecast, in 0.1 s steps")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    if args.data is None:
        if not DEFAULT_DATA.is_dir():  # `make bench` on a machine without the shared data
            print(f"skipped: no Argoverse 2 scenarios at {DEFAULT_DATA.resolve()} (../shared/data/README.md)")
            return 0
        args.data = DEFAULT_DATA
    if not args.data.is_dir():
        print(f"no Argoverse 2 scenarios at {args.data}: pass --data DIR", file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    forecaster = Forecaster.from_checkpoint(args.model or default_model_path())
    rows: dict[str, list[np.ndarray]] = {}
    sources = list_scene_sources(args.data)
    for path in sources:
        for key, value in scene_rows(path, forecaster, args.max_age).items():
            rows.setdefault(key, []).extend(value)
    if not rows:
        print("no scene had the history and future this needs", file=sys.stderr)
        return 1
    truth = np.concatenate(rows.pop("truth"))  # [n, T_out, 2]
    forecasts = {key: np.concatenate(v)[:, :, 1:] for key, v in rows.items()}  # [n, H, T_out, 2]
    start = np.concatenate(rows["0"])[:, 0, 0]  # [n, 2] at t0
    moving = np.linalg.norm(truth[:, 0] - start, axis=-1) / 0.1 > MOVING_MPS  # first future step
    print(f"{len(truth)} vehicles of {len(sources)} scenarios ({moving.sum()} moving faster than "
          f"{MOVING_MPS:g} m/s), scored at t0 = the last observed step, 3 s")
    for name, rows_of in (("all vehicles", np.ones(len(truth), bool)), (f"moving > {MOVING_MPS:g} m/s", moving)):
        print(f"\n{name} ({rows_of.sum()}):\n")
        print("| forecast | minADE | minFDE | MR | Δ minFDE vs fresh (paired) |")
        print("|---|---|---|---|---|")
        fresh = None
        for key in [str(d) for d in range(args.max_age + 1)] + [CV]:
            err = np.linalg.norm(forecasts[key][rows_of] - truth[rows_of, None], axis=-1)  # [n, H, T_out]
            fde = err[..., -1].min(axis=1)
            ade = err.mean(-1).min(axis=1)
            fresh = fde if fresh is None else fresh
            diff = fde - fresh
            label = ("fresh (this cycle)" if key == "0" else
                     "constant velocity" if key == CV else f"{int(key) / 10:.1f} s old, re-based")
            delta = "–" if key == "0" else f"{diff.mean():+.3f} ± {diff.std(ddof=1) / np.sqrt(len(diff)):.3f} m"
            print(f"| {label} | {ade.mean():.3f} | {fde.mean():.3f} | {(fde > MISS_M).mean():.3f} | {delta} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
