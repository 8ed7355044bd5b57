"""Score forecasters on AGENT samples with the argoverse metrics; tables and files.

Every method sees the same SceneBatch (built by the one SceneBuilder) and is scored by
the same metric code; results come back per scene and as means per method, each with
its standard error, every method paired against a reference (``mlp_lanes`` when it is
scored) on the same scenes, and the miss attribution of evaluation/attribution.py:
where the misses come from (candidates, proposals, selection) and MR by speed band.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from eqdrive_ros.baselines.constant_velocity import predict_constant_velocity
from eqdrive_ros.baselines.lane_following import predict_lane_following
from eqdrive_ros.baselines.mlp import MlpModel, predict_mlp
from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.evaluation.attribution import (Diagnosis, candidate_recall, focal_speed, speed_band,
                                                speed_band_names)
from eqdrive_ros.evaluation.statistics import mean_se, paired_difference
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.metrics import forecast_errors, summarize

# A method maps a batch to ([B, H, T, 2] centred metres, [B, H] probabilities).
Method = Callable[[SceneBatch], tuple[np.ndarray, np.ndarray]]

MAIN_METRICS = ("minADE", "minFDE", "MR", "brier_minFDE", "minADE_indep", "minADE_1s", "minFDE_1s",
                "minADE_2s", "minFDE_2s")
SE_METRICS = ("minADE", "minFDE", "MR", "brier_minFDE")  # with standard errors and paired differences
DIAGNOSIS_COLUMNS = ("proposal_recall", "goal_mass")  # per method, from a Diagnosis
REFERENCES = ("mlp_lanes", "lane_following")  # the first one scored is the paired reference


@dataclass
class EvalReport:
    scene_ids: list[str]
    sources: list[str]
    per_scene: dict[str, dict[str, np.ndarray]]  # method -> metric -> [N]
    summary: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> metric -> mean
    scene_columns: dict[str, np.ndarray] = field(default_factory=dict)  # speed_mps, candidate_recall, ... [N]
    paired_with: str | None = None  # the paired reference when chosen (eqdrive-eval --reference)
    focals: str = "AGENT only"  # who the rows are, for the table's header
    # [N] the scene of each row when a scene has several (tracks of one scene are not
    # independent: standard errors cluster by scene); None = one row per scene
    clusters: np.ndarray | None = None

    @property
    def reference(self) -> str | None:
        """The method every other is paired against: :attr:`paired_with` when set, else
        the MLP with lanes, else lane following."""
        if self.paired_with is not None:
            if self.paired_with not in self.per_scene:
                raise ValueError(f"no method {self.paired_with!r} to pair against; scored: {', '.join(self.per_scene)}")
            return self.paired_with
        return next((m for m in REFERENCES if m in self.per_scene), None)

    def statistics(self) -> dict[str, object]:
        """Standard errors, paired differences against :attr:`reference`, MR by speed band
        and the miss attribution (JSON-ready)."""
        out: dict[str, object] = {
            "se": {m: {k: mean_se(v[k], self.clusters).se for k in SE_METRICS if k in v} for m, v in self.per_scene.items()}}
        ref = self.reference
        if ref is not None:
            out["reference"] = ref
            out["paired"] = {
                m: {k: {"diff": d.diff.mean, "se": d.diff.se, "relative": d.relative, "relative_se": d.relative_se}
                    for k in SE_METRICS if k in v for d in [paired_difference(v[k], self.per_scene[ref][k], self.clusters)]}
                for m, v in self.per_scene.items() if m != ref}
        if "speed_mps" in self.scene_columns:
            band = speed_band(self.scene_columns["speed_mps"])
            out["mr_by_speed"] = {
                name: {"scenes": int((band == b).sum()),
                       **{m: float(v["MR"][band == b].mean()) if (band == b).any() else float("nan")
                          for m, v in self.per_scene.items() if "MR" in v}}
                for b, name in enumerate(speed_band_names())}
        if "candidate_recall" in self.scene_columns:
            out["attribution"] = self.attribution()
        return out

    def attribution(self) -> dict[str, dict[str, float]]:
        """Per method: candidate recall, proposal recall, mean goal mass within 2 m, and its
        MR split by stage -- misses with no candidate near the truth (the floor), with a
        candidate but no proposal, and with a proposal the selection did not pick."""
        cand = self.scene_columns["candidate_recall"] > 0.5
        out = {}
        for m, v in self.per_scene.items():
            if "MR" not in v:
                continue
            miss = v["MR"] > 0.5
            row = {"candidate_recall": float(cand.mean()), "MR": float(miss.mean()),
                   "miss_no_candidate": float((miss & ~cand).mean()), "miss_with_candidate": float((miss & cand).mean())}
            if "proposal_recall" in v and np.isfinite(v["proposal_recall"]).all():
                prop = v["proposal_recall"] > 0.5
                row.update({"proposal_recall": float(prop.mean()), "goal_mass": float(v["goal_mass"].mean()),
                            "miss_candidate_no_proposal": float((miss & cand & ~prop).mean()),
                            "miss_with_proposal": float((miss & prop).mean())})
            out[m] = row
        return out

    def to_json(self) -> dict[str, object]:
        rows = {} if self.clusters is None else {"rows": len(self.scene_ids), "scenes": int(len(np.unique(self.clusters)))}
        return {"scenes": len(self.scene_ids), **rows, "focals": self.focals, **self.summary,
                "statistics": self.statistics()}

    def markdown(self) -> str:
        methods = list(self.summary)
        cols = [m for m in MAIN_METRICS if all(m in self.summary[k] for k in methods)]
        lines = [
            (f"Scenes: {len(self.scene_ids)}" if self.clusters is None else
             f"Tracks: {len(self.scene_ids)} in {len(np.unique(self.clusters))} scenes (standard errors clustered by scene)")
            + f" ({self.focals}, K=6, 3 s horizon; metres)",
            "",
            "| method | " + " | ".join(cols) + " |",
            "|---|" + "---|" * len(cols),
        ]
        for name in methods:
            s = self.summary[name]
            lines.append(f"| {name} | " + " | ".join(f"{s[c]:.3f}" for c in cols) + " |")
        return "\n".join(lines + self._statistics_markdown())

    def _statistics_markdown(self) -> list[str]:
        ref = self.reference
        if len(self.scene_ids) < 2:
            return []
        se_cols = [k for k in SE_METRICS if all(k in v for v in self.per_scene.values())]
        lines = ["", "Mean ± standard error over scenes"
                 + (f"; paired difference against {ref} on the same scenes (± its SE, and relative)" if ref else ""),
                 "", "| method | " + " | ".join(se_cols) + (" | " + " | ".join(f"Δ {k}" for k in ("minFDE", "MR")
                                                                          if k in se_cols) if ref else "") + " |",
                 "|---|" + "---|" * (len(se_cols) + (sum(k in se_cols for k in ("minFDE", "MR")) if ref else 0))]
        for m, v in self.per_scene.items():
            cells = [mean_se(v[k], self.clusters).fmt() for k in se_cols]
            if ref:
                cells += ["–" if m == ref else paired_difference(v[k], self.per_scene[ref][k], self.clusters).fmt()
                          for k in ("minFDE", "MR") if k in se_cols]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        stats = self.statistics()
        if "mr_by_speed" in stats:
            bands = stats["mr_by_speed"]
            assert isinstance(bands, dict)
            lines += ["", "MR by the focal agent's speed at t0 (m/s)", "",
                      "| method | " + " | ".join(f"{b} ({bands[b]['scenes']})" for b in bands) + " |",
                      "|---|" + "---|" * len(bands)]
            for m in self.per_scene:
                if "MR" in self.per_scene[m]:
                    lines.append(f"| {m} | " + " | ".join(f"{bands[b][m]:.3f}" for b in bands) + " |")
        if "attribution" in stats:
            att = stats["attribution"]
            assert isinstance(att, dict)
            any_row = next(iter(att.values()))
            lines += ["", f"Where the misses come from: the true endpoint is within 2 m of a lane candidate in "
                          f"{100 * any_row['candidate_recall']:.1f} % of scenes "
                          f"(an MR floor of {1 - any_row['candidate_recall']:.3f} for goals on the candidates)", ""]
            for m, row in att.items():
                text = (f"* {m}: MR {row['MR']:.3f} = {row['miss_no_candidate']:.3f} with no candidate near the truth"
                        f" + {row['miss_with_candidate']:.3f} with one")
                if "proposal_recall" in row:
                    text += (f" ({row['miss_candidate_no_proposal']:.3f} with no proposal near it); proposal recall "
                             f"{row['proposal_recall']:.3f}, {row['miss_with_proposal']:.3f} missed with a proposal "
                             f"within 2 m, heatmap mass within 2 m of the truth {row['goal_mass']:.3f} on average")
                lines.append(text)
        return lines

    def write_json(self, path: Path) -> None:
        path.write_text(strict_json(self.to_json()) + "\n")

    def write_csv(self, path: Path) -> None:
        methods = list(self.per_scene)
        columns = [(m, k) for m in methods for k in (*MAIN_METRICS, *DIAGNOSIS_COLUMNS) if k in self.per_scene[m]]
        scene_cols = list(self.scene_columns)
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["scene_id", "source"] + scene_cols + [f"{m}.{k}" for m, k in columns])
            for i, sid in enumerate(self.scene_ids):
                w.writerow([sid, self.sources[i]] + [f"{self.scene_columns[c][i]:.6f}" for c in scene_cols]
                           + [f"{self.per_scene[m][k][i]:.6f}" for m, k in columns])


def strict_json(data: object) -> str:
    """``data`` as standard JSON: NaN and infinities (an empty speed band, an SE of one
    scene) become null, which every JSON reader accepts."""
    def clean(x: object) -> object:
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(data), indent=2, allow_nan=False)


def model_method(forecaster: Forecaster) -> Method:
    def run(batch: SceneBatch) -> tuple[np.ndarray, np.ndarray]:
        fc = forecaster.predict(batch)
        return fc.traj_centred, fc.probs

    return run


def default_methods(forecaster: Forecaster | None, t_out: int, mlp: MlpModel | None = None,
                    mlp_lanes: MlpModel | None = None) -> dict[str, Method]:
    """model (if any), the two geometric baselines, then "mlp" (past only) and "mlp_lanes"
    (MLP with lane candidates) when given."""
    methods: dict[str, Method] = {}
    if forecaster is not None:
        methods["model"] = model_method(forecaster)
    methods["constant_velocity"] = lambda b: predict_constant_velocity(b, t_out)
    methods["lane_following"] = lambda b: predict_lane_following(b, t_out)
    if mlp is not None:
        methods["mlp"] = lambda b: predict_mlp(mlp, b)
    if mlp_lanes is not None:
        methods["mlp_lanes"] = lambda b: predict_mlp(mlp_lanes, b)
    return methods


def out_of_fold(fold_of_row: np.ndarray, per_fold: list[Callable]) -> Callable:
    """A Method (or Diagnosis) that answers each row of a batch with the fold model that
    never trained on it: ``per_fold[k]`` on the rows whose ``fold_of_row`` is k, the
    answers scattered back into row order. Only for the batch ``fold_of_row`` describes."""
    fold_of_row = np.asarray(fold_of_row)

    def run(batch: SceneBatch):  # type: ignore[no-untyped-def]
        if len(batch) != len(fold_of_row):
            raise ValueError(f"out_of_fold: {len(batch)} rows, folds given for {len(fold_of_row)}")
        parts = {}
        for k, fn in enumerate(per_fold):
            rows = np.flatnonzero(fold_of_row == k)
            if len(rows):
                parts[k] = (rows, fn(batch.select(rows)))
        first = next(iter(parts.values()))[1]
        keys = list(first) if isinstance(first, dict) else range(len(first))
        out = {}
        for key in keys:
            sample = first[key]
            full = np.zeros((len(batch),) + sample.shape[1:], dtype=sample.dtype)
            for rows, answer in parts.values():
                full[rows] = answer[key]
            out[key] = full
        return out if isinstance(first, dict) else tuple(out[i] for i in keys)

    return run


def evaluate(batch: SceneBatch, scene_ids: list[str], sources: list[str], methods: dict[str, Method],
             diagnoses: dict[str, Diagnosis] | None = None) -> EvalReport:
    """Score each method on ``batch`` (one AGENT sample per scene, with futures);
    ``diagnoses`` add per-scene columns (e.g. proposal recall) to the methods they name."""
    if batch.future is None or batch.future_mask is None:
        raise ValueError("evaluation needs ground-truth futures")
    if not batch.future_mask[:, 0].all():
        raise ValueError("every evaluated focal agent needs its full future")
    gt = batch.future[:, 0]  # [N, T, 2]
    speed = focal_speed(batch)
    report = EvalReport(scene_ids, sources, {}, scene_columns={"speed_mps": speed, **candidate_recall(batch)})
    for name, method in methods.items():
        traj, probs = method(batch)
        errors = forecast_errors(traj, probs, gt)
        report.summary[name] = summarize(errors)  # the means (diagnosis columns are not metrics)
        if diagnoses and name in diagnoses:
            errors = {**errors, **diagnoses[name](batch)}
        report.per_scene[name] = errors
    return report
