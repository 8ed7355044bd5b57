"""PredictorCore: the node's logic without ROS — inputs in, one forecast per cycle out.

The ROS node (eqdrive_ros.ros.node) only converts messages to these calls and the
result to CDR bytes; the offline replay drives the very same object at exact sim-time
ticks. Inputs are validated here and every rejection is counted by reason.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from eqdrive_ros.core.lane_map import LaneMap, clean_polyline
from eqdrive_ros.core.scene_builder import AgentWindow, SceneBuilder
from eqdrive_ros.core.track_buffer import BufferConfig, TrackBuffer
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.inference import Forecaster, scene_config_for

LOG = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
WARM_UP_LANE_GAP_M = 3.5
WARM_UP_SPEED_MPS = 10.0
BURST_QUIET_S = 0.002  # a complete step is ready once no observation of it came for this long


@dataclass(frozen=True)
class CoreConfig:
    frame_id: str = "map"
    step_s: float = 0.1
    track_timeout_s: float = 2.0
    max_tracks: int = 512
    max_agents: int = 128  # predicted per cycle (the most recently seen first)
    lane_search_radius_m: float = 20.0


@dataclass
class CycleInput:
    """What a cycle needs, taken from the buffers at t0 (a snapshot: the buffers may change
    while the scene is built and the model runs, e.g. on another thread)."""

    t0_ns: int
    window: AgentWindow
    focal: list[int]
    lane_map: LaneMap
    started_s: float  # perf_counter at the start of the cycle


@dataclass
class CycleResult:
    """One cycle's forecast: agents × ranked modes, poses[0] = current position."""

    stamp_ns: int  # prediction time t0
    track_ids: list[str]  # [A]
    xy: np.ndarray  # [A, H, 1 + T_out, 2] float64 map frame
    probs: np.ndarray  # [A, H] descending per agent, rows sum to 1
    timings_ms: dict[str, float] = field(default_factory=dict)


