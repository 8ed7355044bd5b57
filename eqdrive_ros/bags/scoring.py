"""Score a recording against its input bag (the library behind ``eqdrive-bag score``).

For each scene of the input bag: the prediction made at the end of its observation
(header stamp t0 = observation end) for its focal agent, against the focal agent's next
steps in the bag's own tracks (the ground truth), with the metric code of
``eqdrive-eval`` (:func:`eqdrive_ros.metrics.forecast_errors`). Errors are computed in the
focal agent's centred frame, exactly as the evaluator does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import MalformedMessage, SceneBag, deserialize
from eqdrive_ros.bags.topics import PREDICTIONS, SceneInfo
from eqdrive_ros.client import PredictionFormatError, Predictions, decode_predictions
from eqdrive_ros.evaluation.evaluator import EvalReport, strict_json
from eqdrive_ros.metrics import forecast_errors, summarize
from eqdrive_ros.ros.decoders import DecodeError, marker_array_stamp

METHOD = "model"  # the same key as eqdrive-eval --json: one JSON shape for every scoring command


@dataclass
class ScenePrediction:
    info: SceneInfo
    origin: np.ndarray  # [2] focal position at t0, map frame
    history: np.ndarray  # [t, 2] focal observed positions up to t0
    truth: np.ndarray  # [T_out, 2] map frame
    prediction: np.ndarray  # [H, T_out, 2] map frame (pose 0 dropped)
    probs: np.ndarray  # [H]
    others: Predictions  # the whole cycle (for plots)


@dataclass
class ScoreReport:
    report: EvalReport
    missing: list[tuple[str, str]] = field(default_factory=list)  # (scene id, why not scored)

    def markdown(self) -> str:
        text = self.report.markdown()
        if self.missing:
            text += f"\n\nNot scored: {len(self.missing)} scene(s): " + "; ".join(
                f"{sid} ({why})" for sid, why in self.missing[:10]) + (" ..." if len(self.missing) > 10 else "")
        return text

    def to_json(self) -> dict[str, object]:
        return {**self.report.to_json(), "not_scored": [{"scene_id": s, "reason": r} for s, r in self.missing]}

    def write_json(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(strict_json(self.to_json()) + "\n")


def focal_predictions(recorded: SceneBag, infos: list[SceneInfo], progress: bool = False) -> dict[str, Predictions]:
    """The last recorded prediction at each scene's observation end that holds its focal
    agent, by scene id."""
    recorded.require(PREDICTIONS)
    wanted: dict[int, list[SceneInfo]] = {}
    for info in infos:
        wanted.setdefault(info.observation_end_ns, []).append(info)
    found: dict[str, Predictions] = {}
    total = recorded.topics[PREDICTIONS].msgcount
    for _, _, raw in tqdm(recorded.messages([PREDICTIONS]), total=total, desc="score", unit="cycle",
                          disable=not progress):
        try:
            t0 = marker_array_stamp(raw)
        except DecodeError:
            continue
        scenes = [i for i in wanted.get(t0, []) if i.focal_track_id.encode() in raw]
        if not scenes:
            continue
        try:
            pred = decode_predictions(deserialize(raw, "visualization_msgs/msg/MarkerArray"))
        except (PredictionFormatError, MalformedMessage) as exc:
            raise BagError(recorded.path, f"malformed prediction message at t0={t0}: {exc}") from None
        for info in scenes:
            if info.focal_track_id in pred.track_ids:
                found[info.scene_id] = pred
    return found


def collect(recorded: SceneBag, inputs: SceneBag, progress: bool = False) -> tuple[list[ScenePrediction], list[tuple[str, str]]]:
    """Pair each input scene with its recorded focal prediction and ground truth."""
    infos = inputs.scene_infos()
    if not infos:
        raise BagError(inputs.path, "holds no scene info: nothing to score")
    preds = focal_predictions(recorded, infos, progress)
    tracks = inputs.tracks({i.focal_track_id for i in infos})
    pairs, missing = [], []
    for info in infos:
        pred = preds.get(info.scene_id)
        if pred is None:
            missing.append((info.scene_id, "no prediction of the focal agent at the observation end"))
            continue
        a = pred.track_ids.index(info.focal_track_id)
        t_out = pred.xy.shape[2] - 1
        if info.future_steps < t_out:
            missing.append((info.scene_id, f"{info.future_steps} future steps in the bag, {t_out} needed"))
            continue
        track = tracks.get(info.focal_track_id)
        if track is None:
            missing.append((info.scene_id, "no track messages of the focal agent in the input bag"))
            continue
        future_ns = info.observation_end_ns + info.step_ns * np.arange(0, t_out + 1, dtype=np.int64)
        xy, ok = track.at(future_ns)
        if not ok.all():
            missing.append((info.scene_id, "the focal agent's future has gaps"))
            continue
        past = track.stamps_ns <= info.observation_end_ns
        pairs.append(ScenePrediction(info, xy[0], track.xy[past], xy[1:], pred.xy[a, :, 1:], pred.probs[a], pred))
    return pairs, missing


def score(recorded_path: Path, input_path: Path, progress: bool = False) -> ScoreReport:
    """Score the recording ``recorded_path`` against the scene bag ``input_path``."""
    with SceneBag(recorded_path) as recorded, SceneBag(input_path) as inputs:
        pairs, missing = collect(recorded, inputs, progress)
    if not pairs:
        reasons = sorted({why for _, why in missing})
        hint = f"; was it recorded from {input_path}?" if any("no prediction" in r for r in reasons) else ""
        raise BagError(recorded_path, f"no scene could be scored ({len(missing)} scene(s): {'; '.join(reasons)}){hint}")
    # Centred on the focal agent at t0, as eqdrive-eval's SceneBatch is (float32 truth).
    origin = np.stack([p.origin for p in pairs])[:, None, :]  # [N, 1, 2]
    truth = (np.stack([p.truth for p in pairs]) - origin).astype(np.float32)  # [N, T, 2]
    pred = np.stack([p.prediction for p in pairs]) - origin[:, None]  # [N, H, T, 2]
    probs = np.stack([p.probs for p in pairs])  # [N, H]
    errors = forecast_errors(pred, probs, truth)
    ids = [p.info.scene_id for p in pairs]
    report = EvalReport(ids, [p.info.source for p in pairs], {METHOD: errors}, {METHOD: summarize(errors)})
    return ScoreReport(report, missing)
