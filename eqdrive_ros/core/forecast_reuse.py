"""Recent model forecasts, kept per track and re-based to a later cycle.

When more agents are eligible than a cycle can give to the model (``max_agents``, the
cycle budget), the node rotates the agents beyond the nearest through the model's spare
slots; an agent left out of this cycle is answered with its own model forecast of a
recent cycle (``reuse_max_age_s``) rather than with constant velocity. Re-basing a
forecast made at t0' = t0 - d steps: every mode drops its first d poses, is extended by
d poses at its last velocity, and is moved so that it starts where the agent is at t0
(the error of the old forecast at t0 is taken out of every pose). ROS-free, numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ModelForecast:
    """One agent's model forecast of one cycle (map frame)."""

    t0_ns: int  # the cycle's prediction time
    xy: np.ndarray  # [H, 1 + T_out, 2] float64: poses at t0 + k steps, k = 0 .. T_out
    probs: np.ndarray  # [H]


def age_steps(made_ns: int, t0_ns: int, step_ns: int) -> int:
    """Whole steps from a forecast's t0 to ``t0_ns`` (rounded)."""
    return int(round((t0_ns - made_ns) / step_ns))


def rebase(forecast: ModelForecast, t0_ns: int, step_ns: int, position: np.ndarray) -> np.ndarray:
    """``forecast`` as poses at t0_ns + k steps, k = 0 .. T_out, starting at ``position``
    [2] (the agent at t0): [H, 1 + T_out, 2]. A forecast of t0_ns itself comes back
    unchanged; one older than its horizon is its last pose extended at its last velocity."""
    return rebase_many([forecast], t0_ns, step_ns, np.asarray(position, dtype=np.float64)[None])[0]


def rebase_many(forecasts: list[ModelForecast], t0_ns: int, step_ns: int, positions: np.ndarray) -> np.ndarray:
    """:func:`rebase` of R forecasts at once (one cycle's left-out agents): positions
    [R, 2] -> [R, H, 1 + T_out, 2]."""
    xy = np.stack([f.xy for f in forecasts])  # [R, H, 1 + T_out, 2]
    n = xy.shape[2] - 1  # T_out
    d = np.array([age_steps(f.t0_ns, t0_ns, step_ns) for f in forecasts])  # [R]
    if (d < 0).any():
        raise ValueError(f"a forecast of a t0 after {t0_ns} cannot answer for it (an earlier cycle)")
    vel = xy[:, :, -1] - xy[:, :, -2]  # [R, H, 2] per step, at the horizon
    k = d[:, None] + np.arange(n + 1)  # [R, 1 + T_out] indices into the old poses, past the horizon beyond n
    inside = np.minimum(k, n)
    out = np.take_along_axis(xy, inside[:, None, :, None], axis=2)  # [R, H, 1 + T_out, 2]
    out = out + (k - inside)[:, None, :, None] * vel[:, :, None]
    return out + (np.asarray(positions, dtype=np.float64)[:, None, None] - out[:, :, :1])
