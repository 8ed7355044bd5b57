"""``eqdrive-eval``: score a checkpoint and the baselines on a directory of scenes.

Examples::

    eqdrive-eval --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map
    eqdrive-eval --data ../shared/data/argoverse2/forecasting --json out.json   # lanes from each scenario
    eqdrive-eval --data DIR --map MAP_DIR --split val --model runs/av1/best.pt --limit 500
    eqdrive-eval --data bags/argoverse_demo      # the scenes of a scene bag, with the lanes it carries
    eqdrive-eval --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map \
                 --cv runs/cv --set goal_select_r=1.0     # out-of-fold: every scene by the fold that left it out

Prints a markdown table of means, then means ± standard errors with every method paired
against the MLP with lanes (or lane following) on the same scenes, MR by speed band and
where the misses come from (evaluation/attribution.py). ``--json OUT`` writes {"scenes":
N, "model": {...}, "constant_velocity": {...}, "lane_following": {...}, "statistics":
{...}} (metres), and ``--csv OUT`` (default: next to the JSON as <name>.scenes.csv) one
row per scene, with the attribution columns (speed_mps, candidate_recall,
model.proposal_recall, model.goal_mass).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.errors import UsageError
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.training.device import DEVICE_HELP, resolve_device
from eqdrive_ros.evaluation.attribution import goal_recall
from eqdrive_ros.evaluation.evaluator import default_methods, evaluate, model_method, out_of_fold
from eqdrive_ros.ensemble import DEFAULT_RADIUS_M, SELECTIONS, EnsembleForecaster
from eqdrive_ros.history_routing import RoutedForecaster
from eqdrive_ros.inference import Forecaster, scene_config_for
from eqdrive_ros.model.checkpoint import CheckpointError
from eqdrive_ros.baselines.mlp import MlpModel, load_mlp, predict_mlp
from eqdrive_ros.resources import default_mlp_lanes_path, default_mlp_path, default_model_path
from eqdrive_ros.training.samples import Samples, cached_samples
from eqdrive_ros.training.split import SPLITS
from eqdrive_ros.training.trainer import TrainConfig

FOCALS = ("agent", "new")


def _samples_config(scene_cfg: SceneConfig, focals: str) -> SceneConfig:
    """The samples to build: 'new' needs the tracks with a short past as samples too."""
    return replace(scene_cfg, train_min_past_steps=scene_cfg.min_valid_steps) if focals == "new" else scene_cfg


def _scored_rows(samples: Samples, focals: str) -> tuple[np.ndarray, list[str]]:
    """Rows to score and their names: the AGENTs (named by scene), or the tracks that
    are not the AGENT and miss part of their past (named <scene>/<track>)."""
    if focals == "agent":
        rows = np.flatnonzero(samples.is_focal)
        return rows, [samples.scene_ids[i] for i in samples.scene_of[rows]]
    observed = samples.batch.agent_mask[:, 0].sum(-1)  # [S] the focal slot's observed past steps
    rows = np.flatnonzero(~samples.is_focal & (observed < samples.batch.agent_mask.shape[-1]))
    return rows, [f"{samples.scene_ids[samples.scene_of[i]]}/{samples.batch.focal_ids[i]}" for i in rows]

LOG = logging.getLogger("eqdrive_ros.evaluate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eqdrive-eval",
        description="Score EqDrive and the constant-velocity / lane-following baselines "
        "(minADE, minFDE, MR, brier-minFDE at 3 s, K=6, AGENT only; plus 1 s / 2 s).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1] if __doc__ else None,
    )
    p.add_argument("--data", type=Path, required=True, help="directory of AV1 CSVs (.csv/.csv.gz) or AV2 scenario folders, or a scene bag "
                        "made by eqdrive-bag convert (its lanes; --map is then not needed)")
    p.add_argument("--map", type=Path,
                   help="map folder: Argoverse 1 HD map (lane centerlines GeoJSON or vector-map XML) or the "
                   "road-level navmap (<CITY>.json), detected from the files "
                   "(lanes for AV1 scenes; AV2 brings its own)")
    p.add_argument("--model", type=Path, action="append",
                   help="checkpoint (default: the shipped models/eqdrive_av1.pt); repeat it to score an "
                        "ensemble whose modes are chosen from the pooled modes of every member")
    p.add_argument("--short-history-model", type=Path, metavar="CHECKPOINT",
                   help="score 'model' as the node runs it with short-history routing: focals observed at "
                        "fewer than all past steps are forecast by this checkpoint (e.g. the shipped "
                        "models/eqdrive_av1_short.pt), the others by --model (history_routing.py); "
                        "matters with --focals new (every AGENT has its full past)")
    p.add_argument("--ensemble-select", choices=SELECTIONS, default="merge",
                   help="how an ensemble's pooled modes are reduced to H (default merge: greedy by "
                        "probability, absorbing modes whose endpoints are within --ensemble-radius; "
                        "heatmap: goal-decoder members' proposal heatmaps averaged, modes chosen from them)")
    p.add_argument("--ensemble-radius", type=float, default=DEFAULT_RADIUS_M, metavar="M",
                   help=f"endpoint radius of the ensemble mode selection (default {DEFAULT_RADIUS_M} m)")
    p.add_argument("--cv", type=Path, action="append", metavar="RUN",
                   help="score a cross-validation run (eqdrive-train --folds K --out RUN) out of fold: every "
                        "scene by the fold models (EqDrive, MLP with lanes, MLP) that never trained on its place; "
                        "replaces --model/--mlp/--mlp-lanes and --split. Repeat it to compare runs cut into the "
                        "same folds, paired: the first is 'model', the others 'model:<RUN name>'; baselines come "
                        "from the first run that has them")
    p.add_argument("--cv-ensemble", action="store_true",
                   help="with two or more --cv runs: also score 'ensemble', per fold the ensemble of the runs' "
                        "fold models (--ensemble-select: heatmap averages goal-decoder heatmaps), out of fold "
                        "like the runs themselves (one forward per member)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="inference setting of the model(s), e.g. --set goal_select_r=1.0 (the selection's "
                        "objective: 0 minFDE-optimal .. 1 MR-optimal), goal_cover_m, goal_select_refine, "
                        "goal_select_temperature, goal_max_candidates, goal_fast_cv_m (repeatable; every key: "
                        "eqdrive configure --help)")
    p.add_argument("--reference", metavar="METHOD",
                   help="pair every method against this one on the same scenes (default: mlp_lanes when "
                        "scored, else lane_following), e.g. 'model' to compare --cv runs with the first "
                        "('model:<run folder name>' for the others)")
    p.add_argument("--no-model", action="store_true", help="score the baselines only")
    p.add_argument("--mlp", type=Path, help="MLP baseline checkpoint to score as a third baseline "
                   "(default: the shipped models/mlp_baseline_av1.pt when present)")
    p.add_argument("--mlp-lanes", type=Path, help="MLP-with-lanes baseline checkpoint, scored as 'mlp_lanes' "
                   "(default: the shipped models/mlp_lanes_av1.pt when present)")
    p.add_argument("--json", type=Path, help="write the summary as JSON here")
    p.add_argument("--csv", type=Path, help="write per-scene metrics here (default: <json>.scenes.csv)")
    p.add_argument("--limit", type=int, help="score only the first N scenes")
    p.add_argument("--focals", choices=FOCALS, default="agent",
                   help="whom to score: 'agent' (default, the benchmark's standard: each scene's AGENT) or "
                        "'new' (every other track seen at t0 with a full future but fewer than 20 observed "
                        "steps: mostly tracks that appeared during the observation, as the node predicts them "
                        "from their second pose on; one row per track, named <scene>/<track>; standard errors "
                        "clustered by scene)")
    p.add_argument("--split", choices=("all", "train", "val"), default="all",
                   help="score all scenes, or only those of the training run's train/val split")
    p.add_argument("--split-by", choices=SPLITS, default=TrainConfig.split,
                   help="how --split holds scenes out: 'place' (the trainer's default: the focal agent's "
                        "500 m grid cell) or 'scene' (by scene id)")
    p.add_argument("--val-fraction", type=float, default=TrainConfig.val_fraction,
                   help="validation share used by --split (default: the trainer's)")
    p.add_argument("--workers", type=int, help="processes that read the scenes (default: CPU count)")
    p.add_argument("--cache-dir", type=Path, help="reuse/build a feature cache here")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = all cores)")
    p.add_argument("--device", default="auto", help=f"where the model runs: {DEVICE_HELP}")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        return _run(args)
    except (UsageError, DataError, CheckpointError) as exc:
        print(f"eqdrive-eval: error: {exc}", file=sys.stderr)
        return 2


def _load_mlp_baseline(path: Path | None, default: Path, variant: str) -> MlpModel | None:
    """The MLP checkpoint of ``variant`` at ``path``, else the shipped one when present."""
    if path is None and not default.exists():
        return None
    path = path or default
    try:
        return load_mlp(path, variant)
    except (OSError, ValueError, RuntimeError) as exc:
        raise UsageError(f"cannot load the MLP baseline {path}: {exc}") from None


def _run(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        raise UsageError("--limit must be a positive number of scenes")
    settings = parse_settings(args.set)
    if args.cv is not None:
        if args.model or args.mlp or args.mlp_lanes or args.no_model or args.split != "all" or args.short_history_model:
            raise UsageError("--cv scores the run's own fold models on all its scenes: drop --model, --mlp, "
                             "--mlp-lanes, --no-model, --short-history-model and --split (a short-history "
                             "recipe cross-validates as a second --cv run: its columns are scored beside)")
        return _run_cv(args, settings)
    if args.cv_ensemble:
        raise UsageError("--cv-ensemble ensembles the fold models of two or more --cv runs: give them")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if args.no_model and args.short_history_model:
        raise UsageError("--short-history-model routes the model's focals: drop --no-model")
    forecaster = None
    scene_cfg = SceneConfig()
    if not args.no_model:
        paths = args.model or [default_model_path()]
        if len(paths) == 1:
            forecaster = Forecaster.from_checkpoint(paths[0])
        else:
            try:
                forecaster = EnsembleForecaster.from_checkpoints(paths, args.ensemble_radius, args.ensemble_select)
            except ValueError as exc:  # members that do not fit together
                raise UsageError(str(exc)) from None
        for member in getattr(forecaster, "members", [forecaster]):
            member.model.to(device)
            try:
                member.with_settings(**settings)
            except ValueError as exc:
                raise UsageError(f"--set: {exc}") from None
        path = ", ".join(str(p) for p in paths)
        if args.short_history_model is not None:
            forecaster = _routed(forecaster, args.short_history_model, settings, device)
            path += f" (short histories: {args.short_history_model})"
        mc = forecaster.model.cfg
        scene_cfg = scene_config_for(mc)
        LOG.info("model %s on %s", path, device)
    mlp = _load_mlp_baseline(args.mlp, default_mlp_path(), "past")
    mlp_lanes = _load_mlp_baseline(args.mlp_lanes, default_mlp_lanes_path(), "lanes")
    from eqdrive_ros.bags.scenes import is_bag

    if args.map is None and not is_bag(args.data):
        LOG.warning("no --map: Argoverse 1 scenes are scored without lanes")
    t0 = time.perf_counter()
    samples = cached_samples([args.data], args.map, _samples_config(scene_cfg, args.focals), args.cache_dir,
                             limit=args.limit, workers=args.workers, progress=not args.no_progress)
    rows, names = _scored_rows(samples, args.focals)
    if args.split != "all":
        is_val = samples.validation_scenes(args.split_by, args.val_fraction)
        keep = is_val[samples.scene_of[rows]]
        keep = keep if args.split == "val" else ~keep
        rows, names = rows[keep], [n for n, k in zip(names, keep) if k]
    if len(rows) == 0:
        raise UsageError(f"no {args.focals} focals left to score in {args.data} (split {args.split})")
    agent = samples.subset(rows)
    scene_index = agent.scene_of
    methods = default_methods(forecaster, scene_cfg.t_out, mlp, mlp_lanes)
    diagnoses = {} if forecaster is None or not isinstance(forecaster, Forecaster) else \
        {"model": lambda b: goal_recall(forecaster, b)}
    if isinstance(forecaster, RoutedForecaster):
        LOG.info("--short-history-model: proposal recall and goal mass are not reported for a routed pair")
    _check_reference(args, methods)
    report = evaluate(agent.batch, names, [samples.sources[i] for i in scene_index], methods, diagnoses)
    report.clusters = scene_index if args.focals == "new" else None
    LOG.info("scored %d scenes in %.1f s (%d skipped)", len(rows), time.perf_counter() - t0, len(samples.skipped))
    return _write(report, args)


def _routed(forecaster: object, short_path: Path, settings: dict, device: torch.device) -> RoutedForecaster:
    """``forecaster`` with short-history routing to ``short_path`` (the same --set settings)."""
    if not isinstance(forecaster, Forecaster):
        raise UsageError("--short-history-model routes one --model, not an ensemble")
    try:
        short = Forecaster.from_checkpoint(short_path)
    except CheckpointError as exc:
        raise UsageError(f"--short-history-model: {exc}") from None
    short.model.to(device)
    try:
        short.with_settings(**settings)
    except ValueError as exc:
        raise UsageError(f"--set: {exc}") from None
    return RoutedForecaster(forecaster, short, forecaster.model.cfg.t_in, short_path,
                            hint="give --short-history-model a checkpoint trained with --model's config")


def _check_reference(args: argparse.Namespace, methods: dict) -> None:
    """--reference must name a method that will be scored (checked before the scoring)."""
    if args.reference is not None and args.reference not in methods:
        raise UsageError(f"--reference {args.reference}: no such method; scored: {', '.join(methods)}")


def _write(report, args: argparse.Namespace) -> int:  # type: ignore[no-untyped-def]
    report.focals = "AGENT only" if args.focals == "agent" else "tracks with a short past, not the AGENT"
    report.paired_with = args.reference
    print(report.markdown())
    if args.json:
        report.write_json(args.json)
    csv_path = args.csv or (args.json.with_suffix(".scenes.csv") if args.json else None)
    if csv_path:
        report.write_csv(csv_path)
    return 0


def _report_machines(runs: list[Path]) -> None:
    """Log the machines each run's folds trained on, and warn when the runs' models of one
    fold trained on different machines: CPU training is deterministic on one machine only,
    so a paired difference on that fold's scenes includes the machines' training noise
    (models/README.md). A fold whose machine was not recorded is not compared."""
    from eqdrive_ros.training.cross_validation import fold_machines

    per_run = [fold_machines(run) for run in runs]
    for run, labels in zip(runs, per_run):
        LOG.info("%s: folds trained on %s", run, "; ".join(sorted(set(labels))))
    differ: dict[int, list[str]] = {}  # fold -> the machines its runs' models trained on
    for k in range(min(len(labels) for labels in per_run)):
        known = sorted({labels[k] for labels in per_run if labels[k] != "unknown"})
        if len(known) > 1:
            differ[k] = known
    if differ:
        k, known = next(iter(differ.items()))
        LOG.warning("fold%s %s of the runs trained on different machines (fold %d: %s): their paired differences "
                    "include the machines' training noise, not only the recipes'", "s" if len(differ) > 1 else "",
                    ", ".join(str(f) for f in differ), k, " vs ".join(known))


def _run_cv(args: argparse.Namespace, settings: dict[str, object]) -> int:
    """Out-of-fold scores of one or more cross-validation runs (training/cross_validation.py)."""
    from eqdrive_ros.training.cross_validation import load_fold_models, mlp_lanes_seed_method, read_cv, scene_folds

    t0 = time.perf_counter()
    runs = list(args.cv)
    if args.cv_ensemble and len(runs) < 2:
        raise UsageError("--cv-ensemble needs two or more --cv runs (one ensemble member per run and fold)")
    first = read_cv(runs[0])
    for other in runs[1:]:
        desc = read_cv(other)
        if desc["cells"] != first["cells"] or desc["cell_m"] != first["cell_m"]:
            raise UsageError(f"{other} is cut into other folds than {runs[0]}: paired comparisons need the same "
                             "folds (the same scenes, --folds and --cell-m)")
    folds = [load_fold_models(run, settings) for run in runs]
    _report_machines(runs)
    device = resolve_device(args.device)
    for run in folds:
        for f in run.model:
            f.model.to(device)
    scene_cfg = scene_config_for(folds[0].model[0].model.cfg)
    for run, loaded in zip(runs, folds):
        if scene_config_for(loaded.model[0].model.cfg) != scene_cfg:
            raise UsageError(f"{run} builds other scenes than {runs[0]} (lanes, agents or horizons differ)")
    samples = cached_samples([args.data], args.map, _samples_config(scene_cfg, args.focals), args.cache_dir,
                             limit=args.limit, workers=args.workers, progress=not args.no_progress)
    rows, names = _scored_rows(samples, args.focals)
    if len(rows) == 0:
        raise UsageError(f"no {args.focals} focals to score in {args.data}")
    fold_of_row = scene_folds(runs[0], samples)[samples.scene_of[rows]]
    outside = int((fold_of_row < 0).sum())
    if outside:
        raise UsageError(f"{outside} of {len(rows)} scenes in {args.data} lie in places no fold of {runs[0]} held "
                         "out: --cv scores the scenes the run was trained on, out of fold (score other scenes "
                         "with --model)")
    agent = samples.subset(rows)
    methods, diagnoses = {}, {}
    for i, (run, loaded) in enumerate(zip(runs, folds)):
        name = "model" if i == 0 else f"model:{Path(run).name}"
        methods[name] = out_of_fold(fold_of_row, [model_method(f) for f in loaded.model])
        diagnoses[name] = out_of_fold(fold_of_row, [(lambda b, f=f: goal_recall(f, b)) for f in loaded.model])
    if args.cv_ensemble:  # fold k: the k-th fold model of every run, none trained on fold k's places
        members = [EnsembleForecaster([run.model[k] for run in folds], args.ensemble_radius, args.ensemble_select)
                   for k in range(folds[0].folds)]
        methods["ensemble"] = out_of_fold(fold_of_row, [model_method(e) for e in members])
    methods.update(default_methods(None, scene_cfg.t_out))
    for name in ("mlp", "mlp_lanes"):
        owner = next((r for r in folds if all(m is not None for m in getattr(r, name))), None)
        if owner is not None:
            methods[name] = out_of_fold(fold_of_row, [(lambda b, m=m: predict_mlp(m, b)) for m in getattr(owner, name)])
    for seed in sorted({s for r in folds for s in r.mlp_lanes_seeds}):  # --mlp-lanes-seeds: more trainings
        owner = next((r for r in folds if all(m is not None for m in r.mlp_lanes_seeds.get(seed, [None]))), None)
        if owner is not None:
            methods[mlp_lanes_seed_method(seed)] = out_of_fold(
                fold_of_row, [(lambda b, m=m: predict_mlp(m, b)) for m in owner.mlp_lanes_seeds[seed]])
    _check_reference(args, methods)
    report = evaluate(agent.batch, names, [samples.sources[i] for i in agent.scene_of], methods, diagnoses)
    report.clusters = agent.scene_of if args.focals == "new" else None
    LOG.info("scored %d scenes out of %d folds in %.1f s", len(rows), folds[0].folds, time.perf_counter() - t0)
    return _write(report, args)


if __name__ == "__main__":
    sys.exit(main())
