"""K-fold cross-validation by place: train one model per fold, score every scene once.

One 15 % split (~350 scenes) moves ±0.05 m between epochs and cannot choose settings
(DESIGN §2). Here every scene of the data set is validated exactly once, by the fold
model that never trained on its 500 m cell (``training/split.place_folds``), so a
comparison rests on all ~4,000 AGENT scenes, paired scene by scene
(``evaluation/statistics.py``).

Layout of a cross-validation run ``OUT``::

    OUT/cv.json              folds, cell size, the TrainConfig, the baselines' epochs
    OUT/fold<k>/final.pt     EqDrive after the fixed schedule (the weight average when on):
                             no early stop, no epoch picked on validation
    OUT/fold<k>/best.pt      the trainer's best-on-validation weights (curves only; never scored)
    OUT/fold<k>/log.csv      the trainer's per-epoch curve on fold k's scenes
    OUT/fold<k>/mlp_lanes.pt the MLP with lanes on the same training scenes
    OUT/fold<k>/mlp_baseline.pt  the MLP on the past only
    OUT/fold<k>/mlp_lanes.seed<S>.pt  the MLP with lanes trained again with seed S
                             (``--mlp-lanes-seeds``: the reference's own training noise)
    OUT/cv_curve.csv         the cross-validated learning curve (cv_curve: folds' curves
                             weighted by their scenes), to choose the epoch count

Folds are trained one after the other (or by several processes at once:
training/fold_jobs.py, ``--jobs N``); a run that was stopped continues where it was (a
finished fold is skipped, a fold in progress resumes from its last epoch).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Collection

import numpy as np

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.errors import UsageError
from eqdrive_ros.model.checkpoint import save_checkpoint
from eqdrive_ros.training.machine import machine_facts, machine_label
from eqdrive_ros.training.samples import Samples
from eqdrive_ros.training.split import DEFAULT_CELL_M, folds_of_cells, place_folds
from eqdrive_ros.training.trainer import TrainConfig, Trainer

LOG = logging.getLogger(__name__)

CV_FILE = "cv.json"
FINAL = "final.pt"
MLP_FILES = {"lanes": "mlp_lanes.pt", "past": "mlp_baseline.pt"}


def mlp_lanes_seed_file(seed: int) -> str:
    """The file of the MLP with lanes trained with another ``seed`` than the run's."""
    return f"mlp_lanes.seed{seed}.pt"


def mlp_lanes_seed_method(seed: int) -> str:
    """Its method name in eqdrive-eval's reports and per-scene files."""
    return f"mlp_lanes_seed{seed}"


@dataclass(frozen=True)
class CrossValConfig:
    """How a cross-validation run is cut and which baselines it retrains per fold."""

    folds: int = 5
    cell_m: float = DEFAULT_CELL_M
    mlp_lanes_epochs: int = 100  # the shipped MLP with lanes' schedule (models/README.md)
    mlp_epochs: int = 60  # the shipped past-only MLP's schedule
    baselines: tuple[str, ...] = ("lanes", "past")  # MLP variants retrained per fold
    # the MLP with lanes trained again per fold with each of these seeds (beside the run's
    # own seed): the comparisons' reference has a training noise of its own, which the
    # scenes' standard error leaves out and several trainings show (models/README.md)
    mlp_lanes_seeds: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.folds < 2:
            raise UsageError(f"--folds needs at least 2 folds, got {self.folds}")
        if self.mlp_lanes_seeds and "lanes" not in self.baselines:
            raise UsageError("--mlp-lanes-seeds trains the MLP with lanes again; it cannot go with --no-baselines")
        if len(set(self.mlp_lanes_seeds)) != len(self.mlp_lanes_seeds):
            raise UsageError(f"--mlp-lanes-seeds repeats a seed: {list(self.mlp_lanes_seeds)}")
        unknown = set(self.baselines) - set(MLP_FILES)
        if unknown:
            raise UsageError(f"unknown MLP baseline(s) {sorted(unknown)}; known: {sorted(MLP_FILES)}")


def fold_dir(out: Path, fold: int) -> Path:
    return Path(out) / f"fold{fold}"


def fold_rows(samples: Samples, fold_of_scene: np.ndarray, fold: int) -> tuple[np.ndarray, np.ndarray]:
    """(train rows: every training focal of the other folds' scenes, validation rows:
    the AGENT sample of each scene of ``fold``)."""
    in_fold = fold_of_scene[samples.scene_of] == fold
    return np.flatnonzero(~in_fold), np.flatnonzero(in_fold & samples.is_focal)


