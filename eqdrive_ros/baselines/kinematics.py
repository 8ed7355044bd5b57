"""Last observed position and velocity of the focal agent, from a SceneBatch."""

from __future__ import annotations

import numpy as np


def last_state(agents: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and per-step velocity of slot 0 from its last two valid steps.

    agents: [B, A, T, 2]; mask: [B, A, T]. Returns ([B, 2], [B, 2]); velocity is zero
    for an agent with a single valid step. Gaps are divided out (per-step velocity).
    """
    xy = agents[:, 0].astype(np.float64)  # [B, T, 2]
    valid = mask[:, 0]  # [B, T]
    steps = np.arange(valid.shape[1])
    last = np.where(valid, steps, -1).max(axis=1)  # [B]
    prev = np.where(valid & (steps < last[:, None]), steps, -1).max(axis=1)  # [B]
    rows = np.arange(len(last))
    pos = xy[rows, last]
    has_prev = prev >= 0
    prev_safe = np.where(has_prev, prev, last)
    gap = np.maximum(last - prev_safe, 1)[:, None]
    vel = np.where(has_prev[:, None], (pos - xy[rows, prev_safe]) / gap, 0.0)
    return pos, vel
