"""Figures of replayed scenes (the library behind ``eqdrive-bag plot``).

One panel per scene, as in the paper: lanes, the focal history, the other agents'
histories, the ground truth and the 6 predictions shaded by probability; drawn from a
recording and its input bag only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import SceneBag
from eqdrive_ros.bags.scoring import collect
from eqdrive_ros.visualization.scene_plot import ForecastFigure, save_figures

HISTORY_S = 2.0  # how much of the other agents' past to draw


def plot_scenes(recorded_path: Path, input_path: Path, out: Path, limit: int = 6,
                scene_ids: Sequence[str] | None = None, columns: int = 3, progress: bool = False) -> Path:
    """Write a PNG with one panel per scene: ``scene_ids``, or else the first ``limit``."""
    with SceneBag(recorded_path) as recorded, SceneBag(input_path) as inputs:
        pairs, missing = collect(recorded, inputs, progress)
        if scene_ids:
            unknown = sorted(set(scene_ids) - {p.info.scene_id for p in pairs})
            if unknown:
                raise BagError(recorded_path, f"no scored prediction for scene(s) {', '.join(unknown)}")
            pairs = [p for p in pairs if p.info.scene_id in set(scene_ids)]
        else:
            pairs = pairs[:limit]
        if not pairs:
            raise BagError(recorded_path, "no scene with a prediction of its focal agent to plot")
        lane_sets = inputs.centerlines()
        tracks = inputs.tracks()
    figures = []
    for p in pairs:
        t0 = p.info.observation_end_ns
        lanes = next((ls for stamp, ls in reversed(lane_sets) if stamp <= t0), [])
        neighbours = []
        for tid, tr in tracks.items():
            if tid == p.info.focal_track_id:
                continue
            past = (tr.stamps_ns <= t0) & (tr.stamps_ns > t0 - int(HISTORY_S * 1e9))
            if past.any() and tr.stamps_ns[past][-1] == t0:  # present at t0
                neighbours.append(tr.xy[past] - p.origin)
        history = p.history[-int(HISTORY_S * 10):] - p.origin
        minfde = float(np.min(np.linalg.norm(p.prediction[:, -1] - p.truth[-1], axis=-1)))
        figures.append(ForecastFigure(
            title=f"scene {p.info.scene_id} ({p.info.city}): minFDE {minfde:.2f} m",
            lanes=[lane - p.origin for lane in lanes], neighbours=neighbours, history=history,
            prediction=p.prediction - p.origin, probs=p.probs, truth=p.truth - p.origin))
    return save_figures(figures, Path(out), columns=columns)
