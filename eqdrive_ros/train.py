"""``eqdrive-train``: train EqDrive on Argoverse scenes (thin CLI over training/).

Examples::

    eqdrive-train --summary                                 # parameter table, paper config
    eqdrive-train --data ../shared/data/argoverse1/forecasting \\
                  --map ../shared/data/argoverse1/hd_map --out runs/av1
    eqdrive-train --config config/train_av1.yaml            # the shipped model's recipe
    torchrun --nproc-per-node 2 -m eqdrive_ros.train --config config/train_av1.yaml
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from eqdrive_ros.inference import scene_config_for
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.errors import UsageError
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.model.summary import parameter_summary
from eqdrive_ros.training.device import DEVICE_HELP, resolve_device
from eqdrive_ros.training.distillation import resolve_teachers
from eqdrive_ros.training.distributed import barrier, init_distributed, shutdown_distributed
from eqdrive_ros.training.samples import CACHE_FORMATS, SHARDED_ABOVE_SCENES, cached_samples
from eqdrive_ros.training.shards import SHARD_SCENES, in_memory_copy
from eqdrive_ros.training.fold_jobs import follow_parent
from eqdrive_ros.training.cross_validation import CrossValConfig, prepare_folds, train_folds, write_cv_curve
from eqdrive_ros.training.split import DEFAULT_CELL_M, SPLITS
from eqdrive_ros.training.trainer import TrainConfig, Trainer

LOG = logging.getLogger("eqdrive_ros.train")

RUN_KEYS = ("data", "map", "out", "cache_dir", "workers", "limit", "cache_format", "shard_scenes")


def load_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise UsageError(f"config file not found: {path}") from None
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a mapping of settings at the top level")
    known = set(RUN_KEYS) | {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise UsageError(f"{path}: unknown setting(s) {unknown}; known: {sorted(known)}")
    return data


def _seed_list(text: str) -> tuple[int, ...]:
    """``1,2,3`` -> (1, 2, 3), for argparse (its error message names the flag)."""
    try:
        seeds = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integer seeds") from None
    if any(s < 0 for s in seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: seeds are not negative")
    return seeds


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eqdrive-train",
        description="Train the EqDrive forecaster. Settings come from --config YAML, then flags.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1] if __doc__ else None,
    )
    p.add_argument("--config", type=Path, help="YAML file with run and TrainConfig settings")
    p.add_argument("--data", type=Path, action="append", help="scene directory (repeatable)")
    p.add_argument("--map", type=Path,
                   help="map folder: Argoverse 1 HD map (lane centerlines GeoJSON or vector-map XML) or the "
                   "road-level navmap (<CITY>.json), detected from the files (for AV1 scenes)")
    p.add_argument("--out", type=Path, help="run directory: checkpoints, logs (default runs/eqdrive)")
    p.add_argument("--cache-dir", type=Path, help="feature cache directory (default <out>/../cache)")
    p.add_argument("--workers", type=int, help="processes that build the samples (default: CPU count)")
    p.add_argument("--cache-format", choices=CACHE_FORMATS,
                   help="feature cache: 'npz' (one file, loaded into memory), 'shards' (memory-mapped shards, "
                        "built in parallel, resumable after a kill) or 'auto' (the default: shards above "
                        f"{SHARDED_ABOVE_SCENES:,} scenes)")
    p.add_argument("--shard-scenes", type=int, help=f"scenes per cache shard (default {SHARD_SCENES}); under "
                   "torchrun each rank reads its own shards")
    p.add_argument("--limit", type=int, help="use only the first N scenes")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--weight-decay", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--val-fraction", type=float, help="share of scenes held out for validation (0: train on every "
                   "scene for the fixed --epochs, no validation, best.pt = the final weights: how the shipped model "
                   "is trained once --folds has cross-validated the recipe)")
    p.add_argument("--split", choices=SPLITS,
                   help="how scenes are held out: 'place' (default; by the focal agent's 500 m grid cell, "
                        "so validation streets are unseen) or 'scene' (by scene id: leaks places)")
    p.add_argument("--patience", type=int, help="early stopping patience in epochs (0 = off)")
    p.add_argument("--mirror", action="store_true", default=None,
                   help="reflect half of every training batch (y -> -y): more geometry, left-hand traffic")
    p.add_argument("--distill-from", action="append", metavar="TEACHER",
                   help="distil the proposal heatmap of this teacher into the scores (repeatable: the "
                        "teachers' heatmaps are averaged): a checkpoint, or with --folds a cross-validation "
                        "run whose fold-k model teaches fold k (training/distillation.py); needs --distill-weight")
    p.add_argument("--distill-weight", type=float, metavar="W",
                   help="the scores' target: (1 - W) x the Gaussian around the true endpoint + W x the "
                        "teachers' heatmap (0..1)")
    p.add_argument("--min-past-steps", type=int, metavar="N",
                   help="training focals: every track seen at t0 and at every future step with at least N "
                        "observed past steps (default 20 = full-length tracks only; the node predicts tracks "
                        "from 2 steps on). Validation scores the AGENT either way")
    p.add_argument("--t0-shift", dest="t0_shifts", type=int, action="append", metavar="S",
                   help="also train on windows that end S steps before each scene's t0 (repeatable; "
                        "time-shift augmentation: steps before the scene's first are masked; 0 alone: none, "
                        "overriding the config's t0_shifts). Validation scores the scenes' own t0")
    p.add_argument("--ema-decay", type=float, help="validate and keep an exponential moving average of the "
                   "weights with this decay per step (e.g. 0.999; 0 = off, the raw weights)")
    p.add_argument("--threads", type=int, help="torch threads per process (0 = cores / processes)")
    p.add_argument("--device", help=f"where to train: {DEVICE_HELP} (default auto; under torchrun each rank "
                                    "takes cuda:LOCAL_RANK)")
    p.add_argument("--amp", action="store_true", default=None,
                   help="mixed precision (float16 autocast with gradient scaling; CUDA only)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="model config override, e.g. --set hidden=32 --set use_map=false (repeatable)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--summary", action="store_true", help="print the model's parameter table and exit")
    p.add_argument("--mlp-baseline", nargs="?", const="past", choices=("past", "lanes"), metavar="{past,lanes}",
                   help="train an MLP baseline on the same split instead of EqDrive: 'past' (the default; focal "
                        "past only, writes <out>/mlp_baseline.pt) or 'lanes' (also the lane candidates, writes "
                        "<out>/mlp_lanes.pt)")
    p.add_argument("--folds", type=int, metavar="K",
                   help="K-fold cross-validation by place instead of one split: train EqDrive, the MLP with "
                        "lanes and the past-only MLP on each fold's training places (fixed --epochs, no early "
                        "stop) into <out>/fold<k>/; score them with `eqdrive-eval --cv <out>`")
    p.add_argument("--cell-m", type=float, metavar="M",
                   help="with --folds: size of the place cells dealt to the folds (default 500 m)")
    p.add_argument("--mlp-lanes-seeds", type=_seed_list, metavar="S,S",
                   help="with --folds: also train the MLP with lanes with each of these seeds per fold "
                        "(fold<k>/mlp_lanes.seed<S>.pt; scored as mlp_lanes_seed<S>). The scenes' standard error "
                        "leaves its training noise out (0.5 %% between seeds here, 2.5 %% between two machines): "
                        "compare against the mean of several (`eqdrive compare A B1+B2+B3`). Added to a "
                        "finished run, only the new seeds train")
    p.add_argument("--no-baselines", action="store_true",
                   help="with --folds: train EqDrive only (compare it with another run's baselines: "
                        "`eqdrive-eval --cv RUN_WITH_BASELINES --cv THIS_RUN`)")
    p.add_argument("--fold", type=int, action="append", metavar="k",
                   help="with --folds: train only fold k (repeatable; e.g. one fold per machine)")
    p.add_argument("--jobs", type=int, metavar="N",
                   help="with --folds: train the folds in N processes at once, each of --threads threads "
                        "(default: cores / N); logs in <out>/logs/job<i>.log (the models are the ones one "
                        "process trains)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def resolve_settings(args: argparse.Namespace) -> tuple[dict[str, Any], TrainConfig]:
    settings: dict[str, Any] = load_yaml(args.config) if args.config else {}
    run = {k: settings.pop(k) for k in RUN_KEYS if k in settings}
    flag_map = {"epochs": "epochs", "batch_size": "batch_size", "lr": "lr", "weight_decay": "weight_decay",
                "seed": "seed", "val_fraction": "val_fraction", "patience": "patience", "threads": "threads",
                "split": "split", "device": "device", "amp": "amp", "ema_decay": "ema_decay", "mirror": "mirror",
                "distill_from": "distill_from", "distill_weight": "distill_weight",
                "min_past_steps": "min_past_steps", "t0_shifts": "t0_shifts"}
    for attr, key in flag_map.items():
        if getattr(args, attr) is not None:
            settings[key] = getattr(args, attr)
    if settings.get("t0_shifts") == [0]:  # --t0-shift 0: no time-shifted windows (the config may have some)
        settings["t0_shifts"] = []
    model = dict(settings.pop("model", {}) or {})
    model.update(parse_settings(args.set))
    try:
        EqDriveConfig.from_dict(model)
        cfg = TrainConfig(**settings, model=model)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"invalid setting: {exc}") from None
    for key in ("map", "out", "cache_dir", "workers", "limit", "cache_format", "shard_scenes"):
        value = getattr(args, key)
        if value is not None:
            run[key] = value
    if args.data:
        run["data"] = args.data
    if isinstance(run.get("data"), (str, Path)):
        run["data"] = [run["data"]]
    run["data"] = [Path(d) for d in run.get("data") or []]
    run["out"] = Path(run.get("out") or "runs/eqdrive")
    run["cache_dir"] = Path(run["cache_dir"]) if run.get("cache_dir") else run["out"].parent / "cache"
    run["map"] = Path(run["map"]) if run.get("map") else None
    return run, cfg


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(message)s")
    try:
        follow_parent()  # a child of --jobs: ends with its parent
        run, cfg = resolve_settings(args)
        if args.summary:
            model_cfg = cfg.model_config()
            print(parameter_summary(EqDrive(model_cfg)))
            return 0
        if not run["data"]:
            raise UsageError("no training data: pass --data DIR (or `data:` in --config)")
        if args.folds is not None and args.folds < 2:
            raise UsageError(f"--folds needs at least 2 folds, got {args.folds}")
        if (args.fold or args.cell_m or args.no_baselines or args.jobs or args.mlp_lanes_seeds) and not args.folds:
            raise UsageError("--fold, --cell-m, --no-baselines, --mlp-lanes-seeds and --jobs need --folds K")
        if args.jobs is not None and args.jobs < 1:
            raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
        if args.cell_m is not None and not args.cell_m > 0:
            raise UsageError(f"--cell-m must be positive, got {args.cell_m}")
        if args.folds and args.mlp_baseline:
            raise UsageError("--folds trains the MLP baselines itself; drop --mlp-baseline")
        return _train(run, cfg, resume=args.resume, progress=not args.no_progress, mlp_only=args.mlp_baseline,
                      folds=args.folds, only=args.fold, cell_m=args.cell_m, baselines=not args.no_baselines,
                      mlp_lanes_seeds=tuple(args.mlp_lanes_seeds or ()), jobs=args.jobs or 1,
                      argv=list(sys.argv[1:] if argv is None else argv))
    except (UsageError, DataError, CheckpointError) as exc:
        print(f"eqdrive-train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eqdrive-train: interrupted; finished epochs are kept (a --folds run continues when started "
              "again, a single run with --resume)", file=sys.stderr)
        return 130


def _train(run: dict[str, Any], cfg: TrainConfig, resume: bool, progress: bool, mlp_only: str | None = None,
           folds: int | None = None, only: list[int] | None = None, cell_m: float | None = None,
           baselines: bool = True, mlp_lanes_seeds: tuple[int, ...] = (), jobs: int = 1,
           argv: list[str] | None = None) -> int:
    device = resolve_device(cfg.device)  # before anything slow: a missing GPU is a usage error
    if cfg.amp and device.type != "cuda":
        raise UsageError(f"--amp (mixed precision) needs a CUDA device; this run is on {device}")
    LOG.info("device %s", device)
    if cfg.threads:  # for all this process trains: a --folds call that only adds baselines builds no Trainer
        torch.set_num_threads(cfg.threads)
    ctx = init_distributed(device)
    try:
        model_cfg = cfg.model_config()
        try:
            scene_cfg = replace(scene_config_for(model_cfg), train_min_past_steps=cfg.min_past_steps,
                                train_t0_shifts=tuple(cfg.t0_shifts))
        except ValueError as exc:
            raise UsageError(f"--t0-shift: {exc}") from None
        t0 = time.perf_counter()
        # Rank 0 builds the cache first; the others then load it.
        if not ctx.is_main:
            barrier(ctx)
        samples = cached_samples(run["data"], run["map"], scene_cfg, run["cache_dir"], limit=run.get("limit"),
                                 workers=run.get("workers"), progress=progress and ctx.is_main,
                                 cache_format=run.get("cache_format") or "auto",
                                 shard_scenes=run.get("shard_scenes") or SHARD_SCENES)
        if ctx.is_main:
            barrier(ctx)  # a no-op for a world of one
        if folds:
            if ctx.enabled:
                raise UsageError("--folds runs in one process; start one process per fold with --fold k instead")
            cv = CrossValConfig(folds=folds, cell_m=cell_m or DEFAULT_CELL_M, mlp_lanes_seeds=mlp_lanes_seeds,
                                **({} if baselines else {"baselines": ()}))
            if jobs > 1:
                return _cross_validate_in_jobs(run, cfg, samples, cv, only, progress, jobs, argv or [])
            return _cross_validate(run, cfg, samples, cv, only, progress)
        is_val_scene = samples.validation_scenes(cfg.split, cfg.val_fraction)
        val_rows = np.flatnonzero(is_val_scene[samples.scene_of] & samples.is_focal)  # AGENT only
        train_rows = np.flatnonzero(~is_val_scene[samples.scene_of])  # every training focal
        if len(train_rows) == 0 or (len(val_rows) == 0 and cfg.val_fraction > 0):
            raise UsageError(f"split left {len(train_rows)} train / {len(val_rows)} val samples; "
                             "use more scenes or another --val-fraction")
        if cfg.val_fraction == 0:
            LOG.info("--val-fraction 0: training on every scene for %d epochs; no validation, best.pt is the "
                     "final weights (cross-validate the recipe with --folds)", cfg.epochs)
        LOG.info("%d scenes -> %d train samples, %d val scenes (AGENT only); data ready in %.1f s",
                 len(samples.scene_ids), len(train_rows), len(val_rows), time.perf_counter() - t0)
        if mlp_only:
            samples = in_memory_copy(samples)  # the MLP does array math on whole arrays
            return _train_mlp(run, cfg, samples, train_rows, val_rows, t0, variant=mlp_only)
        teachers = resolve_teachers(cfg.distill_from, fold=None) if cfg.distill_from else None
        trainer = Trainer(cfg, samples.subset(train_rows), samples.subset(val_rows), run["out"], ctx, teachers=teachers)
        if resume:
            if trainer.resume():
                LOG.info("resumed %s at epoch %d", run["out"], trainer.epoch)
            else:
                LOG.info("nothing to resume in %s: starting fresh", run["out"])
        elif (run["out"] / "latest.pt").exists():
            raise UsageError(f"{run['out']} already holds a run; pass --resume or choose another --out")
        best = trainer.fit(progress=progress)
        if ctx.is_main:
            (run["out"] / "summary.json").write_text(json.dumps(
                {"best": best, "train_samples": int(len(train_rows)), "val_scenes": int(len(val_rows)),
                 "scenes": len(samples.scene_ids), "skipped": len(samples.skipped),
                 "wall_seconds": time.perf_counter() - t0}, indent=2))
            print(json.dumps({"best_epoch": best.get("epoch"), "val_minFDE": best.get("val_minFDE"),
                              "val_minADE": best.get("val_minADE"), "val_MR": best.get("val_MR")}))
        return 0
    finally:
        shutdown_distributed(ctx)


def _cross_validate(run: dict[str, Any], cfg: TrainConfig, samples, cv: CrossValConfig, only: list[int] | None,
                    progress: bool) -> int:
    from eqdrive_ros.baselines.mlp import mlp_config, save_mlp, train_mlp_baseline

    if cfg.split != "place":
        raise UsageError("--folds cross-validates by place only (split: place)")
    samples = in_memory_copy(samples)
    scene_cfg = scene_config_for(cfg.model_config())

    def train_mlp(batch, variant: str, epochs: int, seed: int, path: Path) -> None:
        start = time.perf_counter()
        model = train_mlp_baseline(batch, mlp_config(variant, scene_cfg, epochs=epochs), seed=seed)
        tmp = path.with_name(f".{path.name}.tmp")  # a kill mid-save must not leave a file that looks done
        save_mlp(tmp, model, {"train_seconds": time.perf_counter() - start, "train_samples": len(batch)})
        os.replace(tmp, path)

    t0 = time.perf_counter()
    summaries = train_folds(samples, cfg, run["out"], cv, progress=progress, train_mlp=train_mlp, only=only)
    LOG.info("cross-validation: %d fold(s) in %.0f s; score it with `eqdrive-eval --cv %s --data ... --map ...`",
             len(summaries), time.perf_counter() - t0, run["out"])
    print(json.dumps({"folds": summaries}))
    return 0


def _cross_validate_in_jobs(run: dict[str, Any], cfg: TrainConfig, samples, cv: CrossValConfig,
                            only: list[int] | None, progress: bool, jobs: int, argv: list[str]) -> int:
    """The folds in ``jobs`` child processes (training/fold_jobs.py); the cache is built and
    ``cv.json`` written here first."""
    from eqdrive_ros.training.fold_jobs import run_fold_jobs

    if cfg.split != "place":
        raise UsageError("--folds cross-validates by place only (split: place)")
    _, fixed, chosen = prepare_folds(samples, cfg, run["out"], cv, only)
    threads = cfg.threads or max(1, (os.cpu_count() or 1) // min(jobs, len(chosen)))
    t0 = time.perf_counter()
    summaries = run_fold_jobs(argv, run["out"], chosen, jobs, threads, fixed.epochs, progress=progress)
    write_cv_curve(run["out"])
    LOG.info("cross-validation: %d fold(s) in %.0f s with %d jobs; score it with `eqdrive-eval --cv %s --data ... "
             "--map ...`", len(summaries), time.perf_counter() - t0, jobs, run["out"])
    print(json.dumps({"folds": summaries}))
    return 0


def _train_mlp(run: dict[str, Any], cfg: TrainConfig, samples, train_rows, val_rows, t0: float,
               variant: str = "past") -> int:
    from eqdrive_ros.baselines.mlp import mlp_config, predict_mlp, save_mlp, train_mlp_baseline
    from eqdrive_ros.metrics import forecast_errors, summarize

    checkpoint = {"past": "mlp_baseline.pt", "lanes": "mlp_lanes.pt"}[variant]  # in <out>
    scene_cfg = scene_config_for(cfg.model_config())  # the samples were built with it (see _train)
    mcfg = mlp_config(variant, scene_cfg, epochs=cfg.epochs)
    start = time.perf_counter()
    model = train_mlp_baseline(samples.batch.select(train_rows), mcfg, seed=cfg.seed)
    seconds = time.perf_counter() - start
    val = samples.batch.select(val_rows)
    traj, probs = predict_mlp(model, val)
    metrics = summarize(forecast_errors(traj, probs, val.future[:, 0]))
    run["out"].mkdir(parents=True, exist_ok=True)
    save_mlp(run["out"] / checkpoint, model, {"val": metrics, "train_seconds": seconds,
                                              "train_samples": int(len(train_rows))})
    LOG.info("MLP baseline (%s): %d epochs in %.0f s; val minADE %.3f minFDE %.3f MR %.3f", variant, mcfg.epochs,
             seconds, metrics["minADE"], metrics["minFDE"], metrics["MR"])
    print(json.dumps({"val_minFDE": metrics["minFDE"], "val_minADE": metrics["minADE"], "val_MR": metrics["MR"],
                      "train_seconds": seconds}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
