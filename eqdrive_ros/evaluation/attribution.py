"""Where a miss comes from: per-scene recall of the candidates and proposals, speed bands.

A forecast misses (minFDE > 2 m) at one of three stages, and each has its own column:

* ``candidate_recall``: the true 3 s endpoint lies within 2 m of a lane candidate path
  (the scene's lanes, any method's input); 1 - this is the floor the candidates put on MR;
* ``proposal_recall`` (goal decoder): within 2 m of a refined endpoint proposal the
  model scored -- the goals it *could* have picked;
* ``goal_mass`` (goal decoder): the probability mass its heatmap put within 2 m of the
  truth -- how much the scorer believed in the right place; the selection then picks 6.

The focal agent's speed at t0 (``speed_mps``: mean over the last 0.5 s) puts every scene
in a band (``SPEED_BANDS_MPS``), so MR can be compared band by band.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.inference import Forecaster, model_inputs
from eqdrive_ros.model.frame import to_frame
from eqdrive_ros.model.goal_decoder import heatmap

MISS_RADIUS_M = 2.0  # the argoverse miss threshold (metrics/forecasting.py)
SPEED_BANDS_MPS = (0.0, 1.0, 5.0, 10.0, 15.0)  # lower edges; the last band is open
SPEED_WINDOW_S = 0.5
STEP_S = 0.1
CHUNK = 512

# A diagnosis maps a batch to per-scene columns ({name: [B]}).
Diagnosis = Callable[[SceneBatch], dict[str, np.ndarray]]


def speed_band_names() -> list[str]:
    edges = SPEED_BANDS_MPS
    return [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:])] + [f">{edges[-1]:g}"]


def speed_band(speed: np.ndarray) -> np.ndarray:
    """[N] int: the band index of each speed (m/s)."""
    return np.searchsorted(np.asarray(SPEED_BANDS_MPS[1:]), np.asarray(speed), side="right")


def focal_speed(batch: SceneBatch) -> np.ndarray:
    """[B] float64 m/s: the focal agent's mean speed over the last ``SPEED_WINDOW_S``
    (its last valid steps; 0 with fewer than two)."""
    steps = int(round(SPEED_WINDOW_S / STEP_S))
    xy = batch.agents[:, 0].astype(np.float64)  # [B, T, 2]
    mask = batch.agent_mask[:, 0]  # [B, T]
    idx = np.arange(mask.shape[1])
    j1 = np.where(mask, idx, -1).max(1)  # [B] last valid step
    j0 = np.where(mask & (idx <= j1[:, None] - steps), idx, -1).max(1)  # the step ``steps`` before, if valid
    j0 = np.where(j0 >= 0, j0, np.where(mask, idx, mask.shape[1]).min(1))  # else the first valid step
    ok = mask.sum(1) >= 2
    rows = np.arange(len(batch))
    j0c, j1c = np.clip(j0, 0, mask.shape[1] - 1), np.clip(j1, 0, mask.shape[1] - 1)
    dist = np.linalg.norm(xy[rows, j1c] - xy[rows, j0c], axis=-1)
    return np.where(ok, dist / (np.maximum(j1c - j0c, 1) * STEP_S), 0.0)


def distance_to_polylines(point: np.ndarray, lines: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """point [B, 2], lines [B, L, K, 2], valid [B, L] -> [B] the distance from each point
    to its nearest valid polyline (inf when none is valid)."""
    a, b = lines[:, :, :-1].astype(np.float64), lines[:, :, 1:].astype(np.float64)  # [B, L, K-1, 2]
    p = point.astype(np.float64)[:, None, None, :]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)  # [B, L, K-1]
    d = np.sqrt((((a + t[..., None] * ab) - p) ** 2).sum(-1)).min(-1)  # [B, L]
    return np.where(valid, d, np.inf).min(-1, initial=np.inf)


def candidate_recall(batch: SceneBatch, radius_m: float = MISS_RADIUS_M) -> dict[str, np.ndarray]:
    """``candidate_recall`` [B] (0/1) and ``candidate_distance_m``: the true endpoint's
    distance to the nearest lane candidate."""
    if batch.future is None:
        raise ValueError("candidate recall needs ground-truth futures")
    end = batch.future[:, 0, -1]
    dist = np.concatenate([distance_to_polylines(end[s], batch.lanes[s], batch.lane_mask[s])
                           for s in _chunks(len(batch))]) if len(batch) else np.zeros(0)
    return {"candidate_recall": (dist <= radius_m).astype(np.float64), "candidate_distance_m": dist}


def _chunks(n: int) -> list[slice]:
    return [slice(i, min(i + CHUNK, n)) for i in range(0, n, CHUNK)]


@torch.inference_mode()
def goal_recall(forecaster: Forecaster, batch: SceneBatch, radius_m: float = MISS_RADIUS_M) -> dict[str, np.ndarray]:
    """``proposal_recall`` [B] (0/1: a valid refined proposal within ``radius_m`` of the
    true endpoint) and ``goal_mass`` [B] (the selection's heatmap mass within it) of a
    goal-decoder model; NaN columns for a model without one."""
    model = forecaster.model
    cfg = model.cfg
    if not cfg.goal_decoder or batch.future is None:
        nan = np.full(len(batch), np.nan)
        return {"proposal_recall": nan, "goal_mass": nan.copy()}
    device = next(model.parameters()).device
    recall, mass = [], []
    for s in _chunks(len(batch)):
        x = model_inputs(batch, s).to(device)
        out = model(x.agents, x.agent_mask, x.lanes, x.lane_mask)
        goal = out.goal
        assert goal is not None and out.heading is not None
        origin = x.agents[:, 0, -1]  # [b, 2] (the model's frame origin)
        end = torch.from_numpy(np.ascontiguousarray(batch.future[s, 0, -1])).to(device, goal.pos.dtype)
        end_f = to_frame((end - origin).unsqueeze(1), out.heading, 1.0 / cfg.scale)  # [b, 1, 2] model units
        near = ((goal.pos - end_f).square().sum(-1) <= (radius_m / cfg.scale) ** 2) & goal.valid  # [b, N]
        prob = heatmap(goal.logits, goal.vel, cfg, training=False)  # what the selection sees
        recall.append(near.any(-1).double().cpu().numpy())
        mass.append((prob * near).sum(-1).double().cpu().numpy())
    return {"proposal_recall": np.concatenate(recall), "goal_mass": np.concatenate(mass)}