class PredictorCore:
    def __init__(self, forecaster: Forecaster, cfg: CoreConfig | None = None):
        self.cfg = cfg or CoreConfig()
        self.forecaster = forecaster
        mc = forecaster.model.cfg
        self.scene_cfg = scene_config_for(mc, lane_radius_m=self.cfg.lane_search_radius_m)
        self.builder = SceneBuilder(self.scene_cfg)
        self.buffer = TrackBuffer(BufferConfig(step_s=self.cfg.step_s, history_steps=mc.t_in,
                                               timeout_s=self.cfg.track_timeout_s, max_tracks=self.cfg.max_tracks))
        self._lanes: dict[tuple[str, int], Centerline] = {}
        self._lane_map: LaneMap | None = None
        self._lanes_version = 0  # bumped by every lane change
        self.dropped: Counter[str] = Counter()
        self.last_t0_ns: int | None = None
        self.clock_resets = 0
        self.truncated_agents = 0
        self.settled_cycles = 0  # cycles that predicted the previous step (newest still arriving)
        # The two newest distinct observation stamps, when (wall time) the newest's first
        # and last observations arrived, and which tracks seen at the previous step have
        # not reported at the newest yet: a step whose burst may still be arriving is not
        # predicted yet.
        self._latest_ns: int | None = None
        self._latest_since_s = 0.0
        self._latest_last_s = 0.0
        self._previous_ns: int | None = None
        self._ids_latest: set[str] = set()
        self._pending: set[str] = set()
        self._had_previous = False

    # --- inputs ------------------------------------------------------------------
    def drop(self, reason: str) -> None:
        self.dropped[reason] += 1

    def on_track(self, track_id: str, stamp_ns: int, x: float, y: float, frame_id: str,
                 received_s: float = 0.0) -> bool:
        """One observation of one agent; False if rejected (counted by reason).
        ``received_s``: arrival (monotonic wall) time, used by ``tick(settle_s=...)``."""
        if frame_id != self.cfg.frame_id:
            self.drop("wrong_frame")
            return False
        reason = self.buffer.add(track_id, stamp_ns, x, y)
        if reason is not None:
            self.drop(reason.value)
            return False
        if self._latest_ns is None or stamp_ns > self._latest_ns:
            self._previous_ns, self._latest_ns, self._latest_since_s = self._latest_ns, stamp_ns, received_s
            self._had_previous = bool(self._ids_latest)
            self._pending = self._ids_latest
            self._pending.discard(track_id)
            self._ids_latest = {track_id}
            self._latest_last_s = received_s
        elif stamp_ns == self._latest_ns:
            self._ids_latest.add(track_id)
            self._pending.discard(track_id)
            self._latest_last_s = received_s
        elif self._previous_ns is None or stamp_ns > self._previous_ns:
            self._previous_ns = stamp_ns
        return True

    @property
    def newest_step_ns(self) -> int | None:
        """Stamp of the newest observation received (None before any, or after a reset)."""
        return self._latest_ns

    @property
    def newest_complete(self) -> bool:
        """Every track seen at the previous step has reported at the newest step."""
        return self._had_previous and not self._pending

    def ready_at_s(self, settle_s: float) -> float:
        """Wall time (monotonic) at which the newest step counts as complete (see
        :meth:`prediction_time`); in the past when it already does."""
        if self._latest_ns is None:
            return -math.inf
        settled = self._latest_since_s + settle_s
        return min(settled, self._latest_last_s + BURST_QUIET_S) if self.newest_complete else settled

    def set_lane(self, ns: str, lane_id: int, points: np.ndarray, frame_id: str) -> bool:
        """ADD/MODIFY a centerline (key = ns, id). Needs >= 2 finite points in our frame."""
        if frame_id and frame_id != self.cfg.frame_id:
            self.drop("wrong_frame")
            return False
        xy = clean_polyline(points)
        if xy is None:
            self.drop("bad_centerline")
            return False
        self._lanes[(ns, lane_id)] = Centerline(f"{ns}/{lane_id}", xy)
        self._lane_map = None
        self._lanes_version += 1
        return True

    def delete_lane(self, ns: str, lane_id: int) -> None:
        if self._lanes.pop((ns, lane_id), None) is not None:
            self._lane_map = None
            self._lanes_version += 1

    def clear_lanes(self) -> None:
        if self._lanes:
            self._lanes.clear()
            self._lane_map = None
            self._lanes_version += 1

    @property
    def num_lanes(self) -> int:
        return len(self._lanes)

    def lane_map(self) -> LaneMap:
        if self._lane_map is None:
            self._lane_map = LaneMap(list(self._lanes.values()))
        return self._lane_map

    def lanes_to_index(self) -> tuple[int, list[Centerline]] | None:
        """(version, lanes) when the lane map is out of date, else None: build
        ``LaneMap(lanes)`` without holding the input lock and :meth:`install_lane_map` it,
        so a big map update never blocks the inputs (a cycle would build it otherwise)."""
        return None if self._lane_map is not None else (self._lanes_version, list(self._lanes.values()))

    def install_lane_map(self, version: int, lane_map: LaneMap) -> bool:
        """Use ``lane_map`` (built from the lanes of ``version``) if no lane changed meanwhile."""
        if self._lane_map is not None or version != self._lanes_version:
            return False
        self._lane_map = lane_map
        return True

    # --- one cycle ---------------------------------------------------------------
    def prediction_time(self, now_ns: int, wall_s: float | None = None, settle_s: float = 0.0) -> int | None:
        """t0 = the newest observation, if it is not after ``now`` and not older than the
        track timeout (None: nothing to predict; tracks that went silent expire here).

        With ``wall_s`` (monotonic now) and ``settle_s`` > 0, the newest step's burst may
        still be arriving until it is complete (every track seen at the previous step has
        reported, and nothing more came for BURST_QUIET_S) or its first observation is
        ``settle_s`` old; until then t0 is the previous step (complete by then).
        """
        self.buffer.expire(now_ns)
        newest = self.buffer.newest_stamp_ns
        if newest is None or newest > now_ns + int(self.cfg.step_s * NS_PER_S / 2):
            return None
        fresh = wall_s is not None and settle_s > 0 and wall_s < self.ready_at_s(settle_s)
        if fresh and newest == self._latest_ns and self._previous_ns is not None:
            return self._previous_ns
        return newest

    def tick(self, now_ns: int, wall_s: float | None = None, settle_s: float = 0.0) -> CycleResult | None:
        """One timer tick at clock time ``now``: the forecast at t0 = the newest observation
        (see :meth:`prediction_time`), or None when there is nothing to predict (publish an
        empty result then).

        The node's timer and the offline bag replay both call exactly this (the offline
        replay without wall time: deterministic). A clock that went back by more than a
        step (a bag looped) predicts at ``now``, which makes :meth:`step` clear all buffers.
        """
        t0 = self.next_t0(now_ns, wall_s, settle_s)
        return None if t0 is None else self.step(t0)

    def next_t0(self, now_ns: int, wall_s: float | None = None, settle_s: float = 0.0) -> int | None:
        """The t0 a cycle at ``now`` predicts (:meth:`prediction_time`), or ``now`` itself
        when the clock went back by more than a step (:meth:`prepare` then clears)."""
        step_ns = int(round(self.cfg.step_s * NS_PER_S))
        t0 = self.prediction_time(now_ns, wall_s, settle_s)
        if self.last_t0_ns is not None and now_ns < self.last_t0_ns - step_ns:
            t0 = now_ns
        return t0

    def step(self, t0_ns: int) -> CycleResult:
        """Predict every track seen at t0 with enough history, in ONE batched forward."""
        return self.compute(self.prepare(t0_ns))

    def prepare(self, t0_ns: int) -> CycleInput:
        """The part of a cycle that reads the buffers (hold the input lock for it)."""
        tick = time.perf_counter()
        if self.last_t0_ns is not None and t0_ns < self.last_t0_ns:
            LOG.warning("clock jumped back by %.3f s: clearing all track buffers",
                        (self.last_t0_ns - t0_ns) / NS_PER_S)
            self.buffer.clear()
            self._latest_ns = self._previous_ns = None
            self._ids_latest, self._pending, self._had_previous = set(), set(), False
            self.clock_resets += 1
        if self._latest_ns is not None and t0_ns < self._latest_ns:
            self.settled_cycles += 1
        self.last_t0_ns = t0_ns
        self.buffer.expire(t0_ns)
        window = self.buffer.window(t0_ns)
        focal = window.eligible_focals(self.scene_cfg.min_valid_steps)
        if len(focal) > self.cfg.max_agents:
            self.truncated_agents += len(focal) - self.cfg.max_agents
            focal = focal[-self.cfg.max_agents :]  # buffer order: most recently seen last
        return CycleInput(t0_ns, window, focal, self.lane_map(), tick)

    def compute(self, inp: CycleInput) -> CycleResult:
        """Scene and forward of a prepared cycle (touches no buffer: no lock needed)."""
        batch = self.builder.build(inp.window, inp.focal, inp.lane_map)
        built = time.perf_counter()
        fc = self.forecaster.predict(batch)
        predicted = time.perf_counter()
        traj = fc.traj  # [A, H, T_out, 2] float64 map frame
        current = np.broadcast_to(fc.origin[:, None, None, :], traj.shape[:2] + (1, 2))
        xy = np.concatenate([current, traj], axis=2)
        return CycleResult(
            stamp_ns=inp.t0_ns, track_ids=fc.focal_ids, xy=xy, probs=fc.probs.astype(np.float64),
            timings_ms={"scene_ms": (built - inp.started_s) * 1e3, "model_ms": (predicted - built) * 1e3},
        )


