"""PredictorCore: the node's logic without ROS — inputs in, one forecast per cycle out.

The ROS node (eqdrive_ros.ros.node) only converts messages to these calls and the
result to CDR bytes; the offline replay drives the very same object at exact sim-time
ticks. Inputs are validated here and every rejection is counted by reason.

Agents that matter first: when more agents are eligible at t0 than a cycle can predict
(``max_agents``, and with ``cycle_budget_ms`` what of the budget the cycle's measured fixed
part leaves, over the measured cost per agent), the model predicts those nearest the ego
(``on_ego``; the most recently seen without one). With ``reuse_max_age_s`` > 0 (the default) only half of the model's slots
go to the nearest; the other half rotate through the rest, those whose model forecast is
oldest first, and an agent left out of a cycle is answered with its own model forecast of
a recent cycle re-based to t0 (forecast_reuse.py), marked "prev". The rest get a cheap
constant-velocity forecast, marked "cv".
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace

import numpy as np

from eqdrive_ros.baselines.constant_velocity import extrapolate_tracks
from eqdrive_ros.core.forecast_kinds import CV, MODEL, PREVIOUS, PRIORITY_EGO, PRIORITY_RECENT
from eqdrive_ros.core.forecast_reuse import ModelForecast, age_steps, rebase_many
from eqdrive_ros.core.lane_map import LaneMap, clean_polyline
from eqdrive_ros.core.scene_builder import AgentWindow, SceneBuilder
from eqdrive_ros.core.track_buffer import BufferConfig, TrackBuffer
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.inference import Forecaster, scene_config_for  # or a RoutedForecaster (history_routing.py)

LOG = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
WARM_UP_LANE_GAP_M = 3.5
WARM_UP_SPEED_MPS = 10.0
WARM_UP_SHORT_STEPS = 2  # every second warm-up car: seen at its last 2 steps only (the node's minimum)
BURST_QUIET_S = 0.002  # a complete step is ready once no observation of it came for this long
# an incomplete step (a track vanished, or its burst is still coming) waits past settle_s while
# its observations keep arriving closer together than this (CoreConfig.arriving_quiet_s, the
# node's input_quiet_ms), for at most one step after its burst began
ARRIVING_QUIET_S = 0.010
# a step whose burst holds all but this share of the previous step's tracks (those that vanished:
# a tracker's churn) is as good as complete once quiet for arriving_quiet_s
VANISHED_SHARE = 0.05
COST_EMA_ALPHA = 0.2  # weight of the newest cycle in the moving average of the cost per predicted agent
# a cycle budget never leaves the model fewer agents than this (at most max_agents): below it a cycle's cost is
# mostly its fixed part, which fewer agents would not save (an ONNX call for 1 agent takes a quarter of one for 16)
MIN_BUDGET_AGENTS = 16
LIMIT_MAX_AGENTS = "max_agents"  # what capped a cycle (CycleInput.limited_by)
LIMIT_BUDGET = "cycle_budget_ms"
NEAREST_SHARE = 0.5  # with reuse: this share of the model's slots always goes to the nearest agents
NEVER_PREDICTED = np.iinfo(np.int64).max  # the age (steps) of an agent without a model forecast yet


@dataclass(frozen=True)
class CoreConfig:
    frame_id: str = "map"
    step_s: float = 0.1
    track_timeout_s: float = 2.0
    seen_within_s: float = 0.09  # seen at t0: newest observation at most this old (TrackBuffer, extrapolated)
    arriving_quiet_s: float = ARRIVING_QUIET_S  # a burst goes on while observations come closer than this; 0 = off
    max_tracks: int = 512
    max_agents: int = 128  # predicted by the model per cycle (nearest the ego first, else the most recently seen)
    lane_search_radius_m: float = 20.0
    # > 0: the whole cycle's time (input to output published): at most (budget - EMA of the cycle's fixed part)
    # / (EMA of the cost per agent) agents by the model
    cycle_budget_ms: float = 0.0
    # > 0: over the cap, half of the model's slots rotate through the agents beyond the
    # nearest, and an agent left out gets its model forecast of at most this age ("prev"); on real scenes a
    # re-based forecast 2 s old misses far less than constant velocity (bench/bench_reuse.py: moving vehicles
    # minFDE +0.51 m against +2.92 m over the fresh one)
    reuse_max_age_s: float = 2.0


@dataclass(frozen=True)
class EgoState:
    """The newest ego odometry (map frame)."""

    stamp_ns: int
    x: float
    y: float


@dataclass(frozen=True)
class Selection:
    """Which eligible agents a cycle gives to the model, and why."""

    priority: str  # PRIORITY_EGO or PRIORITY_RECENT: the rule that orders agents over the cap
    ego_known: bool  # an ego stamped within track_timeout_s of t0
    limit: int  # agents the model could take this cycle: min(max_agents, budget)
    limited_by: str  # LIMIT_MAX_AGENTS or LIMIT_BUDGET: which of the two set ``limit``
    eligible: int  # agents seen at t0 with enough history
    cost_per_agent_ms: float | None  # the estimate ``limit`` used (None: no cycle measured yet)
    fixed_ms: float | None = None  # the cycle's fixed part ``limit`` used (None: no whole cycle measured yet)

    @property
    def capped(self) -> int:
        """Eligible agents left to the cheap constant-velocity forecast."""
        return max(self.eligible - self.limit, 0)


@dataclass
class CycleInput:
    """What a cycle needs, taken from the buffers at t0 (a snapshot: the buffers may change
    while the scene is built and the model runs, e.g. on another thread)."""

    t0_ns: int
    window: AgentWindow
    focal: np.ndarray  # indices into window: predicted by the model (buffer order)
    lane_map: LaneMap
    started_s: float  # perf_counter at the start of the cycle
    cheap: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # the rest: constant velocity
    selection: Selection | None = None
    reused: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # left out, recent forecast
    previous: list[ModelForecast] = field(default_factory=list)  # [len(reused)] their model forecasts


@dataclass
class CycleResult:
    """One cycle's forecast: agents × ranked modes, poses[0] = current position."""

    stamp_ns: int  # prediction time t0
    track_ids: list[str]  # [A]
    xy: np.ndarray  # [A, H, 1 + T_out, 2] float64 map frame
    probs: np.ndarray  # [A, H] descending per agent, rows sum to 1
    kinds: list[str]  # [A] MODEL (the network; listed first), PREVIOUS (a recent model forecast, re-based), CV
    timings_ms: dict[str, float] = field(default_factory=dict)
    selection: Selection | None = None
    short_history_agents: int = 0  # of the MODEL agents: forecast by the short-history model (history_routing.py)

    @property
    def model_agents(self) -> int:
        return sum(k == MODEL for k in self.kinds)

    @property
    def cheap_agents(self) -> int:
        return sum(k == CV for k in self.kinds)

    @property
    def reused_agents(self) -> int:
        return sum(k == PREVIOUS for k in self.kinds)


