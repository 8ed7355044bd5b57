"""Constant-velocity baseline: extrapolate the last observed velocity (one mode)."""

from __future__ import annotations

import numpy as np

from eqdrive_ros.baselines.kinematics import last_state
from eqdrive_ros.core.scene_builder import SceneBatch


def predict_constant_velocity(batch: SceneBatch, t_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Returns ([B, 1, t_out, 2] centred metres, [B, 1] probabilities = 1)."""
    pos, vel = last_state(batch.agents, batch.agent_mask)
    k = np.arange(1, t_out + 1, dtype=np.float64)[None, :, None]  # [1, T, 1]
    traj = pos[:, None, :] + vel[:, None, :] * k  # [B, T, 2]
    return traj[:, None], np.ones((len(batch), 1))
