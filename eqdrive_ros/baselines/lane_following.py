"""Lane-following baseline: keep the current speed along each nearby lane.

For each lane of the scene (nearest first) whose direction agrees with the agent's
motion, the agent is projected onto the lane and advanced along it at its current speed.
Where the lane ends within the horizon, the path continues into every lane of the scene
that starts where it ends (successors found geometrically: the scene has no topology),
so one lane can give several modes (straight / left / right at a junction); past the
last lane it goes straight on. The lateral offset from the centerline fades out over the
horizon. Up to H paths give H modes, weighted by proximity; with no usable lane the
prediction falls back to constant velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eqdrive_ros.baselines.constant_velocity import predict_constant_velocity
from eqdrive_ros.baselines.kinematics import last_state
from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.geometry import arc_lengths, points_at


@dataclass(frozen=True)
class LaneFollowingConfig:
    num_modes: int = 6
    max_lane_distance_m: float = 5.0  # lanes farther from the agent are not followed
    min_alignment: float = 0.0  # cos(angle) between motion and lane direction
    moving_speed_mps_per_step: float = 0.1  # below this (1 m/s) any direction is accepted
    proximity_scale_m: float = 1.5  # mode weight ∝ exp(-distance / scale)
    successor_gap_m: float = 2.0  # a lane starting this close to a lane's end continues it
    max_successor_depth: int = 3


def _project(point: np.ndarray, lane: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(distance, arc length, closest point, unit tangent) of ``point`` on polyline [K, 2]."""
    a, b = lane[:-1], lane[1:]
    ab = b - a
    seg_len2 = np.maximum((ab * ab).sum(-1), 1e-12)
    u = np.clip(((point - a) * ab).sum(-1) / seg_len2, 0.0, 1.0)
    closest = a + ab * u[:, None]
    d = np.sqrt(((closest - point) ** 2).sum(-1))
    i = int(d.argmin())
    seg_len = np.sqrt(seg_len2)
    arc = float(seg_len[:i].sum() + u[i] * seg_len[i])
    return float(d[i]), arc, closest[i], ab[i] / seg_len[i]


def _advance(lane: np.ndarray, arcs: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``arcs`` along the lane, straight beyond its end. [T, 2]."""
    seg = np.diff(lane, axis=0)
    cum = arc_lengths(lane)
    out = points_at(lane, arcs, cum)
    beyond = arcs > cum[-1]
    if beyond.any():
        tangent = seg[-1] / max(np.sqrt((seg[-1] ** 2).sum()), 1e-9)
        out[beyond] = lane[-1] + tangent * (arcs[beyond] - cum[-1])[:, None]
    return out


def _successors(lanes: np.ndarray, valid: np.ndarray, lane: np.ndarray, gap: float) -> list[int]:
    """Slots of lanes whose first point is within ``gap`` of ``lane``'s last point."""
    d = np.sqrt(((lanes[:, 0] - lane[-1]) ** 2).sum(-1))  # [L]
    return [int(i) for i in np.flatnonzero(valid & (d <= gap))]


def _paths(lanes: np.ndarray, valid: np.ndarray, start: np.ndarray, start_slot: int, need: float,
           cfg: LaneFollowingConfig) -> list[np.ndarray]:
    """Polylines from ``start`` (a lane piece) extended through successors until ``need`` m."""
    out: list[np.ndarray] = []
    stack = [(start, (start_slot,))]
    while stack and len(out) < cfg.num_modes:
        poly, visited = stack.pop()
        length = float(np.sqrt((np.diff(poly, axis=0) ** 2).sum(-1)).sum())
        nxt = []
        if length < need and len(visited) <= cfg.max_successor_depth:
            nxt = [i for i in _successors(lanes, valid, poly, cfg.successor_gap_m) if i not in visited]
        if not nxt:
            out.append(poly)
            continue
        for i in reversed(nxt):
            stack.append((np.vstack([poly, lanes[i][1:]]), visited + (i,)))
    return out


def predict_lane_following(
    batch: SceneBatch, t_out: int, cfg: LaneFollowingConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Returns ([B, H, t_out, 2] centred metres, [B, H] probabilities)."""
    cfg = cfg or LaneFollowingConfig()
    cv_traj, _ = predict_constant_velocity(batch, t_out)
    pos, vel = last_state(batch.agents, batch.agent_mask)
    speed = np.sqrt((vel * vel).sum(-1))  # [B] metres per step
    steps = np.arange(1, t_out + 1, dtype=np.float64)
    fade = 1.0 - steps / t_out  # lateral offset weight per step
    traj = np.repeat(cv_traj, cfg.num_modes, axis=1)  # [B, H, T, 2], CV-filled
    probs = np.zeros((len(batch), cfg.num_modes))
    for b in range(len(batch)):
        modes, weights = [], []
        for lane_slot in np.flatnonzero(batch.lane_mask[b]):
            if len(modes) == cfg.num_modes:
                break
            lane = batch.lanes[b, lane_slot].astype(np.float64)
            dist, arc, closest, tangent = _project(pos[b], lane)
            if dist > cfg.max_lane_distance_m:
                continue
            moving = speed[b] > cfg.moving_speed_mps_per_step
            if moving and float(vel[b] @ tangent) / speed[b] < cfg.min_alignment:
                continue
            # The lane from the agent's projection on, then through its successors.
            cum = arc_lengths(lane)
            ahead = np.vstack([closest[None], lane[cum > arc]])
            if len(ahead) < 2:
                ahead = np.vstack([closest[None], closest[None] + tangent])
            lanes_b = batch.lanes[b].astype(np.float64)
            for poly in _paths(lanes_b, batch.lane_mask[b], ahead, int(lane_slot), speed[b] * t_out, cfg):
                if len(modes) == cfg.num_modes:
                    break
                path = _advance(poly, speed[b] * steps)  # [T, 2]
                modes.append(path + (pos[b] - closest)[None, :] * fade[:, None])
                weights.append(np.exp(-dist / cfg.proximity_scale_m))
        if modes:
            traj[b, : len(modes)] = np.stack(modes)
            probs[b, : len(modes)] = np.asarray(weights) / np.sum(weights)
        else:
            probs[b, 0] = 1.0
    return traj, probs