class PredictorCore:
    def __init__(self, forecaster: Forecaster, cfg: CoreConfig | None = None):
        self.cfg = cfg or CoreConfig()
        self.forecaster = forecaster
        mc = forecaster.model.cfg
        self.scene_cfg = scene_config_for(mc, lane_radius_m=self.cfg.lane_search_radius_m)
        self.builder = SceneBuilder(self.scene_cfg)
        self.step_ns = int(round(self.cfg.step_s * NS_PER_S))  # the 0.1 s grid of observations and forecasts
        self.buffer = TrackBuffer(BufferConfig(step_s=self.cfg.step_s, history_steps=mc.t_in,
                                               timeout_s=self.cfg.track_timeout_s, max_tracks=self.cfg.max_tracks,
                                               seen_within_s=self.cfg.seen_within_s))
        self._lanes: dict[tuple[str, int], Centerline] = {}
        self._lane_map: LaneMap | None = None
        self._lanes_version = 0  # bumped by every lane change
        self.dropped: Counter[str] = Counter()
        self.last_t0_ns: int | None = None
        self.clock_resets = 0
        self.truncated_agents = 0  # eligible agents the model did not predict in their cycle, all cycles
        self.reused_forecasts = 0  # of those, answered with a recent model forecast ("prev"), all cycles
        self._forecasts: dict[str, ModelForecast] = {}  # each track's newest model forecast
        self._ego: EgoState | None = None
        self.cost_per_agent_ms: float | None = None  # EMA of (build + model ms) / agents predicted by the model
        # EMA of the rest of a whole cycle (observe_cycle): the track window of every track, the selection, the
        # re-based and constant-velocity forecasts, serialising and publishing; it grows with the tracks, not
        # with the agents by the model
        self.fixed_ms: float | None = None
        # the fewest agents a budget leaves the model; with a split forecaster at least the rows that run on
        # all its threads (below them a row costs about twice as much, and an average measured there would
        # keep the count below them)
        self.min_budget_agents = max(MIN_BUDGET_AGENTS, int(getattr(forecaster, "parallel_rows", 1)))
        self.settled_cycles = 0  # cycles that predicted the previous step (newest still arriving)
        # The two newest distinct observation stamps, when (wall time) the newest's first
        # and last observations arrived, and which tracks seen at the previous step have
        # not reported at the newest yet: a step whose burst may still be arriving is not
        # predicted yet.
        self._latest_ns: int | None = None
        self._latest_since_s = 0.0
        self._latest_last_s = 0.0
        self._previous_last_s = -math.inf  # when the previous newest stamp's last observation arrived
        # the burst: observations arriving less than ARRIVING_QUIET_S apart, whatever their stamps
        self._burst_since_s = 0.0
        self._burst_last_s = -math.inf
        self._previous_ns: int | None = None
        self._ids_latest: set[str] = set()
        self._pending: set[str] = set()
        self._previous_count = 0  # tracks seen at the previous step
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
        if received_s - self._burst_last_s >= self.cfg.arriving_quiet_s:
            self._burst_since_s = received_s
        self._burst_last_s = received_s
        if self._latest_ns is None or stamp_ns > self._latest_ns:
            self._previous_last_s = self._latest_last_s if self._latest_ns is not None else -math.inf
            self._previous_ns, self._latest_ns, self._latest_since_s = self._latest_ns, stamp_ns, received_s
            self._had_previous = bool(self._ids_latest)
            self._previous_count = len(self._ids_latest)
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

    def on_ego(self, stamp_ns: int, x: float, y: float, frame_id: str) -> bool:
        """The ego's position (optional input: it orders which agents the model predicts
        when there are more than a cycle can take); False if rejected (counted by reason:
        ``wrong_frame``, ``non_finite``, ``out_of_order`` for one older than the ego kept)."""
        if frame_id != self.cfg.frame_id:
            self.drop("wrong_frame")
            return False
        if not (math.isfinite(x) and math.isfinite(y)):
            self.drop("non_finite")
            return False
        if self._ego is not None and stamp_ns < self._ego.stamp_ns:
            self.drop("out_of_order")
            return False
        self._ego = EgoState(int(stamp_ns), float(x), float(y))
        return True

    def ego_at(self, t0_ns: int) -> EgoState | None:
        """The ego if its stamp is within track_timeout_s of t0, else None (absent)."""
        ego = self._ego
        if ego is None or abs(t0_ns - ego.stamp_ns) > self.cfg.track_timeout_s * NS_PER_S:
            return None
        return ego

    def observe_cost(self, model_ms: float, agents: int) -> None:
        """Fold one cycle's time for the scenes and forward of ``agents`` agents into the
        moving average of the cost per agent (what ``cycle_budget_ms`` is divided by).
        Cycles with fewer agents than ``min_budget_agents`` are left out: their cost per
        agent is mostly the cycle's fixed part (5 x at 1 agent), and a budget never goes
        below that count anyway."""
        if agents < self.min_budget_agents or not math.isfinite(model_ms) or model_ms < 0:
            return
        cost = model_ms / agents
        self.cost_per_agent_ms = moving_average(self.cost_per_agent_ms, cost)

    def observe_cycle(self, cycle_ms: float, timings_ms: dict[str, float]) -> None:
        """Fold a whole cycle's time (``cycle_ms``: from its start to its output published)
        into the moving average of its fixed part: what is left after its model agents'
        scene build and forward (``build_ms`` + ``model_ms`` of ``timings_ms``). The budget
        is the whole cycle's, so what the fixed part takes (more with more tracks: at 256
        tracks about twice what it takes at 128) is not left to the model."""
        fixed = cycle_ms - timings_ms.get("build_ms", 0.0) - timings_ms.get("model_ms", 0.0)
        if not math.isfinite(fixed):
            return
        fixed = max(fixed, 0.0)
        if self.cfg.cycle_budget_ms > 0:  # one stalled cycle (a lane map, a first publish) floors the cap, but
            fixed = min(fixed, self.cfg.cycle_budget_ms)  # the average recovers within a few cycles
        self.fixed_ms = moving_average(self.fixed_ms, fixed)

    def agent_limit(self) -> tuple[int, str]:
        """(agents the model can take this cycle, what set it): max_agents, or fewer when
        what the cycle budget leaves beyond the cycle's fixed part (``observe_cycle``; 0
        before one is measured), over the estimated cost per agent, allows fewer (at least
        ``min_budget_agents``)."""
        limit, by = self.cfg.max_agents, LIMIT_MAX_AGENTS
        cost = self.cost_per_agent_ms
        if self.cfg.cycle_budget_ms > 0 and cost is not None and cost > 0:
            room = max(self.cfg.cycle_budget_ms - (self.fixed_ms or 0.0), 0.0)
            budget = max(self.min_budget_agents, math.floor(room / cost))
            if budget < limit:
                limit, by = budget, LIMIT_BUDGET
        return limit, by

    @property
    def newest_step_ns(self) -> int | None:
        """Stamp of the newest observation received (None before any, or after a reset)."""
        return self._latest_ns

    @property
    def newest_complete(self) -> bool:
        """Every track seen at the previous step has reported at the newest step."""
        return self._had_previous and not self._pending

    @property
    def newest_nearly_complete(self) -> bool:
        """All but VANISHED_SHARE of the previous step's tracks have reported at the newest
        (complete ones too): those still missing vanished (churn), the burst is not half through."""
        return self._had_previous and len(self._pending) <= math.floor(VANISHED_SHARE * self._previous_count)

    @property
    def newest_replaced(self) -> bool:
        """Nearly complete, and the newest step already holds as many tracks as the previous
        one: the few previous tracks missing were replaced by new ones (a tracker's churn:
        an id lost, a new one born), so nothing of this burst is still to come unless the
        scene grew."""
        return self.newest_nearly_complete and len(self._ids_latest) >= self._previous_count

    def ready_at_s(self, settle_s: float) -> float:
        """Wall time (monotonic) at which the newest step counts as complete (see
        :meth:`prediction_time`); in the past when it already does.

        Complete (every track of the previous step reported), or nearly complete with as
        many tracks as the previous step (the missing ones replaced by new ids:
        :attr:`newest_replaced`): once nothing more came for BURST_QUIET_S, at the latest
        ``settle_s`` after its first observation. Nearly complete (all but VANISHED_SHARE of
        them: the rest vanished, as with a tracker's churn): once nothing more came for
        ``arriving_quiet_s``, before ``settle_s`` too. Otherwise:
        ``settle_s`` after its first observation, or later while its burst is still coming
        (observations less than ``arriving_quiet_s`` apart; a slow tracker's burst of 128
        messages can take longer than settle_s), but at most one step (or ``settle_s`` if
        longer) after the burst began: cutting a burst short would leave its last agents out
        of the cycle, every cycle. The burst is counted from its first observation whatever
        its stamps (a tracker that stamps each object at its own time makes every message
        a newer stamp: a stream of them is still one burst, and never waits for ever)."""
        if self._latest_ns is None:
            return -math.inf
        settled = self._latest_since_s + settle_s
        if self.newest_complete:
            return min(settled, self._latest_last_s + BURST_QUIET_S)
        quiet = self.cfg.arriving_quiet_s
        if settle_s <= 0 or quiet <= 0:
            return settled
        spread = self.burst_continues  # one burst of many stamps: its own start and last message count
        began = self._burst_since_s if spread else self._latest_since_s
        last = self._burst_last_s if spread else self._latest_last_s
        cap = began + max(self.cfg.step_s, settle_s)
        if self.newest_replaced and not spread:  # the few missing were replaced by new ids: as complete
            return min(settled, last + BURST_QUIET_S)
        if self.newest_nearly_complete and not spread:  # the few missing vanished: due once the burst is quiet
            return min(last + quiet, cap)
        return min(max(settled, last + quiet), cap)

    @property
    def burst_continues(self) -> bool:
        """The newest stamp is less than half a step after the previous one and its first
        observation came less than ``arriving_quiet_s`` after the previous stamp's last: one
        burst carries several stamps (a tracker that stamps each object at its own detection
        time), so the previous stamp is no complete step either. A synchronous tracker's
        stamps are a step apart: never, however close its bursts come."""
        if self._latest_ns is None or self._previous_ns is None:
            return False
        close_stamps = self._latest_ns - self._previous_ns < self.step_ns // 2  # a synchronous tracker's: a step
        return close_stamps and self._latest_since_s - self._previous_last_s < self.cfg.arriving_quiet_s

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
        ``settle_s`` old and its observations have stopped coming (:meth:`ready_at_s`);
        until then t0 is the previous step (complete by then).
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
        t0 = self.prediction_time(now_ns, wall_s, settle_s)
        if self.last_t0_ns is not None and now_ns < self.last_t0_ns - self.step_ns:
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
            self._ego = None
            self._forecasts.clear()
            self.clock_resets += 1
        if self._latest_ns is not None and t0_ns < self._latest_ns:
            self.settled_cycles += 1
        self.last_t0_ns = t0_ns
        self.buffer.expire(t0_ns)
        window = self.buffer.window(t0_ns)
        eligible = window.eligible_focals(self.scene_cfg.min_valid_steps)
        ego = self.ego_at(t0_ns)
        limit, limited_by = self.agent_limit()
        selection = Selection(priority=PRIORITY_EGO if ego is not None else PRIORITY_RECENT,
                              ego_known=ego is not None, limit=limit, limited_by=limited_by,
                              eligible=len(eligible), cost_per_agent_ms=self.cost_per_agent_ms,
                              fixed_ms=self.fixed_ms)
        known: dict[int, ModelForecast] = {}  # eligible rows with a model forecast of an earlier cycle
        ages = None
        if self.cfg.reuse_max_age_s > 0:
            known = {int(i): f for i in eligible if (f := self._forecasts.get(window.track_ids[i])) is not None}
            self._forecasts = {window.track_ids[i]: f for i, f in known.items()}  # forget the tracks gone
            ages = np.array([age_steps(known[i].t0_ns, t0_ns, self.step_ns) if i in known else NEVER_PREDICTED
                             for i in eligible], dtype=np.int64)
        focal, rest = select_agents(window, eligible, limit, ego, ages)
        self.truncated_agents += len(rest)
        max_age = seconds_to_ns(self.cfg.reuse_max_age_s)
        young = {i for i in rest if i in known and t0_ns - known[i].t0_ns <= max_age}
        reused = [i for i in rest if i in young]
        cheap = [i for i in rest if i not in young]
        previous = [known[i] for i in reused]
        self.reused_forecasts += len(reused)
        return CycleInput(t0_ns, window, focal, self.lane_map(), tick, cheap=np.array(cheap, dtype=np.int64),
                          selection=selection, reused=np.array(reused, dtype=np.int64), previous=previous)

    def compute(self, inp: CycleInput) -> CycleResult:
        """Scene and forward of a prepared cycle (touches no buffer: no lock needed)."""
        start = time.perf_counter()
        batch = self.builder.build(inp.window, inp.focal, inp.lane_map)
        built = time.perf_counter()
        fc = self.forecaster.predict(batch)
        predicted = time.perf_counter()
        short = int(getattr(self.forecaster, "last_short", 0))  # a RoutedForecaster's split of this batch
        traj = fc.traj  # [A, H, T_out, 2] float64 map frame
        current = np.broadcast_to(fc.origin[:, None, None, :], traj.shape[:2] + (1, 2))
        xy = np.concatenate([current, traj], axis=2)
        probs = fc.probs.astype(np.float64)
        track_ids = list(fc.focal_ids)
        kinds = [MODEL] * len(track_ids)
        timings = {"scene_ms": (built - inp.started_s) * 1e3, "model_ms": (predicted - built) * 1e3,
                   "build_ms": (built - start) * 1e3}  # scene_ms = the track window of all tracks (prepare) + build_ms
        # the cost of the model's agents: their scenes and forward; the track window, the selection and the wait
        # between prepare and compute do not shrink with fewer agents by the model, so they are not charged to them
        self.observe_cost(timings["build_ms"] + timings["model_ms"], len(track_ids))
        if self.cfg.reuse_max_age_s > 0:
            for a, tid in enumerate(track_ids):
                self._forecasts[tid] = ModelForecast(inp.t0_ns, xy[a].copy(), probs[a].copy())  # not views of xy
        if len(inp.reused):
            now = inp.window.xy[inp.reused, -1]  # [R, 2] where they are at t0
            prev_xy = rebase_many(inp.previous, inp.t0_ns, self.step_ns, now)  # [R, H, 1 + T_out, 2]
            xy = np.concatenate([xy, prev_xy], axis=0)
            probs = np.concatenate([probs, np.stack([f.probs for f in inp.previous])], axis=0)
            track_ids += [inp.window.track_ids[i] for i in inp.reused]
            kinds += [PREVIOUS] * len(inp.reused)
        if len(inp.cheap):
            cheap_xy, cheap_probs = self.cheap_forecast(inp.window, inp.cheap)
            xy = np.concatenate([xy, cheap_xy], axis=0)
            probs = np.concatenate([probs, cheap_probs], axis=0)
            track_ids += [inp.window.track_ids[i] for i in inp.cheap]
            kinds += [CV] * len(inp.cheap)
            timings["cv_ms"] = (time.perf_counter() - predicted) * 1e3
        return CycleResult(stamp_ns=inp.t0_ns, track_ids=track_ids, xy=xy, probs=probs, kinds=kinds,
                           timings_ms=timings, selection=inp.selection, short_history_agents=short)

    def cheap_forecast(self, window: AgentWindow, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Constant-velocity forecasts of ``window`` rows: ([N, H, 1 + T_out, 2] map frame,
        every mode the same path; [N, H] probabilities 1 on rank 0, 0 on the others)."""
        modes = self.forecaster.model.cfg.num_modes
        pos, future = extrapolate_tracks(window.xy[rows], window.valid[rows], self.scene_cfg.t_out)
        path = np.concatenate([pos[:, None], future], axis=1)  # [N, 1 + T_out, 2]
        xy = np.repeat(path[:, None], modes, axis=1)
        probs = np.zeros((len(rows), modes))
        probs[:, 0] = 1.0
        return xy, probs


def moving_average(prev: float | None, value: float) -> float:
    """The cycle averages' update: ``value`` first, then weight COST_EMA_ALPHA for the newest."""
    return value if prev is None else (1 - COST_EMA_ALPHA) * prev + COST_EMA_ALPHA * value


def select_agents(window: AgentWindow, eligible: np.ndarray, limit: int, ego: EgoState | None,
                  ages: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(for the model, the rest): every eligible agent goes to the model when they fit in
    ``limit``; else, in priority order -- nearest the ego at t0 (ties: the more recently
    seen), or without an ego the most recently seen -- the first ``limit``. With ``ages``
    [len(eligible)] (steps since each agent's last model forecast; NEVER_PREDICTED) only
    the first ceil(NEAREST_SHARE * limit) go by priority, the other slots to the oldest
    forecasts (ties by priority): every agent comes round. Both keep buffer order (most
    recently seen last)."""
    eligible = np.asarray(eligible, dtype=np.int64)
    if len(eligible) <= limit:
        return eligible, np.zeros(0, dtype=np.int64)
    if ego is None:
        order = np.arange(len(eligible))[::-1]  # the most recently seen first
    else:
        d2 = ((window.xy[eligible, -1] - np.array([ego.x, ego.y])) ** 2).sum(axis=1)
        recency = -np.arange(len(eligible))  # ties: the more recently seen first
        order = np.lexsort((recency, d2))
    if ages is None:
        chosen = order[:limit]
    else:
        near = min(limit, math.ceil(NEAREST_SHARE * limit))
        others = order[near:]  # in priority order
        by_age = others[np.argsort(-np.asarray(ages)[others], kind="stable")]
        chosen = np.concatenate([order[:near], by_age[:limit - near]])
    keep = np.zeros(len(eligible), dtype=bool)
    keep[chosen] = True
    return eligible[keep], eligible[~keep]


def warm_up(forecaster: Forecaster, cfg: CoreConfig, agents: int) -> float:
    """One full cycle (scene with lane candidates + forward) on a generated scene of
    ``agents`` cars on parallel straight lanes, in a scratch core: the first forward of a
    process is several times slower than the next, so a node warms up before live data.
    Every second car has only its last 2 steps, so a short-history model
    (history_routing.py) warms up too. Returns the cycle's wall time in ms."""
    scratch = PredictorCore(forecaster, replace(cfg, max_agents=agents, max_tracks=max(agents, 2)))
    t0 = 10 * NS_PER_S
    step_ns = int(round(cfg.step_s * NS_PER_S))
    steps = forecaster.model.cfg.t_in
    for a in range(agents):
        y = WARM_UP_LANE_GAP_M * a
        scratch.set_lane("warm_up", a, np.array([[-100.0, y], [200.0, y]]), cfg.frame_id)
        for k in range(steps - WARM_UP_SHORT_STEPS if a % 2 else 0, steps):
            x = WARM_UP_SPEED_MPS * cfg.step_s * (k - steps + 1)
            scratch.on_track(f"warm_up_{a}", t0 - (steps - 1 - k) * step_ns, x, y, cfg.frame_id)
    start = time.perf_counter()
    scratch.step(t0)
    return (time.perf_counter() - start) * 1e3


def seconds_to_ns(seconds: float) -> int:
    return int(round(seconds * NS_PER_S)) if math.isfinite(seconds) else 0
