"""Paired comparison of two per-scene result files (``eqdrive compare``).

``eqdrive-eval --json OUT`` writes ``OUT.scenes.csv``: one row per scene, a
``<method>.<metric>`` column per method. Two such files of the same scenes -- two
cross-validation runs scored in different sessions, a run against a stored reference,
or two methods of one file -- compare paired, scene by scene, with the statistics every
report uses (evaluation/statistics.py). A stored reference file therefore saves
retraining the reference to compare a new recipe with it.

A side is ``FILE[#METHOD]`` (the method defaults to ``model``), e.g.
``runs/new/eval.scenes.csv`` or ``runs/ref/eval.scenes.csv#mlp_lanes``; several joined by
``+`` are one side, their per-scene mean (several trainings of one recipe: two runs of a
5-fold cross-validation differ by their training noise, and their mean has less of it).
"""

from __future__ import annotations

import csv
import gzip
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from eqdrive_ros.errors import UsageError
from eqdrive_ros.evaluation.statistics import (MeanSE, PairedDiff, mean_se, paired_difference, training_spread,
                                               training_var_of_mean, with_training_noise)

DEFAULT_METHOD = "model"
DEFAULT_METRICS = ("minADE", "minFDE", "MR", "brier_minFDE")
SCENE_COLUMN = "scene_id"


@dataclass(frozen=True)
class Side:
    """One side of a comparison: a per-scene file and a method in it."""

    path: Path
    method: str

    @classmethod
    def parse(cls, spec: str) -> "Side":
        path, _, method = spec.partition("#")
        return cls(Path(path), method or DEFAULT_METHOD)

    @property
    def label(self) -> str:
        return f"{self.path}#{self.method}"


@dataclass(frozen=True)
class MetricComparison:
    metric: str
    a: MeanSE
    b: MeanSE
    paired: PairedDiff  # a - b on the same scenes (its SE over scenes: the models held fixed)
    runs_a: tuple[float, ...] = ()  # each of a's trainings' mean on the same scenes
    runs_b: tuple[float, ...] = ()
    # a - b with the spread of each side given as several trainings added to the SE; None
    # when both sides are one training each (their training noise is then unknown)
    with_noise: PairedDiff | None = None


def read_scene_values(side: Side, metrics: Sequence[str]) -> dict[str, np.ndarray]:
    """{"scene_id" -> [N] ids, metric -> [N]} of one side; clear errors for a missing or
    unreadable file, method, metric or value."""
    if not side.path.is_file():
        raise UsageError(f"{side.path}: no such file (eqdrive-eval --json OUT writes OUT.scenes.csv)")
    try:
        return _read(side, metrics)
    except (OSError, EOFError, UnicodeDecodeError, csv.Error) as exc:  # unreadable, corrupt gzip, not text
        raise UsageError(f"{side.path}: cannot be read as a per-scene CSV: {exc}") from None


def _read(side: Side, metrics: Sequence[str]) -> dict[str, np.ndarray]:
    opener = gzip.open if side.path.suffix == ".gz" else open
    with opener(side.path, "rt", newline="") as f:  # type: ignore[operator]
        reader = csv.DictReader(f)
        header = reader.fieldnames or []
        if SCENE_COLUMN not in header:
            raise UsageError(f"{side.path}: not a per-scene file of eqdrive-eval (no {SCENE_COLUMN} column)")
        methods = sorted({c.rsplit(".", 1)[0] for c in header if "." in c and c.rsplit(".", 1)[1] in DEFAULT_METRICS})
        missing = [m for m in metrics if f"{side.method}.{m}" not in header]
        if missing:
            if not any(c.startswith(f"{side.method}.") for c in header):
                raise UsageError(f"{side.path}: no method {side.method!r}; it has {', '.join(methods)} "
                                 "(choose one with FILE#METHOD)")
            raise UsageError(f"{side.path}: method {side.method!r} has no {', '.join(missing)}")
        rows = list(reader)
    ids = [r[SCENE_COLUMN] for r in rows]
    if len(set(ids)) != len(ids):
        raise UsageError(f"{side.path}: scene ids repeat; one row per scene is needed")
    out: dict[str, np.ndarray] = {SCENE_COLUMN: np.asarray(ids)}
    for m in metrics:
        column = f"{side.method}.{m}"
        try:
            out[m] = np.asarray([float(r[column]) for r in rows], dtype=np.float64)
        except (TypeError, ValueError):
            bad = next(r[SCENE_COLUMN] for r in rows if not _is_number(r[column]))
            raise UsageError(f"{side.path}: {column} of scene {bad} is not a number") from None
    return out


