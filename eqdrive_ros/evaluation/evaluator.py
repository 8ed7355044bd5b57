"""Score forecasters on AGENT samples with the argoverse metrics; tables and files.

Every method sees the same SceneBatch (built by the one SceneBuilder) and is scored by
the same metric code; results come back per scene and as means per method.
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
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.metrics import forecast_errors, summarize

# A method maps a batch to ([B, H, T, 2] centred metres, [B, H] probabilities).
Method = Callable[[SceneBatch], tuple[np.ndarray, np.ndarray]]

MAIN_METRICS = ("minADE", "minFDE", "MR", "brier_minFDE", "minADE_indep", "minADE_1s", "minFDE_1s",
                "minADE_2s", "minFDE_2s")


@dataclass
class EvalReport:
    scene_ids: list[str]
    sources: list[str]
    per_scene: dict[str, dict[str, np.ndarray]]  # method -> metric -> [N]
    summary: dict[str, dict[str, float]] = field(default_factory=dict)  # method -> metric -> mean

    def to_json(self) -> dict[str, object]:
        return {"scenes": len(self.scene_ids), **self.summary}

    def markdown(self) -> str:
        methods = list(self.summary)
        cols = [m for m in MAIN_METRICS if all(m in self.summary[k] for k in methods)]
        lines = [
            f"Scenes: {len(self.scene_ids)} (AGENT only, K=6, 3 s horizon; metres)",
            "",
            "| method | " + " | ".join(cols) + " |",
            "|---|" + "---|" * len(cols),
        ]
        for name in methods:
            s = self.summary[name]
            lines.append(f"| {name} | " + " | ".join(f"{s[c]:.3f}" for c in cols) + " |")
        return "\n".join(lines)

    def write_json(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_json(), indent=2) + "\n")

    def write_csv(self, path: Path) -> None:
        methods = list(self.per_scene)
        metrics = [m for m in MAIN_METRICS if m in self.per_scene[methods[0]]]
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["scene_id", "source"] + [f"{m}.{k}" for m in methods for k in metrics])
            for i, sid in enumerate(self.scene_ids):
                w.writerow([sid, self.sources[i]] + [f"{self.per_scene[m][k][i]:.6f}" for m in methods for k in metrics])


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


def evaluate(batch: SceneBatch, scene_ids: list[str], sources: list[str], methods: dict[str, Method]) -> EvalReport:
    """Score each method on ``batch`` (one AGENT sample per scene, with futures)."""
    if batch.future is None or batch.future_mask is None:
        raise ValueError("evaluation needs ground-truth futures")
    if not batch.future_mask[:, 0].all():
        raise ValueError("every evaluated focal agent needs its full future")
    gt = batch.future[:, 0]  # [N, T, 2]
    report = EvalReport(scene_ids, sources, {})
    for name, method in methods.items():
        traj, probs = method(batch)
        errors = forecast_errors(traj, probs, gt)
        report.per_scene[name] = errors
        report.summary[name] = summarize(errors)
    return report
