"""SceneBuilder: tracks + lanes at one time t0 -> model input, one scene per focal agent.

This is the ONLY place where model inputs are made: training, offline evaluation and the
ROS node all call :meth:`SceneBuilder.build` (no train/serve skew).

A scene for focal agent f (DESIGN §2): slot 0 = f, slots 1..A-1 = the nearest other
agents present at t0 (by distance at t0), padded slots masked; the L nearest lanes, each
clipped to an arc-length window around the agent and resampled to K points. Positions
stay float64 until they are centred on f's position at t0, then become float32.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from eqdrive_ros.core.lane_candidates import (DEFAULT_CACHE_ENTRIES, CandidateConfig, LaneGraphCache, lane_candidates,
                                             travel_headings)
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.data.records import Scene


@dataclass(frozen=True)
class SceneConfig:
    """Geometry of a model input (paper values)."""

    t_in: int = 20  # observed steps (2 s at 10 Hz)
    t_out: int = 30  # predicted steps (3 s)
    num_agents: int = 4  # A: focal + 3 neighbours
    # neighbours farther than this at t0 are never slots: the training scenes' neighbours
    # lie within 202 m (99.9 % within 106 m); a car kilometres away is no neighbour and,
    # out of that distribution, wrecks the forecast (seen on a Lanelet2 map: 170 m off)
    neighbour_radius_m: float = 150.0
    num_lanes: int = 10  # L
    lane_points: int = 100  # K
    lane_radius_m: float = 20.0  # lanes farther than this from the agent are never candidates
    # Every lane candidate is a path sampled uniformly in arc length from lane_behind_m
    # behind the agent's projection onto it to lane_ahead_m ahead (through predecessors /
    # successors): with K = 100 points over 99 m the spacing is 1 m and the projection is
    # point ``lane_origin_index`` = 20 of every candidate.
    lane_behind_m: float = 20.0
    lane_ahead_m: float = 79.0  # ~80 m: 3 s at 26 m/s
    min_valid_steps: int = 2  # a focal agent needs at least this many observed steps
    # training samples: every track seen at t0 and at every future step with at least
    # this many observed past steps is a focal sample (t_in = full-length tracks only;
    # fewer adds the tracks that appeared during the observation, as the node sees them)
    train_min_past_steps: int = 20
    # training windows that end this many steps before the scene's t0 as well (time-shift
    # augmentation: another position and future of the same tracks; the steps before the
    # scene's first are masked, so their tracks count as full-length with the steps there)
    train_t0_shifts: tuple[int, ...] = ()
    # candidate start lanes (core/lane_candidates.py): the nearest lanes within
    # lane_start_radius_m whose direction is within lane_max_heading_deg of the agent's
    # travel over its last heading_window steps (any direction below heading_moving_m)
    lane_start_lanes: int = 2
    lane_start_radius_m: float = 4.0
    lane_max_heading_deg: float = 60.0
    heading_window: int = 10
    heading_moving_m: float = 1.0

    def __post_init__(self) -> None:
        shifts = tuple(sorted(int(v) for v in self.train_t0_shifts))  # a list from asdict / YAML; any order
        bad = [v for v in shifts if not 0 < v <= self.t_in - self.min_valid_steps]
        if bad or len(set(shifts)) != len(shifts):
            raise ValueError(f"train_t0_shifts must be distinct steps in 1..{self.t_in - self.min_valid_steps}, "
                             f"got {list(shifts)}")
        object.__setattr__(self, "train_t0_shifts", shifts)

    def candidate_config(self) -> CandidateConfig:
        return CandidateConfig(count=self.num_lanes, num_points=self.lane_points, behind_m=self.lane_behind_m,
                               ahead_m=self.lane_ahead_m, start_lanes=self.lane_start_lanes,
                               start_radius_m=self.lane_start_radius_m, fallback_radius_m=self.lane_radius_m,
                               max_heading_deg=self.lane_max_heading_deg)

    @property
    def lane_spacing_m(self) -> float:
        """Arc length between consecutive candidate points."""
        return (self.lane_behind_m + self.lane_ahead_m) / max(self.lane_points - 1, 1)

    @property
    def lane_origin_index(self) -> int:
        """Index of the candidate point at the agent's projection (arc length lane_behind_m)."""
        return int(round(self.lane_behind_m / self.lane_spacing_m))