def warm_up(forecaster: Forecaster, cfg: CoreConfig, agents: int) -> float:
    """One full cycle (scene with lane candidates + forward) on a generated scene of
    ``agents`` cars on parallel straight lanes, in a scratch core: the first forward of a
    process is several times slower than the next, so a node warms up before live data.
    Returns the cycle's wall time in ms."""
    scratch = PredictorCore(forecaster, replace(cfg, max_agents=agents, max_tracks=max(agents, 2)))
    t0 = 10 * NS_PER_S
    step_ns = int(round(cfg.step_s * NS_PER_S))
    steps = forecaster.model.cfg.t_in
    for a in range(agents):
        y = WARM_UP_LANE_GAP_M * a
        scratch.set_lane("warm_up", a, np.array([[-100.0, y], [200.0, y]]), cfg.frame_id)
        for k in range(steps):
            x = WARM_UP_SPEED_MPS * cfg.step_s * (k - steps + 1)
            scratch.on_track(f"warm_up_{a}", t0 - (steps - 1 - k) * step_ns, x, y, cfg.frame_id)
    start = time.perf_counter()
    scratch.step(t0)
    return (time.perf_counter() - start) * 1e3


def seconds_to_ns(seconds: float) -> int:
    return int(round(seconds * NS_PER_S)) if math.isfinite(seconds) else 0