def _is_number(text: str | None) -> bool:
    try:
        float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False
    return True


def parse_sides(spec: str) -> list[Side]:
    """``FILE[#METHOD][+FILE[#METHOD]...]`` -> the sides whose per-scene mean is one side."""
    parts = spec.split("+")
    if not all(parts):
        raise UsageError(f"{spec!r}: a side is FILE[#METHOD], several joined by '+'")
    return [Side.parse(part) for part in parts]


def side_label(sides: Sequence[Side]) -> str:
    return " + ".join(s.label for s in sides) + (f" (the mean of {len(sides)})" if len(sides) > 1 else "")


def rows_of(ids: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """The row index of each of ``wanted`` in ``ids`` (every one present): [len(wanted)]."""
    index = {s: i for i, s in enumerate(ids)}
    return np.asarray([index[s] for s in wanted], dtype=np.int64)


def read_parts(sides: Sequence[Side], metrics: Sequence[str], intersect: bool = False) -> list[dict[str, np.ndarray]]:
    """:func:`read_scene_values` of each of ``sides``, on the rows they all hold, in one
    order (the same rows required unless ``intersect``)."""
    parts = [read_scene_values(side, metrics) for side in sides]
    if len(parts) == 1:
        return parts
    common = parts[0][SCENE_COLUMN]
    for part in parts[1:]:
        common = np.intersect1d(common, part[SCENE_COLUMN])
    for side, part in zip(sides, parts):
        if not intersect and len(common) != len(part[SCENE_COLUMN]):
            raise UsageError(f"{side.path} has {len(part[SCENE_COLUMN])} scenes, {len(common)} in common with the "
                             "others it is averaged with (--intersect averages the common ones)")
    aligned = []
    for part in parts:
        r = rows_of(part[SCENE_COLUMN], common)
        aligned.append({SCENE_COLUMN: common, **{m: part[m][r] for m in metrics}})
    return aligned


def mean_of(parts: Sequence[dict[str, np.ndarray]], metrics: Sequence[str]) -> dict[str, np.ndarray]:
    """The per-scene mean of aligned ``parts`` (:func:`read_parts`)."""
    if len(parts) == 1:
        return parts[0]
    return {SCENE_COLUMN: parts[0][SCENE_COLUMN], **{m: np.mean([p[m] for p in parts], axis=0) for m in metrics}}


def read_mean(sides: Sequence[Side], metrics: Sequence[str], intersect: bool = False) -> dict[str, np.ndarray]:
    """:func:`read_scene_values` of one side or the per-scene mean of several, on the rows
    they all hold (the same rows required unless ``intersect``)."""
    return mean_of(read_parts(sides, metrics, intersect), metrics)


def compare(a: Side | Sequence[Side], b: Side | Sequence[Side], metrics: Sequence[str] = DEFAULT_METRICS,
            intersect: bool = False) -> tuple[list[MetricComparison], int]:
    """``a`` against ``b`` per metric on their common rows; (comparisons, scenes). Both
    must hold the same rows (scenes, or <scene>/<track>) unless ``intersect``. A side
    given as several is their per-scene mean (:func:`read_mean`): several trainings of
    one recipe, whose spread is then added to the paired SE (``with_noise``)."""
    sides_a = [a] if isinstance(a, Side) else list(a)
    sides_b = [b] if isinstance(b, Side) else list(b)
    parts_a, parts_b = read_parts(sides_a, metrics, intersect), read_parts(sides_b, metrics, intersect)
    va, vb = mean_of(parts_a, metrics), mean_of(parts_b, metrics)
    name_a, name_b = sides_a[0].path, sides_b[0].path
    ids_a, ids_b = va[SCENE_COLUMN], vb[SCENE_COLUMN]
    common = np.intersect1d(ids_a, ids_b)
    if len(common) == 0:
        raise UsageError(f"{name_a} and {name_b} share no scene")
    if not intersect and (len(common) != len(ids_a) or len(common) != len(ids_b)):
        raise UsageError(f"{name_a} has {len(ids_a)} scenes, {name_b} {len(ids_b)}, {len(common)} in common: "
                         "a paired comparison needs the same scenes (--intersect compares the common ones)")
    rows_a, rows_b = rows_of(ids_a, common), rows_of(ids_b, common)
    # rows named <scene>/<track> (eqdrive-eval --focals new): several per scene, not
    # independent, so the standard errors cluster by scene
    clusters = np.asarray([s.split("/", 1)[0] for s in common]) if any("/" in s for s in common) else None
    out = []
    for m in metrics:
        x, y = va[m][rows_a], vb[m][rows_b]
        paired = paired_difference(x, y, clusters)
        runs_a = tuple(float(p[m][rows_a].mean()) for p in parts_a)  # each training's mean on the common rows
        runs_b = tuple(float(p[m][rows_b].mean()) for p in parts_b)
        noisy = None
        if len(runs_a) > 1 or len(runs_b) > 1:
            noisy = with_training_noise(paired, float(x.mean()), float(y.mean()), training_var_of_mean(runs_a),
                                        training_var_of_mean(runs_b))
        out.append(MetricComparison(m, mean_se(x, clusters), mean_se(y, clusters), paired, runs_a, runs_b, noisy))
    return out, len(common) if clusters is None else len(np.unique(clusters))


def markdown(a: Side | Sequence[Side], b: Side | Sequence[Side], rows: Sequence[MetricComparison], scenes: int) -> str:
    n = rows[0].a.n if rows else 0
    what = f"{n} scenes" if n == scenes else f"{n} tracks in {scenes} scenes (standard errors clustered by scene)"
    label_a = side_label([a] if isinstance(a, Side) else a)
    label_b = side_label([b] if isinstance(b, Side) else b)
    lines = [f"A = {label_a}", f"B = {label_b}", f"{what}, paired (± standard errors)", ""]
    if not any(r.with_noise for r in rows):
        lines += ["| metric | A | B | A − B (relative) |", "|---|---|---|---|"]
        lines += [f"| {r.metric} | {r.a.fmt()} | {r.b.fmt()} | {r.paired.fmt()} |" for r in rows]
        return "\n".join(lines)
    lines += ["| metric | A | B | A − B (relative), scenes' SE | A − B, SE with training noise | A's trainings | "
              "B's trainings |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r.metric} | {r.a.fmt()} | {r.b.fmt()} | {r.paired.fmt()} | {r.with_noise.fmt() if r.with_noise else '–'} "
              f"| {_runs(r.runs_a)} | {_runs(r.runs_b)} |" for r in rows]
    lines += ["", "The scenes' SE holds the models fixed. Each side given as several trainings of one recipe adds "
              "its spread (sd over trainings)² / trainings to the variance; a side trained once adds nothing, "
              "so its training noise is left out."]
    return "\n".join(lines)


def _runs(means: Sequence[float]) -> str:
    if len(means) < 2:
        return "1"
    return f"{len(means)}: " + " / ".join(f"{m:.3f}" for m in means) + f" (sd {training_spread(means):.3f})"