@dataclass
class AgentWindow:
    """All tracks on the model's time grid around t0 (the last observed step)."""

    track_ids: list[str]  # [N]
    xy: np.ndarray  # [N, T_in, 2] float64, map frame
    valid: np.ndarray  # [N, T_in] bool
    future: np.ndarray | None = None  # [N, T_out, 2] float64 (ground truth), if known
    future_valid: np.ndarray | None = None  # [N, T_out] bool

    def eligible_focals(self, min_valid_steps: int) -> np.ndarray:
        """Indices of tracks that can be predicted: seen at t0 with enough history."""
        ok = self.valid[:, -1] & (self.valid.sum(axis=1) >= min_valid_steps)
        return np.flatnonzero(ok)

    def full_length(self, min_past_steps: int | None = None) -> np.ndarray:
        """Indices of training focals: tracks observed at every future step and at t0 with
        at least ``min_past_steps`` past steps (None: every past step)."""
        if min_past_steps is None or min_past_steps >= self.valid.shape[1]:
            ok = self.valid.all(axis=1)
        else:
            ok = self.valid[:, -1] & (self.valid.sum(axis=1) >= max(min_past_steps, 1))
        if self.future_valid is not None:
            ok &= self.future_valid.all(axis=1)
        return np.flatnonzero(ok)


@dataclass
class SceneBatch:
    """Model input for B focal agents (numpy). Centred coordinates are float32 metres."""

    focal_ids: list[str]  # [B]
    origin: np.ndarray  # [B, 2] float64: focal position at t0 in the map frame
    agent_index: np.ndarray  # [B, A] int64 index into the window's tracks, -1 = padded
    agents: np.ndarray  # [B, A, T_in, 2] float32, centred; 0 where masked
    agent_mask: np.ndarray  # [B, A, T_in] bool
    lanes: np.ndarray  # [B, L, K, 2] float32, centred; 0 where masked
    lane_mask: np.ndarray  # [B, L] bool
    future: np.ndarray | None = None  # [B, A, T_out, 2] float32, centred
    future_mask: np.ndarray | None = None  # [B, A, T_out] bool

    def __len__(self) -> int:
        return len(self.focal_ids)

    @staticmethod
    def concat(batches: Sequence["SceneBatch"]) -> "SceneBatch":
        """Stack several batches along B (all with or all without futures)."""
        out = {}
        for f in fields(SceneBatch):
            parts = [getattr(b, f.name) for b in batches]
            if f.name == "focal_ids":
                out[f.name] = [i for p in parts for i in p]
            elif any(p is None for p in parts):
                out[f.name] = None
            else:
                out[f.name] = np.concatenate(parts, axis=0)
        return SceneBatch(**out)

    def select(self, index: np.ndarray) -> "SceneBatch":
        """Rows ``index`` of every array."""
        out = {}
        for f in fields(SceneBatch):
            value = getattr(self, f.name)
            if f.name == "focal_ids":
                out[f.name] = [value[i] for i in index]
            else:
                out[f.name] = None if value is None else value[index]
        return SceneBatch(**out)


def window_from_scene(scene: Scene, cfg: SceneConfig, shift: int = 0) -> AgentWindow:
    """Cut the model's window out of a dataset scene: t0 = the last observed step
    (``shift`` steps earlier for a time-shifted training window, whose steps before the
    scene's first are masked).

    Argoverse 1 observes 20 steps (all of them are used); Argoverse 2 observes 50 (the
    last 20 are used) and has 60 future steps (the first 30 are the target).
    """
    t0 = scene.num_observed - shift
    start = t0 - cfg.t_in
    if start < 0 and (shift == 0 or t0 < 1):
        raise ValueError(f"scene {scene.scene_id} observes {scene.num_observed} steps, the model needs {cfg.t_in}")
    pad = max(0, -start)
    past = slice(start + pad, t0)
    xy = np.concatenate([np.full((len(scene.track_ids), pad, 2), np.nan), scene.xy[:, past]], axis=1)
    valid = np.concatenate([np.zeros((len(scene.track_ids), pad), dtype=bool), scene.valid[:, past]], axis=1)
    future = future_valid = None
    if scene.num_steps >= t0 + cfg.t_out:
        fut = slice(t0, t0 + cfg.t_out)
        future, future_valid = scene.xy[:, fut], scene.valid[:, fut]
    return AgentWindow(list(scene.track_ids), xy, valid, future, future_valid)


