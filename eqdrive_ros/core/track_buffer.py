"""TrackBuffer: recent observations of every tracked agent, resampled on demand.

Observations arrive one at a time (one message per agent per observation, stamps from
the tracker). The buffer validates each one, keeps a bounded history per track, forgets
tracks not seen for ``timeout_s``, and bounds the number of tracks (a flood of ids evicts
the least recently seen). :meth:`TrackBuffer.window` resamples every live track onto the
model's 0.1 s grid ending at t0, with a validity mask, as an :class:`AgentWindow`.

Stamps are integer nanoseconds (as in ROS headers): at epoch magnitudes (~1.7e9 s) a
float64 of seconds only resolves ~0.2 µs, which at 20 m/s is already a visible error.
Internally stamps are float seconds relative to the first stamp the buffer saw.

Pure Python/numpy: no ROS, no torch (DESIGN §1).
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from eqdrive_ros.core.scene_builder import AgentWindow


ROUNDING_SLACK_S = 1e-9  # stamps within this of the half-step tolerance count as within it
MIN_VELOCITY_GAP_S = 0.02  # extrapolate from two observations at least this far apart (noise / dt)


class Rejection(str, Enum):
    """Why an observation was not buffered (counted by reason in diagnostics)."""

    NON_FINITE = "non_finite"
    EMPTY_ID = "empty_id"
    OUT_OF_ORDER = "out_of_order"
    DUPLICATE = "duplicate"
    STALE = "stale"  # older than the track timeout relative to the newest data


@dataclass(frozen=True)
class BufferConfig:
    step_s: float = 0.1  # grid spacing (10 Hz)
    history_steps: int = 20  # T_in
    timeout_s: float = 2.0  # forget a track unseen for longer than this
    max_tracks: int = 512  # bound on live tracks; more evicts the least recently seen
    max_observations: int = 64  # per track (6.4 s at 10 Hz: more than the window needs)
    max_interp_gap_s: float = 0.35  # interpolate between observations at most this far apart
    # a track whose newest observation lies before t0 by at most this counts as seen at t0,
    # its t0 position extrapolated from its last two observations (trackers that stamp each
    # object at its own detection time spread one step's stamps); <= half a step: off (an
    # observation within half a step, at its own position). Below one step, so that a
    # synchronous tracker's previous frame never counts.
    seen_within_s: float = 0.09

    def __post_init__(self) -> None:
        for name in ("step_s", "timeout_s", "max_interp_gap_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("history_steps", "max_tracks", "max_observations"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)}")
        if not 0 <= self.seen_within_s < self.step_s:
            raise ValueError(f"seen_within_s must be in [0, step_s = {self.step_s}), got {self.seen_within_s}")

    @property
    def tolerance_s(self) -> float:
        """A grid step counts as observed if an observation lies within half a step."""
        return self.step_s / 2


@dataclass
class _Track:
    stamps: list[float] = field(default_factory=list)
    xy: list[tuple[float, float]] = field(default_factory=list)


class TrackBuffer:
    def __init__(self, cfg: BufferConfig | None = None):
        self.cfg = cfg or BufferConfig()
        self._tracks: OrderedDict[str, _Track] = OrderedDict()  # least recently seen first
        self.rejected: Counter[str] = Counter()
        self.evicted = 0
        self.expired = 0
        self.newest_stamp = -math.inf  # seconds relative to _epoch_ns
        self._epoch_ns: int | None = None
        self._newest_ns: int | None = None

    def __len__(self) -> int:
        return len(self._tracks)

    @property
    def newest_stamp_ns(self) -> int | None:
        """Stamp of the newest buffered observation (integer ns), None when empty."""
        return self._newest_ns if self._tracks else None

    @property
    def track_ids(self) -> list[str]:
        return list(self._tracks)

    def clear(self) -> None:
        """Forget everything (e.g. the clock jumped backwards: a bag looped)."""
        self._tracks.clear()
        self.newest_stamp = -math.inf
        self._epoch_ns = None
        self._newest_ns = None

    def _seconds(self, stamp_ns: int) -> float:
        if self._epoch_ns is None:
            self._epoch_ns = int(stamp_ns)
        return (int(stamp_ns) - self._epoch_ns) * 1e-9

    def add(self, track_id: str, stamp_ns: int, x: float, y: float) -> Rejection | None:
        """Buffer one observation (stamp in integer ns); returns why it was rejected, or None."""
        stamp = self._seconds(stamp_ns)
        reason = self._check(track_id, stamp, x, y)
        if reason is not None:
            self.rejected[reason.value] += 1
            return reason
        track = self._tracks.get(track_id)
        if track is None:
            if len(self._tracks) >= self.cfg.max_tracks:
                self._tracks.popitem(last=False)
                self.evicted += 1
            track = self._tracks[track_id] = _Track()
        else:
            self._tracks.move_to_end(track_id)
        track.stamps.append(stamp)
        track.xy.append((x, y))
        if len(track.stamps) > self.cfg.max_observations:
            del track.stamps[0], track.xy[0]
        if stamp > self.newest_stamp:
            self.newest_stamp = stamp
            self._newest_ns = int(stamp_ns)
        return None

    def _check(self, track_id: str, stamp: float, x: float, y: float) -> Rejection | None:
        if not track_id or not track_id.strip():
            return Rejection.EMPTY_ID
        if not (math.isfinite(stamp) and math.isfinite(x) and math.isfinite(y)):
            return Rejection.NON_FINITE
        if stamp < self.newest_stamp - self.cfg.timeout_s:
            return Rejection.STALE
        track = self._tracks.get(track_id)
        if track is not None and track.stamps:
            last = track.stamps[-1]
            if stamp == last:
                return Rejection.DUPLICATE
            if stamp < last:
                return Rejection.OUT_OF_ORDER
        return None

    def expire(self, now_ns: int) -> int:
        """Drop tracks whose last observation is older than ``now - timeout``."""
        if self._epoch_ns is None:
            return 0
        cutoff = self._seconds(now_ns) - self.cfg.timeout_s
        dead = [tid for tid, tr in self._tracks.items() if tr.stamps[-1] < cutoff]
        for tid in dead:
            del self._tracks[tid]
        self.expired += len(dead)
        return len(dead)

    def window(self, t0_ns: int) -> AgentWindow:
        """All live tracks on the grid t0 - (T-1)·dt, ..., t0 ([N, T, 2] float64, [N, T])."""
        cfg = self.cfg
        t0 = self._seconds(t0_ns)
        grid = t0 - cfg.step_s * np.arange(cfg.history_steps - 1, -1, -1, dtype=np.float64)  # [T]
        ids = list(self._tracks)
        # Only the observations from the last one before the grid's first step on can bracket
        # a grid step (the resampling reads nothing older): the rest of each history is skipped.
        since = [max(bisect_left(tr.stamps, grid[0]) - 1, 0) for tr in self._tracks.values()]  # [N]
        counts = np.fromiter((len(tr.stamps) - k for tr, k in zip(self._tracks.values(), since)), dtype=np.int64,
                             count=len(ids))
        width = int(counts.max()) if len(ids) else 0
        stamps = np.full((len(ids), width), np.inf)  # [N, M] padded with +inf (sorted rows)
        xy = np.zeros((len(ids), width, 2))  # [N, M, 2]
        flat_stamps: list[float] = []
        flat_xy: list[tuple[float, float]] = []
        for tr, k in zip(self._tracks.values(), since):  # one conversion to numpy for every track
            flat_stamps += tr.stamps[k:]
            flat_xy += tr.xy[k:]
        row = np.repeat(np.arange(len(ids)), counts)  # [O] track of each observation
        col = np.arange(len(row)) - np.repeat(np.cumsum(counts) - counts, counts)  # [O] its place in the track
        stamps[row, col] = flat_stamps
        xy[row, col] = np.array(flat_xy, dtype=np.float64).reshape(-1, 2)
        stamps[stamps > t0 + cfg.tolerance_s + ROUNDING_SLACK_S] = np.inf  # observations after t0 do not count
        grid_xy, valid = resample_many(stamps, xy, grid, cfg.tolerance_s, cfg.max_interp_gap_s)
        if cfg.seen_within_s > cfg.tolerance_s:
            extrapolate_to_t0(stamps, xy, t0, grid_xy, valid, cfg.seen_within_s, cfg.max_interp_gap_s)
        return AgentWindow(ids, grid_xy, valid)


def extrapolate_to_t0(stamps: np.ndarray, xy: np.ndarray, t0: float, grid_xy: np.ndarray, valid: np.ndarray,
                      within: float, max_gap: float) -> None:
    """In place: every track whose newest observation lies before t0, at most ``within``
    (grid_xy [N, T, 2], valid [N, T]; the last grid step is t0), and follows the one before
    it by at least MIN_VELOCITY_GAP_S (two detections a moment apart: their noise over the
    gap is no velocity) and at most ``max_gap`` gets a t0 position extrapolated from those two at constant
    velocity, and counts as seen at t0 -- also one within half a step, which the resampling
    put at its last position (no observation after t0 to interpolate towards). stamps
    [N, M] sorted, +inf padded (none after t0 + tolerance); xy [N, M, 2]. A track seen at
    t0 (or just after) is left as resampled; one seen once has no velocity: left out."""
    count = np.isfinite(stamps).sum(axis=1)  # [N]
    rows = np.flatnonzero(count >= 2)
    last = count[rows] - 1
    t_last = stamps[rows, last]  # [R]
    keep = t_last < t0
    rows, last, t_last = rows[keep], last[keep], t_last[keep]
    if not len(rows):
        return
    t_prev = stamps[rows, last - 1]
    age, gap = t0 - t_last, t_last - t_prev
    ok = (age <= within) & (gap >= MIN_VELOCITY_GAP_S) & (gap <= max_gap)
    rows, last, age, gap = rows[ok], last[ok], age[ok], gap[ok]
    x_last = xy[rows, last]  # [R, 2]
    velocity = (x_last - xy[rows, last - 1]) / gap[:, None]
    grid_xy[rows, -1] = x_last + velocity * age[:, None]
    valid[rows, -1] = True


def resample_many(stamps: np.ndarray, xy: np.ndarray, grid: np.ndarray, tolerance: float,
                  max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Observations of N tracks -> grid positions [N, T, 2] and mask [N, T].

    stamps: [N, M] sorted per row, padded at the end with +inf; xy: [N, M, 2].
    A grid time is valid when an observation lies within ``tolerance``; its position is
    interpolated linearly between the bracketing observations when they are at most
    ``max_gap`` apart, else it is the nearest observation.
    """
    n_tracks, n_grid = len(stamps), len(grid)
    count = np.isfinite(stamps).sum(axis=1)[:, None]  # [N, 1] real observations per track
    if stamps.shape[1] == 0:
        return np.full((n_tracks, n_grid, 2), np.nan), np.zeros((n_tracks, n_grid), dtype=bool)
    last = np.maximum(count - 1, 0)
    right = (stamps[:, :, None] < grid[None, None, :]).sum(axis=1)  # [N, T] first obs at/after
    left = np.minimum(np.maximum(right - 1, 0), last)
    right_c = np.minimum(right, last)
    s_left = np.take_along_axis(stamps, left, axis=1)  # [N, T]
    s_right = np.take_along_axis(stamps, right_c, axis=1)
    with np.errstate(invalid="ignore"):
        d_left = np.abs(grid - s_left)
        d_right = np.abs(s_right - grid)
        # half a step on both sides (an observation stamped exactly between two grid steps)
        # counts for both, whatever the float rounding of the seconds since the epoch
        valid = (np.minimum(d_left, d_right) <= tolerance + ROUNDING_SLACK_S) & (count > 0)
        gap = s_right - s_left
        interp = (right > 0) & (right < count) & (gap > 0) & (gap <= max_gap)
        w = np.where(interp, (grid - s_left) / np.where(interp, gap, 1.0), 0.0)[..., None]  # [N, T, 1]
    nearest = np.where(d_left <= d_right, left, right_c)
    xy_left = np.take_along_axis(xy, left[..., None], axis=1)  # [N, T, 2]
    xy_right = np.take_along_axis(xy, right_c[..., None], axis=1)
    lin = xy_left * (1.0 - w) + xy_right * w
    out = np.where(interp[..., None], lin, np.take_along_axis(xy, nearest[..., None], axis=1))
    out[~valid] = np.nan
    return out, valid


def resample(stamps: np.ndarray, xy: np.ndarray, grid: np.ndarray, tolerance: float, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """One track: sorted stamps [n], xy [n, 2] -> grid positions [T, 2] and mask [T]."""
    out, valid = resample_many(np.asarray(stamps, dtype=np.float64)[None], np.asarray(xy, dtype=np.float64)[None],
                               grid, tolerance, max_gap)
    return out[0], valid[0]
