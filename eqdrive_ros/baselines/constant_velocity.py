"""Constant-velocity baseline: extrapolate the last observed velocity (one mode)."""

from __future__ import annotations

import numpy as np

from eqdrive_ros.baselines.kinematics import last_state
from eqdrive_ros.core.scene_builder import SceneBatch


def predict_constant_velocity(batch: SceneBatch, t_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns ([B, 1, t_out, 2] centred metres, [B, 1] probabilities = 1)."""
    pos, vel = last_state(batch.agents, batch.agent_mask)
    return _extrapolate(pos, vel, t_out)[:, None], np.ones((len(batch), 1))


def extrapolate_tracks(xy: np.ndarray, valid: np.ndarray, t_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Constant velocity straight from observed tracks (no scene needed: the node's cheap
    forecast for agents a cycle has no room for).

    xy: [N, T, 2] positions on the 0.1 s grid (any frame; invalid steps may be NaN);
    valid: [N, T]. Returns (the last valid position [N, 2], the next ``t_out`` positions
    [N, t_out, 2]), float64, velocity as in :func:`last_state`.
    """
    xy = np.asarray(xy, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    pos, vel = last_state(xy[:, None], valid[:, None])
    return pos, _extrapolate(pos, vel, t_out)


def _extrapolate(pos: np.ndarray, vel: np.ndarray, t_out: int) -> np.ndarray:
    """[B, 2] position and per-step velocity -> [B, t_out, 2] positions."""
    k = np.arange(1, t_out + 1, dtype=np.float64)[None, :, None]  # [1, T, 1]
    return pos[:, None, :] + vel[:, None, :] * k