def read_cv(out: Path) -> dict[str, Any]:
    """The run description written by :func:`train_folds` (clear error when absent)."""
    path = Path(out) / CV_FILE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{out} is not a cross-validation run (no {CV_FILE}); make one with "
                         "`eqdrive-train --folds 5 --out DIR ...`") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path}: not valid JSON: {exc}") from None


SAME_RUN_KEYS = ("folds", "cell_m", "cells", "train_config")
RUNTIME_KEYS = ("threads", "device", "eval_batch_size")  # may change when a run resumes


def _identity(desc: dict[str, Any]) -> dict[str, Any]:
    """What makes two runs the same run. Settings a run written before they existed lacks
    count as their defaults (what that run trained with)."""
    out = {k: json.loads(json.dumps(desc.get(k))) for k in SAME_RUN_KEYS}
    defaults = json.loads(json.dumps(asdict(TrainConfig())))
    train = {**defaults, **(out["train_config"] or {})}
    out["train_config"] = {k: v for k, v in train.items() if k not in RUNTIME_KEYS}
    return out


def _write_cv(out: Path, cfg: TrainConfig, cv: CrossValConfig, cells: dict[str, int], scenes: int,
              fold_scenes: list[int]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    path = out / CV_FILE
    desc = {"folds": cv.folds, "cell_m": cv.cell_m, "scenes": scenes, "fold_scenes": fold_scenes,
            "cells": dict(sorted(cells.items())), "train_config": asdict(cfg), "cross_validation": asdict(cv)}
    if path.exists():  # resuming (or another --fold process): the run must be the same run
        old = read_cv(out)
        if _identity(old) != _identity(desc):
            raise UsageError(f"{out} holds a cross-validation run with other settings; choose another --out")
        # seeds added by an earlier call stay listed (their files are there)
        earlier = (old.get("cross_validation") or {}).get("mlp_lanes_seeds", [])
        desc["cross_validation"]["mlp_lanes_seeds"] = sorted(set(earlier) | set(cv.mlp_lanes_seeds))
    text = json.dumps(desc, indent=2) + "\n"
    if path.exists():
        if path.read_text() == text:
            return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # atomic: parallel --fold processes read it
    tmp.write_text(text)
    os.replace(tmp, path)


# (training batch, variant, epochs, seed, checkpoint path to write)
MlpTrainer = Callable[[SceneBatch, str, int, int, Path], None]


def train_folds(samples: Samples, cfg: TrainConfig, out: Path, cv: CrossValConfig, progress: bool = True,
                train_mlp: MlpTrainer | None = None, only: list[int] | None = None) -> list[dict[str, Any]]:
    """Train EqDrive (and the MLP baselines through ``train_mlp``, which writes the
    checkpoint it is given) on every fold (or the folds in ``only``); returns one summary per
    fold. ``cfg.patience`` is ignored: every fold runs ``cfg.epochs`` epochs and its
    final weights are the ones scored (a fixed recipe, no pick on validation)."""
    out = Path(out)
    fold_of_scene, fixed, chosen = prepare_folds(samples, cfg, out, cv, only)
    summaries = []
    for k in chosen:
        d = fold_dir(out, k)
        train_rows, val_rows = fold_rows(samples, fold_of_scene, k)
        t0 = time.perf_counter()
        trained_eqdrive = not (d / FINAL).exists()
        if trained_eqdrive:
            LOG.info("fold %d/%d: %d train samples, %d val scenes", k + 1, cv.folds, len(train_rows), len(val_rows))
            teachers = None
            if fixed.distill_from:
                from eqdrive_ros.training.distillation import resolve_teachers  # it reads runs of this module

                teachers = resolve_teachers(fixed.distill_from, fold=k)
            trainer = Trainer(fixed, samples.subset(train_rows), samples.subset(val_rows), d, teachers=teachers)
            if trainer.resume():
                LOG.info("fold %d: resumed at epoch %d", k, trainer.epoch)
            trainer.fit(progress=progress)
            last = trainer.history[-1] if trainer.history else {}
            save_checkpoint(d / FINAL, trainer.scored, {"epoch": trainer.epoch, "fold": k, "folds": cv.folds,
                                                        "val": {m: last.get(f"val_{m}") for m in ("minADE", "minFDE", "MR")},
                                                        "train_config": asdict(fixed)})
        if train_mlp is not None:
            # (variant, seed, file): each baseline with the run's seed, then the extra seeds
            wanted = [(v, fixed.seed, d / MLP_FILES[v]) for v in cv.baselines]
            wanted += [("lanes", s, d / mlp_lanes_seed_file(s)) for s in cv.mlp_lanes_seeds]
            todo = [w for w in wanted if not w[2].exists()]
            batch = samples.batch.select(train_rows) if todo else None  # one copy per fold
            for variant, seed, path in todo:
                epochs = cv.mlp_lanes_epochs if variant == "lanes" else cv.mlp_epochs
                LOG.info("fold %d: MLP baseline (%s), seed %d, %d epochs", k, variant, seed, epochs)
                train_mlp(batch, variant, epochs, seed, path)
        summary = {"fold": k, "train_samples": int(len(train_rows)), "val_scenes": int(len(val_rows)),
                   "seconds": time.perf_counter() - t0, "machine": machine_facts()}
        summary_path = d / "fold.json"
        if trained_eqdrive or not summary_path.exists():  # keep the fold's own training time when it only adds seeds
            summary_path.write_text(json.dumps(summary, indent=2) + "\n")
        summaries.append(summary)
    write_cv_curve(out)
    return summaries


def prepare_folds(samples: Samples, cfg: TrainConfig, out: Path, cv: CrossValConfig,
                  only: list[int] | None = None) -> tuple[np.ndarray, TrainConfig, list[int]]:
    """Cut the scenes into folds and write (or check) the run's ``cv.json``: ([N_scenes]
    fold of each scene, the fixed-schedule TrainConfig, the folds to train)."""
    fold_of_scene, cells = place_folds(samples.cities, samples.focal_origins(), cv.folds, cv.cell_m)
    counts = np.bincount(fold_of_scene[samples.scene_of[samples.is_focal]], minlength=cv.folds)
    if (counts == 0).any():
        raise UsageError(f"cross-validation by place left fold(s) {np.flatnonzero(counts == 0).tolist()} without "
                         f"scenes ({counts.tolist()} AGENT scenes per fold): use more scenes or fewer --folds")
    chosen = list(only) if only is not None else list(range(cv.folds))
    for k in chosen:
        if not 0 <= k < cv.folds:
            raise UsageError(f"--fold {k} is not a fold of {cv.folds}")
    LOG.info("%d folds by place (%g m cells): %s AGENT scenes per fold", cv.folds, cv.cell_m, counts.tolist())
    fixed = replace(cfg, patience=0)
    if fixed.seed in cv.mlp_lanes_seeds:
        raise UsageError(f"--mlp-lanes-seeds: seed {fixed.seed} is the run's own seed (its MLP with lanes is "
                         f"{MLP_FILES['lanes']}); list other seeds")
    _write_cv(Path(out), fixed, cv, cells, len(samples.scene_ids), counts.tolist())
    return fold_of_scene, fixed, chosen


def fold_machines(out: Path) -> list[str]:
    """The machine each fold of ``out`` trained on, one label per fold ("unknown" for a
    fold trained before fold.json recorded it, or not trained yet). It is the machine of
    the call that trained (or finished) the fold's EqDrive model: epochs before a resume
    and MLP seeds added by a later call on another machine are not recorded apart."""
    labels = []
    for k in range(int(read_cv(out)["folds"])):
        try:
            machine = json.loads((fold_dir(out, k) / "fold.json").read_text()).get("machine")
        except (OSError, json.JSONDecodeError):
            machine = None
        labels.append(machine_label(machine) if machine else "unknown")
    return labels


def write_cv_curve(out: Path) -> None:
    """``OUT/cv_curve.csv`` from the folds trained so far (nothing before the first epoch)."""
    curve = cv_curve(out)
    if curve:
        path = out / "cv_curve.csv"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # atomic: --jobs children write it too
        tmp.write_text(",".join(curve[0]) + "\n" + "".join(",".join(f"{v:.6g}" for v in r.values()) + "\n"
                                                         for r in curve))
        os.replace(tmp, path)


def scene_folds(out: Path, samples: Samples) -> np.ndarray:
    """[N_scenes] int64: each scene's fold in the run ``out`` (-1: a cell no fold holds)."""
    desc = read_cv(out)
    return folds_of_cells(samples.cities, samples.focal_origins(), desc["cells"], float(desc["cell_m"]))


@dataclass
class FoldModels:
    """The trained models of a cross-validation run, fold by fold (None: not trained)."""

    folds: int
    model: list[Any]  # [K] Forecaster
    mlp_lanes: list[Any]  # [K] MlpModel or None
    mlp: list[Any]  # [K] MlpModel or None
    # seed -> [K] the MLP with lanes trained again with that seed (--mlp-lanes-seeds)
    mlp_lanes_seeds: dict[int, list[Any]] = field(default_factory=dict)


def load_fold_models(out: Path, settings: dict[str, Any] | None = None,
                     only: Collection[int] | None = None) -> FoldModels:
    """Every fold's final EqDrive (with inference ``settings`` applied) and MLP baselines
    of the run ``out``; a clear error for a fold that has not finished. ``only``: load
    these folds, the others' entries None (scoring a subset of the scenes)."""
    from eqdrive_ros.baselines.mlp import load_mlp
    from eqdrive_ros.inference import Forecaster

    desc = read_cv(out)
    k = int(desc["folds"])
    if only is not None and not set(only) <= set(range(k)):
        raise UsageError(f"{out} has folds 0..{k - 1}, not {sorted(set(only) - set(range(k)))}")
    seeds = [int(s) for s in (desc.get("cross_validation") or {}).get("mlp_lanes_seeds", [])]
    model, lanes, past = [], [], []
    seeded: dict[int, list[Any]] = {s: [] for s in seeds}
    for fold in range(k):
        if only is not None and fold not in only:
            model.append(None)
            lanes.append(None)
            past.append(None)
            for s in seeds:
                seeded[s].append(None)
            continue
        d = fold_dir(out, fold)
        if not (d / FINAL).exists():
            raise UsageError(f"fold {fold} of {out} has not finished training (no {d / FINAL}); continue it with "
                             f"`eqdrive-train --folds {k} --out {out} ...` (same settings)")
        try:
            model.append(Forecaster.from_checkpoint(d / FINAL).with_settings(**(settings or {})))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        lanes.append(load_mlp(d / MLP_FILES["lanes"], "lanes") if (d / MLP_FILES["lanes"]).exists() else None)
        past.append(load_mlp(d / MLP_FILES["past"], "past") if (d / MLP_FILES["past"]).exists() else None)
        for s in seeds:
            path = d / mlp_lanes_seed_file(s)
            seeded[s].append(load_mlp(path, "lanes") if path.exists() else None)
    return FoldModels(k, model, lanes, past, seeded)


def cv_curve(out: Path) -> list[dict[str, float]]:
    """The cross-validated learning curve: per epoch, the validation metrics of every fold
    (each on its own held-out places) averaged with the folds' scene counts as weights --
    the out-of-fold score had training stopped at that epoch. Only epochs every fold
    reached; [] until every fold has a log."""
    import csv

    desc = read_cv(out)
    logs = []
    for k in range(int(desc["folds"])):
        path = fold_dir(out, k) / "log.csv"
        if not path.exists():
            return []
        with open(path, newline="") as f:
            logs.append(list(csv.DictReader(f)))
    epochs = min(len(log) for log in logs)
    if epochs == 0:
        return []
    weights = np.array(desc.get("fold_scenes") or [_val_scenes(out, k) for k in range(len(logs))], dtype=np.float64)
    rows = []
    for e in range(epochs):
        row: dict[str, float] = {"epoch": float(e + 1)}
        for key in ("val_minADE", "val_minFDE", "val_MR", "val_brier_minFDE"):
            if key in logs[0][e]:
                row[key] = float(np.average([float(log[e][key]) for log in logs], weights=weights))
        rows.append(row)
    return rows


def _val_scenes(out: Path, fold: int) -> int:
    """A fold's scenes in a run whose cv.json predates ``fold_scenes`` (its fold.json)."""
    summary = fold_dir(out, fold) / "fold.json"
    if not summary.exists():
        raise UsageError(f"{out}: fold {fold}'s scene count is unknown (no fold.json); resume the run with "
                         "eqdrive-train --folds to record it")
    return int(json.loads(summary.read_text())["val_scenes"])
