"""An ensemble of EqDrive checkpoints: pool every member's H modes, choose H of them.

Each of N members predicts H modes with probabilities; the pool holds N*H modes with
probability p / N. Choosing H from the pool (shapes: B scenes, P = N*H pooled modes):

* ``"merge"`` (default): greedy by probability: take the most likely remaining mode,
  absorb every remaining mode whose endpoint lies within ``radius_m`` of its endpoint
  (the trajectories are averaged, weighted by probability, and their probabilities
  summed), repeat until H modes are chosen; the leftovers' probability is spread
  proportionally over the chosen modes (rows sum to 1).
* ``"nms"``: the same greedy order, but absorbed modes are dropped (endpoint NMS),
  measured here as worse for minFDE (DESIGN §3); kept to compare.

* ``"heatmap"``: goal-decoder members only: their proposal heatmaps are averaged and
  the modes chosen from them (model/goal_ensemble.py), not from the finished modes.

Latency is N forward passes (the members run one after another on the CPU).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.inference import Forecast, Forecaster, rank_modes

SELECTIONS = ("merge", "nms", "heatmap")
MODE_SELECTIONS = ("merge", "nms")  # what select_modes does; "heatmap" happens in the model
DEFAULT_RADIUS_M = 2.0


def select_modes(traj: np.ndarray, probs: np.ndarray, count: int, radius_m: float = DEFAULT_RADIUS_M,
                 method: str = "merge") -> tuple[np.ndarray, np.ndarray]:
    """traj [B, P, T, 2], probs [B, P] (rows sum to 1) -> ([B, count, T, 2], [B, count]),
    ranked by probability. Greedy, vectorised over B (a loop over the ``count`` picks)."""
    if method not in MODE_SELECTIONS:
        raise ValueError(f"unknown mode selection {method!r}; choose one of {', '.join(MODE_SELECTIONS)}")
    B, P, T, _ = traj.shape
    if P < count:
        raise ValueError(f"{P} pooled modes cannot give {count}")
    end = traj[:, :, -1].astype(np.float64)  # [B, P, 2]
    left = np.ones((B, P), dtype=bool)  # still in the pool
    rows = np.arange(B)
    out_t = np.zeros((B, count, T, 2), dtype=np.float64)
    out_p = np.zeros((B, count), dtype=np.float64)
    p = probs.astype(np.float64)
    for k in range(count):
        score = np.where(left, p, -np.inf)
        pick = score.argmax(1)  # [B]
        d = end - end[rows, pick][:, None, :]
        near = left & ((d * d).sum(-1) <= radius_m * radius_m)  # [B, P], includes pick
        near[rows, pick] = True
        if method == "nms":
            # keep the picked mode only; never absorb so much that fewer than count remain
            out_t[:, k] = traj[rows, pick]
            out_p[:, k] = p[rows, pick]
            enough = (left.sum(1) - near.sum(1)) >= (count - k - 1)
            drop = np.where(enough[:, None], near, False)
            drop[rows, pick] = True
            left &= ~drop
        else:
            enough = (left.sum(1) - near.sum(1)) >= (count - k - 1)
            near = np.where(enough[:, None], near, False)
            near[rows, pick] = True
            w = np.where(near, p, 0.0)  # [B, P]
            mass = w.sum(1)  # [B] > 0 (the pick)
            out_t[:, k] = np.einsum("bp,bptc->btc", w, traj) / np.maximum(mass, 1e-12)[:, None, None]
            out_p[:, k] = mass
            left &= ~near
    out_p /= np.maximum(out_p.sum(1, keepdims=True), 1e-12)
    t, q = rank_modes(out_t, out_p)
    return t.astype(traj.dtype), q.astype(probs.dtype)


class EnsembleForecaster:
    """N Forecasters whose pooled modes are reduced to H by :func:`select_modes`."""

    def __init__(self, members: Sequence[Forecaster], radius_m: float = DEFAULT_RADIUS_M, method: str = "merge"):
        if not members:
            raise ValueError("an ensemble needs at least one member")
        if method not in SELECTIONS:
            raise ValueError(f"unknown ensemble selection {method!r}; choose one of {', '.join(SELECTIONS)}")
        if len({(m.model.cfg.num_lanes, m.model.cfg.lane_points, m.model.cfg.num_agents) for m in members}) > 1:
            raise ValueError("ensemble members must share num_agents, num_lanes and lane_points")
        if method == "heatmap" and len(members) > 1:  # one forecaster over the heatmap-averaging model
            from eqdrive_ros.model.goal_ensemble import GoalEnsemble
            members = [Forecaster(GoalEnsemble([m.model for m in members]), members[0].max_batch)]
        self.members = list(members)
        self.model = self.members[0].model  # config of the first member (sizes, t_out)
        self.radius_m = radius_m
        self.method = method

    @classmethod
    def from_checkpoints(cls, paths: Sequence[Path], radius_m: float = DEFAULT_RADIUS_M,
                         method: str = "merge") -> "EnsembleForecaster":
        return cls([Forecaster.from_checkpoint(p) for p in paths], radius_m, method)

    def predict(self, batch: SceneBatch) -> Forecast:
        outs = [m.predict(batch) for m in self.members]
        if len(outs) == 1:
            return outs[0]
        traj = np.concatenate([o.traj_centred for o in outs], axis=1)  # [B, N*H, T, 2]
        probs = np.concatenate([o.probs for o in outs], axis=1) / len(outs)  # [B, N*H]
        h = outs[0].probs.shape[1]
        t, p = select_modes(traj, probs, h, self.radius_m, self.method)
        return Forecast(list(batch.focal_ids), batch.origin, t, p)
