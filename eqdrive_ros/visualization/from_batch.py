"""ForecastFigure from a SceneBatch row and a forecast (the common case)."""

from __future__ import annotations

import numpy as np

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.visualization.scene_plot import ForecastFigure


def figure_from_batch(batch: SceneBatch, row: int, traj: np.ndarray, probs: np.ndarray, title: str) -> ForecastFigure:
    """traj [H, T_out, 2] centred like ``batch``; probs [H]."""
    mask = batch.agent_mask[row]
    agents = batch.agents[row]
    neighbours = [agents[a][mask[a]] for a in range(1, agents.shape[0]) if mask[a].any()]
    truth = None
    if batch.future is not None and batch.future_mask is not None and batch.future_mask[row, 0].all():
        truth = batch.future[row, 0]
    return ForecastFigure(
        title=title,
        lanes=[batch.lanes[row, i] for i in np.flatnonzero(batch.lane_mask[row])],
        neighbours=neighbours,
        history=agents[0][mask[0]],
        prediction=traj,
        probs=probs,
        truth=truth,
    )