class SceneBuilder:
    """Builds :class:`SceneBatch` es from an :class:`AgentWindow` and a :class:`LaneMap`.

    The lane graph searches of the last few lane maps built with (the cities of a dataset,
    or a node's map and its update) are memoised across builds (``lane_cache``: at most
    ``cache_entries`` searches in all, a map's dropped once the map is gone; the scenes are
    identical to uncached ones). ``cache_entries=None``: no cache.
    """

    def __init__(self, cfg: SceneConfig | None = None, cache_entries: int | None = DEFAULT_CACHE_ENTRIES):
        self.cfg = cfg or SceneConfig()
        self.lane_cache = None if cache_entries is None else LaneGraphCache(cache_entries)

    def select_agents(self, window: AgentWindow, focal: np.ndarray) -> np.ndarray:
        """Slots per focal: itself, then the nearest others present at t0 within
        ``neighbour_radius_m``. [F, A], -1 = pad."""
        cfg = self.cfg
        last = np.where(window.valid[:, -1:], window.xy[:, -1], np.inf)  # [N, 2]
        diff = last[focal][:, None, :] - last[None, :, :]  # [F, N, 2]
        with np.errstate(invalid="ignore"):
            dist = np.sqrt((diff * diff).sum(-1))  # [F, N], inf / nan for absent
        dist[~np.isfinite(dist) | (dist > cfg.neighbour_radius_m)] = np.inf
        dist[np.arange(len(focal)), focal] = -1.0  # the focal agent always goes first
        return nearest_first(dist, cfg.num_agents)

    def lanes_for(self, lane_map: LaneMap | None, points: np.ndarray,
                  headings: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The L lane candidate paths of agents at ``points`` [B, 2] travelling along
        ``headings`` [B, 2] (unit; zero rows or None: direction unknown), centred on their
        point: ([B, L, K, 2] float32, 0 where masked; [B, L] mask)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if headings is None:
            headings = np.zeros_like(points)
        return lane_candidates(lane_map, points, headings, self.cfg.candidate_config(), self.lane_cache,
                               centred=True)  # centred while still float64, then float32

    def build(
        self, window: AgentWindow, focal: Sequence[int] | np.ndarray, lane_map: LaneMap | None
    ) -> SceneBatch:
        """One scene per focal index (each must be valid at t0)."""
        focal = np.asarray(focal, dtype=np.int64)
        if focal.size and not window.valid[focal, -1].all():
            raise ValueError("every focal agent must be observed at t0")
        slots = self.select_agents(window, focal)  # [B, A]
        origin = window.xy[focal, -1].astype(np.float64)  # [B, 2]
        present = slots >= 0
        safe = np.where(present, slots, 0)

        mask = window.valid[safe] & present[:, :, None]  # [B, A, T_in]
        centred = window.xy[safe] - origin[:, None, None, :]  # [B, A, T_in, 2] float64
        agents = np.where(mask[..., None], centred, 0.0).astype(np.float32)

        headings = travel_headings(window.xy[focal], window.valid[focal], self.cfg.heading_window,
                                   self.cfg.heading_moving_m)  # [B, 2]
        lanes, lane_mask = self.lanes_for(lane_map, origin, headings)  # [B, L, K, 2] float32 centred, [B, L]

        future = future_mask = None
        if window.future is not None and window.future_valid is not None:
            future_mask = window.future_valid[safe] & present[:, :, None]  # [B, A, T_out]
            fut = window.future[safe] - origin[:, None, None, :]
            future = np.where(future_mask[..., None], fut, 0.0).astype(np.float32)

        return SceneBatch(
            focal_ids=[window.track_ids[i] for i in focal],
            origin=origin,
            agent_index=slots,
            agents=agents,
            agent_mask=mask,
            lanes=lanes,
            lane_mask=lane_mask,
            future=future,
            future_mask=future_mask,
        )


def nearest_first(dist: np.ndarray, count: int) -> np.ndarray:
    """Per row of ``dist`` [F, N], the columns of the ``count`` smallest finite values,
    smallest first and ties by column (as a stable sort orders them); -1 pads rows with fewer:
    [F, count] int64 (NaN counts as absent). Only the candidates up to each row's count-th
    smallest value are sorted."""
    dist = np.where(np.isnan(dist), np.inf, dist)
    n_rows, n_cols = dist.shape
    finite = np.isfinite(dist)
    if n_cols > count > 0:
        kth = np.partition(dist, count - 1, axis=1)[:, count - 1:count]  # [F, 1] the count-th smallest
        finite &= dist <= kth
    rows, cols = np.nonzero(finite)  # [C] the candidates, row by row
    order = np.lexsort((cols, dist[rows, cols], rows))  # by row, then distance, then column
    rows, cols = rows[order], cols[order]
    rank = np.arange(len(rows)) - np.searchsorted(rows, rows, side="left")  # [C] place within its row
    take = rank < count
    out = np.full((n_rows, max(count, 0)), -1, dtype=np.int64)
    out[rows[take], rank[take]] = cols[take]
    return out
