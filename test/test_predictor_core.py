"""PredictorCore: the node's logic without ROS (batched forward, clock jumps, frames, lanes)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eqdrive_ros.core.predictor_core import CoreConfig, PredictorCore
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


@pytest.fixture()
def core() -> PredictorCore:
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    return PredictorCore(Forecaster(model), CoreConfig(max_agents=3))


def _feed(core: PredictorCore, agents: int, steps: int = 20, start: int = T0) -> int:
    for k in range(steps):
        for a in range(agents):
            core.on_track(f"a{a}", start + k * NS // 10, 100.0 * a + 2.0 * k, 0.0, "map")
    return start + (steps - 1) * NS // 10


def test_one_batched_forward_per_cycle(core: PredictorCore, monkeypatch: pytest.MonkeyPatch) -> None:
    t0 = _feed(core, 3)
    calls = []
    original = core.forecaster.model.forward
    monkeypatch.setattr(core.forecaster.model, "forward", lambda *a, **k: calls.append(a[0].shape) or original(*a, **k))
    result = core.step(t0)
    assert len(calls) == 1 and calls[0][0] == 3  # all agents in one forward pass
    assert result.track_ids == ["a0", "a1", "a2"]
    assert result.xy.shape == (3, 6, 31, 2)
    np.testing.assert_allclose(result.xy[:, :, 0], np.broadcast_to(result.xy[:, :1, 0], (3, 6, 2)))
    np.testing.assert_allclose(result.xy[1, 0, 0], [138.0, 0.0])
    np.testing.assert_allclose(result.probs.sum(1), 1.0, rtol=1e-5)


def test_max_agents_keeps_the_most_recent(core: PredictorCore) -> None:
    """No ego: the model predicts the most recently seen; the others still come out, with
    the constant-velocity forecast, after the model's agents."""
    t0 = _feed(core, 5)
    result = core.step(t0)
    assert result.track_ids == ["a2", "a3", "a4", "a0", "a1"]
    assert result.kinds == ["model", "model", "model", "cv", "cv"]
    assert (result.model_agents, result.cheap_agents) == (3, 2)
    assert result.selection.priority == "most recent" and not result.selection.ego_known
    assert core.truncated_agents == 2


def test_no_agents_gives_an_empty_result(core: PredictorCore) -> None:
    result = core.step(T0)
    assert result.track_ids == [] and result.xy.shape[0] == 0


def test_clock_jump_back_clears_buffers(core: PredictorCore) -> None:
    t0 = _feed(core, 2)
    assert len(core.step(t0).track_ids) == 2
    earlier = T0 - 60 * NS  # a bag loops: time restarts
    assert core.on_track("x", earlier, 0.0, 0.0, "map") is False  # stale against old data ...
    result = core.step(earlier)
    assert core.clock_resets == 1 and len(core.buffer) == 0 and result.track_ids == []
    t1 = _feed(core, 1, start=earlier)  # ... and accepted after the reset
    assert core.step(t1).track_ids == ["a0"]


def test_only_tracks_seen_now_with_two_steps(core: PredictorCore) -> None:
    t0 = _feed(core, 1)
    core.on_track("new", t0, 5.0, 5.0, "map")  # one step only
    core.on_track("old", t0 - 10 * NS // 10, 7.0, 7.0, "map")  # not seen at t0
    assert core.step(t0).track_ids == ["a0"]


def test_frames_and_lanes(core: PredictorCore) -> None:
    assert core.on_track("a", T0, 0.0, 0.0, "odom") is False
    assert core.dropped["wrong_frame"] == 1
    assert core.set_lane("l", 1, np.array([[0.0, 0.0], [10.0, 0.0]]), "map")
    assert not core.set_lane("l", 2, np.array([[0.0, 0.0]]), "map")
    assert core.dropped["bad_centerline"] == 1
    assert core.num_lanes == 1 and len(core.lane_map()) == 1
    core.delete_lane("l", 1)
    assert core.num_lanes == 0 and len(core.lane_map()) == 0


def test_prediction_time_is_newest_observation(core: PredictorCore) -> None:
    assert core.prediction_time(T0) is None
    t0 = _feed(core, 1)
    assert core.prediction_time(t0 + NS) == t0
    assert core.prediction_time(t0 - NS) is None  # data from the future of the clock
    assert core.prediction_time(t0 + 3 * NS) is None  # silent for longer than the timeout
    assert len(core.buffer) == 0


def test_a_step_still_arriving_is_not_predicted_yet(core: PredictorCore) -> None:
    """input_settle: while the newest step's burst may still be arriving (first message
    less than settle_s ago), the cycle predicts the previous, complete step."""
    base, step = T0, NS // 10
    for k in range(3):  # two agents, three complete steps, each burst at wall k
        for name, y in (("a", 0.0), ("b", 5.0)):
            assert core.on_track(name, base + k * step, 10.0 * k, y, "map", received_s=float(k))
    core.on_track("a", base + 3 * step, 30.0, 0.0, "map", received_s=3.0)  # step 3: only "a" so far
    now = base + 3 * step
    early = core.tick(now, wall_s=3.005, settle_s=0.02)
    assert early.stamp_ns == base + 2 * step and sorted(early.track_ids) == ["a", "b"]
    late = core.tick(now, wall_s=3.05, settle_s=0.02)
    assert late.stamp_ns == now and late.track_ids == ["a"]  # "b" was not seen at step 3
    assert core.tick(now).stamp_ns == now  # no wall time (offline): always the newest step
    assert core.settled_cycles == 1


def test_a_step_is_complete_once_every_track_of_the_previous_step_reported(core: PredictorCore) -> None:
    """With wall time, the newest step is predicted as soon as its burst is complete (and
    quiet for BURST_QUIET_S), not only after settle_s; a track that vanished makes the
    step wait for settle_s."""
    from eqdrive_ros.core.predictor_core import BURST_QUIET_S

    base, step = T0, NS // 10
    for k in range(3):
        for name, y in (("a", 0.0), ("b", 5.0)):
            core.on_track(name, base + k * step, 10.0 * k, y, "map", received_s=float(k))
    assert core.newest_complete
    core.on_track("a", base + 3 * step, 30.0, 0.0, "map", received_s=3.0)
    assert not core.newest_complete and core.ready_at_s(0.02) == 3.02  # "b" has not reported
    core.on_track("b", base + 3 * step, 30.0, 5.0, "map", received_s=3.001)
    assert core.newest_complete and core.ready_at_s(0.02) == 3.001 + BURST_QUIET_S
    now = base + 3 * step
    assert core.prediction_time(now, wall_s=3.001, settle_s=0.02) == base + 2 * step  # not quiet yet
    assert core.prediction_time(now, wall_s=3.001 + 2 * BURST_QUIET_S, settle_s=0.02) == now  # before settle_s
    core.on_track("a", base + 4 * step, 40.0, 0.0, "map", received_s=4.0)  # "b" vanished at step 4
    assert core.prediction_time(base + 4 * step, wall_s=4.01, settle_s=0.02) == now
    assert core.prediction_time(base + 4 * step, wall_s=4.03, settle_s=0.02) == base + 4 * step



def test_an_incomplete_burst_still_coming_after_settle_s_is_not_cut(core: PredictorCore) -> None:
    """A step whose burst takes longer than settle_s (a slow tracker) and is incomplete (a
    track vanished) waits while its observations keep coming less than ARRIVING_QUIET_S
    apart, then ARRIVING_QUIET_S more -- at most one step after its first observation: a
    cut at settle_s left the burst's last agents out of the cycle."""
    from eqdrive_ros.core.predictor_core import ARRIVING_QUIET_S

    base, step, settle = T0, NS // 10, 0.02
    names = [f"t{i}" for i in range(8)]
    for k in range(3):  # three complete steps of 8 agents
        for i, name in enumerate(names):
            core.on_track(name, base + k * step, 10.0 * k, 4.0 * i, "map", received_s=float(k))
    now = base + 3 * step
    gap = 0.6 * ARRIVING_QUIET_S
    arrivals = [3.0 + gap * i for i in range(7)]  # "t7" vanished; the burst spans 6 gaps > settle
    assert arrivals[-1] - arrivals[0] > settle
    for name, at in zip(names, arrivals):
        core.on_track(name, now, 30.0, 4.0 * names.index(name), "map", received_s=at)
        assert core.ready_at_s(settle) == pytest.approx(max(3.0 + settle, at + ARRIVING_QUIET_S))
    assert core.prediction_time(now, wall_s=3.0 + settle + 1e-3, settle_s=settle) == base + 2 * step
    assert core.prediction_time(now, wall_s=arrivals[-1] + 0.5 * ARRIVING_QUIET_S, settle_s=settle) == base + 2 * step
    ready = arrivals[-1] + ARRIVING_QUIET_S + 1e-6
    assert core.prediction_time(now, wall_s=ready, settle_s=settle) == now
    result = core.tick(now, wall_s=ready, settle_s=settle)
    assert sorted(result.track_ids) == names[:7]  # every agent of the burst, none cut off
    # a burst that never stops (a message every few ms): at most one step after its first
    later = base + 4 * step
    for i in range(40):  # "t0" does not report at step 4: incomplete; new tracks keep coming
        assert core.on_track(f"new{i}", later, 40.0, 4.0 * i, "map", received_s=4.0 + 0.004 * i)
    assert not core.newest_complete and core.ready_at_s(settle) == pytest.approx(4.0 + 0.1)
    # a stream in which every message is a newer stamp (objects stamped at their own times):
    # one burst, never waiting for ever -- at most one step after its first message
    core.on_track("t1", base + 4 * step + 1, 41.0, 4.0, "map", received_s=4.5)
    for i in range(2, 60):
        core.on_track(f"t{i % 7}" if i < 7 else f"s{i}", base + 4 * step + i, 41.0, 4.0 * i, "map",
                      received_s=4.5 + 0.004 * i)
    assert core.burst_continues and core.ready_at_s(settle) == pytest.approx(4.5 + 0.1)
    # a fast incomplete burst (done before settle_s) still waits only settle_s
    for i, name in enumerate(names[:6]):
        core.on_track(name, base + 5 * step, 50.0, 4.0 * i, "map", received_s=5.0 + 1e-4 * i)
    assert core.ready_at_s(settle) == pytest.approx(5.0 + settle)

def test_prepare_reads_a_snapshot_that_later_input_does_not_change(core: PredictorCore) -> None:
    t0 = _feed(core, 2)
    prepared = core.prepare(t0)
    before = prepared.window.xy.copy()
    for k in range(5):  # input arriving while the cycle computes on another thread
        core.on_track("a0", t0 + (k + 1) * NS // 10, 500.0, 500.0, "map")
        core.on_track("late", t0 + (k + 1) * NS // 10, 0.0, 0.0, "map")
    np.testing.assert_array_equal(prepared.window.xy, before)
    assert core.compute(prepared).track_ids == ["a0", "a1"]


def test_warm_up_runs_a_full_cycle_without_touching_the_core(core: PredictorCore) -> None:
    from eqdrive_ros.core.predictor_core import warm_up

    ms = warm_up(core.forecaster, core.cfg, 8)
    assert ms > 0 and len(core.buffer) == 0 and core.num_lanes == 0


def test_lane_map_built_outside_the_lock_is_used_only_if_no_lane_changed(core: PredictorCore) -> None:
    from eqdrive_ros.core.lane_map import LaneMap

    core.set_lane("lanes", 1, np.array([[0.0, 0.0], [50.0, 0.0]]), "map")
    version, lanes = core.lanes_to_index()
    assert len(lanes) == 1
    built = LaneMap(lanes)
    core.set_lane("lanes", 2, np.array([[0.0, 4.0], [50.0, 4.0]]), "map")  # changed meanwhile
    assert not core.install_lane_map(version, built)
    version, lanes = core.lanes_to_index()
    assert core.install_lane_map(version, LaneMap(lanes))
    assert core.lanes_to_index() is None and len(core.lane_map().lanes) == 2


# --- agents that matter first: ego priority, cycle budget, constant-velocity rest ------------

def _positions(core: PredictorCore, t0: int) -> dict[str, np.ndarray]:
    """Each track's position at t0 (from _feed: agent a at x = 100·a + 2·k)."""
    window = core.buffer.window(t0)
    return {tid: window.xy[i, -1] for i, tid in enumerate(window.track_ids)}


def test_ego_nearest_are_predicted_by_the_model(core: PredictorCore) -> None:
    t0 = _feed(core, 5)  # a0 .. a4 at x = 38, 138, ..., 438 at t0; a4 the most recently seen
    assert core.on_ego(t0 - NS // 10, 420.0, 3.0, "map")  # near a4, a3, a2 ...
    assert core.on_ego(t0, 0.0, 0.0, "map")  # ... replaced by the newer ego: near a0, a1, a2
    result = core.step(t0)
    model = {tid for tid, k in zip(result.track_ids, result.kinds) if k == "model"}
    cheap = {tid for tid, k in zip(result.track_ids, result.kinds) if k == "cv"}
    assert model == {"a0", "a1", "a2"} and cheap == {"a3", "a4"}  # not the most recent a2..a4
    assert result.track_ids == ["a0", "a1", "a2", "a3", "a4"]  # model first, each part in buffer order
    assert result.selection.priority == "ego distance" and result.selection.ego_known
    assert result.selection.capped == 2 and core.truncated_agents == 2


def test_ego_distance_is_measured_at_t0(core: PredictorCore) -> None:
    """Agents passing the ego: what counts is where they are at t0, not where they were."""
    for k in range(20):
        t = T0 + k * NS // 10
        core.on_track("leaving", t, 10.0 * k, 0.0, "map")  # started at the ego, 190 m away at t0
        core.on_track("coming", t, 300.0 - 10.0 * k, 5.0, "map")  # started far, 110 m at t0
        core.on_track("parked", t, 150.0, -5.0, "map")
        core.on_track("far", t, 900.0, 0.0, "map")
    t0 = T0 + 19 * NS // 10
    core.on_ego(t0, 0.0, 0.0, "map")
    result = core.step(t0)
    assert [tid for tid, k in zip(result.track_ids, result.kinds) if k == "model"] == ["leaving", "coming", "parked"]
    assert result.track_ids[3:] == ["far"] and result.kinds[3:] == ["cv"]


def test_stale_ego_is_ignored(core: PredictorCore) -> None:
    t0 = _feed(core, 5)
    assert core.on_ego(t0 - 3 * NS, 0.0, 0.0, "map")  # older than track_timeout_s (2 s) at t0
    result = core.step(t0)
    assert result.track_ids[:3] == ["a2", "a3", "a4"]  # the most recent rule, as without an ego
    assert result.selection.priority == "most recent" and not result.selection.ego_known
    assert core.ego_at(t0) is None and core.ego_at(t0 - 3 * NS).x == 0.0


def test_bad_ego_is_dropped_and_counted(core: PredictorCore) -> None:
    t0 = _feed(core, 5)
    assert core.on_ego(t0, 0.0, 0.0, "map")
    assert not core.on_ego(t0, 440.0, 0.0, "odom")  # would make a2..a4 the nearest
    assert not core.on_ego(t0, math.nan, 0.0, "map")
    assert not core.on_ego(t0, 440.0, math.inf, "map")
    assert not core.on_ego(t0 - NS, 440.0, 0.0, "map")  # older than the ego kept
    assert core.dropped == {"wrong_frame": 1, "non_finite": 2, "out_of_order": 1}
    result = core.step(t0)
    assert result.track_ids[:3] == ["a0", "a1", "a2"]  # still the good ego at the origin


def test_clock_jump_back_forgets_the_ego(core: PredictorCore) -> None:
    t0 = _feed(core, 2)
    core.on_ego(t0, 0.0, 0.0, "map")
    core.step(t0)
    earlier = T0 - 60 * NS
    core.step(earlier)
    assert core.clock_resets == 1 and core.ego_at(earlier) is None
    assert core.on_ego(earlier, 1.0, 1.0, "map")  # accepted after the reset


def test_the_rest_get_constant_velocity_marked_cv(core: PredictorCore) -> None:
    t0 = _feed(core, 5)
    core.on_ego(t0, 0.0, 0.0, "map")
    result = core.step(t0)
    at = {tid: i for i, tid in enumerate(result.track_ids)}
    pos = _positions(core, t0)
    for tid in ("a3", "a4"):
        i = at[tid]
        assert result.kinds[i] == "cv"
        # 2 m per 0.1 s step along x: poses[k] = position at t0 + 2·k, in every mode
        expected = pos[tid] + np.stack([2.0 * np.arange(31), np.zeros(31)], axis=1)
        for h in range(6):
            np.testing.assert_allclose(result.xy[i, h], expected, atol=1e-9)
        np.testing.assert_array_equal(result.probs[i], [1.0, 0, 0, 0, 0, 0])
    assert result.xy.shape == (5, 6, 31, 2) and result.probs.shape == (5, 6)
    assert "cv_ms" in result.timings_ms


def test_a_stopped_or_jittery_history_gives_a_finite_cv_forecast(core: PredictorCore) -> None:
    """Constant velocity of a track with gaps: the last valid steps, NaN never leaks."""
    core.on_ego(T0, 0.0, 0.0, "map")
    for k in range(20):
        t = T0 + k * NS // 10
        for a in range(3):
            core.on_track(f"near{a}", t, float(a), 0.0, "map")
        if k in (0, 17, 19):  # seen three times: a gap of 1.7 s, then 0.2 s
            core.on_track("gappy", t, 500.0 + k, 0.0, "map")
    result = core.step(T0 + 19 * NS // 10)
    i = result.track_ids.index("gappy")
    assert result.kinds[i] == "cv" and np.isfinite(result.xy[i]).all()
    np.testing.assert_allclose(result.xy[i, 0, 1], [520.0, 0.0])  # 1 m per step (17 -> 19: 2 m in 2 steps)


def test_cycle_budget_caps_the_count_with_the_moving_average() -> None:
    from eqdrive_ros.core.predictor_core import COST_EMA_ALPHA, MIN_BUDGET_AGENTS

    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    core = PredictorCore(Forecaster(model), CoreConfig(max_agents=64, cycle_budget_ms=100.0))
    assert core.agent_limit() == (64, "max_agents")  # no cost measured yet: max_agents only
    core.observe_cost(200.0, 40)  # 5 ms an agent -> 100 / 5 = 20 agents
    assert core.cost_per_agent_ms == 5.0 and core.agent_limit() == (20, "cycle_budget_ms")
    core.observe_cost(80.0, 40)  # 2 ms an agent: the average moves by COST_EMA_ALPHA
    expected = (1 - COST_EMA_ALPHA) * 5.0 + COST_EMA_ALPHA * 2.0
    assert core.cost_per_agent_ms == pytest.approx(expected)
    assert core.agent_limit() == (math.floor(100.0 / expected), "cycle_budget_ms")
    core.observe_cost(0.0, 0)  # a cycle without agents says nothing about the cost
    assert core.cost_per_agent_ms == pytest.approx(expected)

    agents = 30
    t0 = _feed(core, agents)
    core.on_ego(t0, 0.0, 0.0, "map")
    limit = core.agent_limit()[0]
    assert MIN_BUDGET_AGENTS < limit < agents
    result = core.step(t0)
    assert result.model_agents == limit and result.cheap_agents == agents - limit
    assert result.track_ids[:limit] == [f"a{a}" for a in range(limit)]  # the nearest the ego
    assert result.selection.limited_by == "cycle_budget_ms" and result.selection.capped == agents - limit
    # the cycle's own timings went into the average: (their scenes + model) ms / agents by the model; the
    # track window of every track (in scene_ms) is not theirs
    t = result.timings_ms
    assert 0 < t["build_ms"] <= t["scene_ms"]
    measured = (t["build_ms"] + t["model_ms"]) / limit
    assert core.cost_per_agent_ms == pytest.approx((1 - COST_EMA_ALPHA) * expected + COST_EMA_ALPHA * measured)

    # far over budget: still MIN_BUDGET_AGENTS by the model (below that a cycle's cost is mostly its
    # fixed part, which fewer agents would not save)
    core.observe_cost(1e6, 40)
    assert core.agent_limit() == (MIN_BUDGET_AGENTS, "cycle_budget_ms")
    few = PredictorCore(core.forecaster, CoreConfig(max_agents=2, cycle_budget_ms=10.0))
    few.observe_cost(1e6, MIN_BUDGET_AGENTS)  # the floor never lifts the count above max_agents
    assert few.agent_limit() == (2, "max_agents")
    cheap = PredictorCore(core.forecaster, CoreConfig(max_agents=2, cycle_budget_ms=1000.0))
    cheap.observe_cost(16.0, MIN_BUDGET_AGENTS)  # the budget would allow 1000: max_agents caps
    assert cheap.agent_limit() == (2, "max_agents")


def test_the_cost_average_ignores_cycles_below_the_floor_and_a_split_raises_it() -> None:
    """A cycle of a few agents costs mostly its fixed part: it says nothing about what 128
    would cost, and the budget never goes below the floor anyway. With model_split 2 the
    floor is the batch that runs on both threads (below it a row costs about twice as much:
    an average measured there would keep the count there)."""
    from eqdrive_ros.core.predictor_core import MIN_BUDGET_AGENTS
    from eqdrive_ros.inference import MIN_SPLIT_ROWS

    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    core = PredictorCore(Forecaster(model), CoreConfig(max_agents=128, cycle_budget_ms=60.0))
    assert core.min_budget_agents == MIN_BUDGET_AGENTS
    core.observe_cost(100.0, 2)  # 50 ms an agent at 2 agents: left out
    assert core.cost_per_agent_ms is None and core.agent_limit() == (128, "max_agents")
    core.observe_cost(32.0, 64)
    core.observe_cost(1000.0, MIN_BUDGET_AGENTS - 1)
    assert core.cost_per_agent_ms == 0.5 and core.agent_limit() == (120, "cycle_budget_ms")

    split = PredictorCore(Forecaster(model, split=2), CoreConfig(max_agents=128, cycle_budget_ms=60.0))
    assert split.min_budget_agents == 2 * MIN_SPLIT_ROWS > MIN_BUDGET_AGENTS
    split.observe_cost(1e6, 40)
    assert split.agent_limit() == (2 * MIN_SPLIT_ROWS, "cycle_budget_ms")


def test_the_budget_is_the_whole_cycle_s_its_fixed_part_is_not_left_to_the_model() -> None:
    """cycle_budget_ms is the whole cycle (input to output published): what the cycle spends
    beyond its model agents' scenes and forward (the track window of every track, re-based
    forecasts, serialising: more with more tracks) is taken off the budget before it is
    divided by the cost per agent. Before the node measured a whole cycle, nothing is."""
    from eqdrive_ros.core.predictor_core import COST_EMA_ALPHA, MIN_BUDGET_AGENTS

    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    core = PredictorCore(Forecaster(model), CoreConfig(max_agents=256, cycle_budget_ms=60.0))
    core.observe_cost(20.0, 40)  # 0.5 ms an agent
    assert core.fixed_ms is None and core.agent_limit() == (120, "cycle_budget_ms")
    core.observe_cycle(45.0, {"build_ms": 5.0, "model_ms": 20.0})  # 20 ms beyond the model's agents
    assert core.fixed_ms == 20.0 and core.agent_limit() == (80, "cycle_budget_ms")  # (60 - 20) / 0.5
    core.observe_cycle(35.0, {"build_ms": 5.0, "model_ms": 20.0})  # 10 ms: the average moves by alpha
    fixed = (1 - COST_EMA_ALPHA) * 20.0 + COST_EMA_ALPHA * 10.0
    assert core.fixed_ms == pytest.approx(fixed)
    assert core.agent_limit() == (math.floor((60.0 - fixed) / 0.5), "cycle_budget_ms")
    core.observe_cycle(float("nan"), {"build_ms": 5.0})  # says nothing
    assert core.fixed_ms == pytest.approx(fixed)
    core.observe_cycle(10.0, {"build_ms": 5.0, "model_ms": 20.0})  # clock noise: never a negative fixed part
    assert core.fixed_ms == pytest.approx((1 - COST_EMA_ALPHA) * fixed)
    core.observe_cycle(1e6, {})  # one stalled cycle counts as the whole budget, not 1000 s
    assert core.fixed_ms == pytest.approx((1 - COST_EMA_ALPHA) ** 2 * fixed + COST_EMA_ALPHA * 60.0)
    for _ in range(40):  # a fixed part over the whole budget: the floor, not zero agents
        core.observe_cycle(1000.0, {})
    assert core.fixed_ms == pytest.approx(60.0, abs=0.01)  # never above the budget
    assert core.agent_limit() == (MIN_BUDGET_AGENTS, "cycle_budget_ms")

    agents = 30  # the selection a cycle reports carries the estimate it used
    t0 = _feed(core, agents)
    result = core.step(t0)
    assert result.selection.fixed_ms == pytest.approx(core.fixed_ms)
    assert result.model_agents == MIN_BUDGET_AGENTS


def test_budget_off_never_caps_below_max_agents(core: PredictorCore) -> None:
    core.observe_cost(1e6, 1)
    assert core.cfg.cycle_budget_ms == 0 and core.agent_limit() == (3, "max_agents")


def test_cv_forecasts_survive_the_cdr_round_trip(core: PredictorCore) -> None:
    """CycleResult -> the node's CDR encoder -> the planner's client: kinds, points, probs."""
    from eqdrive_ros.client import decode_predictions
    from eqdrive_ros.ros.decoders import decode_marker_array
    from eqdrive_ros.ros.encoders import encode_result

    t0 = _feed(core, 5)
    core.on_ego(t0, 0.0, 0.0, "map")
    result = core.step(t0)
    paths, raw = encode_result(result, t0, NS // 10, "map")
    assert len(paths) == 5 * 6
    pred = decode_predictions(raw)
    assert pred.track_ids == result.track_ids and pred.kinds == result.kinds
    np.testing.assert_array_equal(pred.xy, result.xy)
    np.testing.assert_allclose(pred.probs, result.probs, atol=1e-6)
    texts = {(m.ns, m.id): m.text for m in decode_marker_array(raw)[1:]}
    assert texts[("a3", 0)] == "1.000000 cv" and texts[("a3", 5)] == "0.000000 cv"
    assert texts[("a0", 0)] == f"{result.probs[0, 0]:.6f}"  # model forecasts: the probability alone


# --- over the cap: rotation and recent model forecasts ("prev") -----------------------------

def test_rebase_drops_the_elapsed_steps_extends_and_starts_at_the_agent() -> None:
    from eqdrive_ros.core.forecast_reuse import ModelForecast, rebase, rebase_many

    step = NS // 10
    k = np.arange(31, dtype=np.float64)
    xy = np.stack([np.stack([2.0 * k, 0.5 * h * k], axis=1) for h in range(6)])  # [6, 31, 2]: 2 m/step, fan
    f = ModelForecast(T0, xy, np.full(6, 1 / 6))
    np.testing.assert_allclose(rebase(f, T0, step, xy[0, 0]), xy)  # the same cycle: unchanged
    out = rebase(f, T0 + 2 * step, step, np.array([4.5, 0.25]))
    assert out.shape == xy.shape
    np.testing.assert_allclose(out[:, 0], np.broadcast_to([4.5, 0.25], (6, 2)))  # starts at the agent
    # every mode keeps its own motion: poses 2 .. 30 of the old forecast, then 2 more at its last velocity
    steps = out - out[:, :1]
    np.testing.assert_allclose(steps[:, :29], xy[:, 2:] - xy[:, 2:3], atol=1e-12)
    np.testing.assert_allclose(steps[:, 30] - steps[:, 29], xy[:, 30] - xy[:, 29], atol=1e-12)
    np.testing.assert_allclose(steps[:, 29] - steps[:, 28], xy[:, 30] - xy[:, 29], atol=1e-12)
    with pytest.raises(ValueError, match="earlier"):
        rebase(f, T0 - step, step, xy[0, 0])
    # many at once (what a cycle runs): the same as one by one, ages differing
    g = ModelForecast(T0 + step, xy[::-1].copy(), np.full(6, 1 / 6))
    pos = np.array([[1.0, 2.0], [3.0, -1.0]])
    both = rebase_many([f, g], T0 + 3 * step, step, pos)
    np.testing.assert_allclose(both[0], rebase(f, T0 + 3 * step, step, pos[0]))
    np.testing.assert_allclose(both[1], rebase(g, T0 + 3 * step, step, pos[1]))


def _rotation_core(reuse_s: float) -> PredictorCore:
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    return PredictorCore(Forecaster(model), CoreConfig(max_agents=3, reuse_max_age_s=reuse_s))


def _kinds(result) -> dict[str, str]:
    return dict(zip(result.track_ids, result.kinds))


def test_over_the_cap_half_the_slots_rotate_and_the_rest_reuse_recent_forecasts() -> None:
    """5 agents, 3 slots, ego at the origin (a0 nearest): 2 slots (ceil 3/2) always go to
    the nearest a0, a1; the third rotates through a2, a3, a4 (never predicted first, then the
    oldest forecast); a left-out agent with a model forecast gets it back, re-based ("prev")."""
    core = _rotation_core(0.5)
    t0 = _feed(core, 5, steps=24)
    step = NS // 10
    seen = []
    for c, t in enumerate(range(t0 - 3 * step, t0 + 1, step)):
        core.on_ego(t, 0.0, 0.0, "map")
        result = core.step(t)
        kinds = _kinds(result)
        assert kinds["a0"] == kinds["a1"] == "model"
        rotating = [tid for tid in ("a2", "a3", "a4") if kinds[tid] == "model"]
        assert len(rotating) == 1
        seen.append(rotating[0])
        pos = _positions(core, t)
        for i, tid in enumerate(result.track_ids):
            assert np.isfinite(result.xy[i]).all()
            np.testing.assert_allclose(result.xy[i, :, 0], np.broadcast_to(pos[tid], (6, 2)), atol=1e-9)
        if c == 0:
            assert [kinds[a] for a in ("a3", "a4")] == ["cv", "cv"]  # nothing to reuse yet
        if c == 1:
            assert (kinds["a2"], kinds["a4"]) == ("prev", "cv")
        if c >= 2:
            assert sorted(kinds.values()) == ["model"] * 3 + ["prev"] * 2
    assert seen == ["a2", "a3", "a4", "a2"]  # round robin: the oldest forecast goes next
    assert result.kinds == ["model"] * 3 + ["prev"] * 2  # model first, then prev, then cv
    assert result.reused_agents == 2 and core.reused_forecasts == 1 + 2 + 2
    assert result.track_ids[:3] == ["a0", "a1", "a2"]


def test_a_reused_forecast_is_the_agents_own_previous_one_moved_on() -> None:
    core = _rotation_core(0.5)
    t0 = _feed(core, 5, steps=22)
    step = NS // 10
    core.on_ego(t0 - step, 0.0, 0.0, "map")
    first = core.step(t0 - step)  # a2 by the model
    i = first.track_ids.index("a2")
    core.on_ego(t0, 0.0, 0.0, "map")
    second = core.step(t0)  # a2 left out: its forecast of one step before, re-based
    j = second.track_ids.index("a2")
    assert (first.kinds[i], second.kinds[j]) == ("model", "prev")
    np.testing.assert_array_equal(second.probs[j], first.probs[i])
    old = first.xy[i]  # [6, 31, 2]
    moved = old[:, 1:] - old[:, 1:2]  # relative to the pose the old forecast had for t0
    np.testing.assert_allclose(second.xy[j, :, :30] - second.xy[j, :, :1], moved, atol=1e-9)


def test_forecasts_older_than_the_limit_are_not_reused() -> None:
    """reuse_max_age_s 0.1: only forecasts of the previous cycle come back; an agent whose
    turn came two cycles ago gets constant velocity."""
    core = _rotation_core(0.1)
    t0 = _feed(core, 5, steps=23)
    step = NS // 10
    for t in range(t0 - 2 * step, t0 + 1, step):
        core.on_ego(t, 0.0, 0.0, "map")
        result = core.step(t)
    kinds = _kinds(result)  # third cycle: a4 by the model, a3 one cycle old, a2 two cycles old
    assert (kinds["a4"], kinds["a3"], kinds["a2"]) == ("model", "prev", "cv")


def test_reuse_off_keeps_the_nearest_every_cycle() -> None:
    core = _rotation_core(0.0)
    t0 = _feed(core, 5, steps=22)
    step = NS // 10
    for t in (t0 - step, t0):
        core.on_ego(t, 0.0, 0.0, "map")
        result = core.step(t)
        assert result.kinds == ["model"] * 3 + ["cv"] * 2
        assert result.track_ids[:3] == ["a0", "a1", "a2"]
    assert core.reused_forecasts == 0


def test_a_clock_reset_forgets_the_forecasts() -> None:
    core = _rotation_core(0.5)
    t0 = _feed(core, 5)
    core.on_ego(t0, 0.0, 0.0, "map")
    core.step(t0)
    core.step(T0 - 60 * NS)
    assert core.clock_resets == 1 and not core._forecasts


def test_a_tracker_stamping_each_object_at_its_own_time_has_every_agent_predicted() -> None:
    """Each object stamped at its own detection time, spread over 85 ms of every step: every
    agent is predicted each cycle (seen_within_s, 90 ms), from its position extrapolated to
    t0; with seen_within_s 0 only those within half a step of the newest stamp were."""
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    cores = {w: PredictorCore(Forecaster(model), CoreConfig(max_agents=8, seen_within_s=w)) for w in (0.09, 0.0)}
    offsets = np.linspace(0.0, 0.085, 6)  # [6] s into each step
    step = NS // 10
    for core in cores.values():
        for k in range(20):
            for a, off in enumerate(offsets):
                t = k * 0.1 + off
                core.on_track(f"a{a}", T0 + k * step + round(off * NS), 100.0 * a + 8.0 * t, 0.0, "map")
    now = T0 + 19 * step + round(offsets[-1] * NS)
    seen = cores[0.09].tick(now)
    assert sorted(seen.track_ids) == [f"a{a}" for a in range(6)] and set(seen.kinds) == {"model"}
    t0 = 1.9 + offsets[-1]
    start = {tid: seen.xy[i, 0, 0, 0] for i, tid in enumerate(seen.track_ids)}  # poses[0] x: the t0 position
    np.testing.assert_allclose([start[f"a{a}"] for a in range(6)], 100.0 * np.arange(6) + 8.0 * t0, atol=1e-6)
    assert len(cores[0.0].tick(now).track_ids) == int((offsets[-1] - offsets <= 0.05).sum()) < 6


def test_input_quiet_zero_predicts_an_incomplete_step_settle_s_after_its_first_message() -> None:
    """arriving_quiet_s 0 (input_quiet_ms: 0): the earlier rule, an incomplete step is due
    settle_s after its first observation however many are still coming."""
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    core = PredictorCore(Forecaster(model), CoreConfig(arriving_quiet_s=0.0))
    for k in range(3):
        for i in range(4):
            core.on_track(f"t{i}", T0 + k * NS // 10, 1.0 * k, 4.0 * i, "map", received_s=float(k))
    for i in range(3):  # "t3" vanished; the burst keeps coming past settle_s
        core.on_track(f"t{i}", T0 + 3 * NS // 10, 3.0, 4.0 * i, "map", received_s=3.0 + 0.015 * i)
    assert not core.newest_complete and core.ready_at_s(0.02) == pytest.approx(3.02)
    assert not core.burst_continues


def _core_with_complete_steps(n: int, steps: int = 3) -> PredictorCore:
    """A small model's core that has seen ``steps`` complete steps of ``n`` tracks t0..t{n-1},
    each step's burst at second k (wall time)."""
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    core = PredictorCore(Forecaster(model), CoreConfig())
    for k in range(steps):
        for i in range(n):
            core.on_track(f"t{i}", T0 + k * NS // 10, 1.0 * k, 4.0 * i, "map", received_s=float(k))
    return core


def test_a_step_with_a_few_vanished_tracks_is_due_once_its_burst_is_quiet() -> None:
    """All but VANISHED_SHARE of the previous step's tracks reported (the rest vanished, as
    with a tracker's churn): due arriving_quiet_s after its last observation, before settle_s
    (a shorter pause inside the burst does not cut it); with more of them missing the burst
    is taken to be still coming."""
    from eqdrive_ros.core.predictor_core import VANISHED_SHARE

    n, settle = 40, 0.02
    core = _core_with_complete_steps(n)
    vanished = int(VANISHED_SHARE * n)
    assert vanished >= 1
    for i in range(n - vanished):
        core.on_track(f"t{i}", T0 + 3 * NS // 10, 3.0, 4.0 * i, "map", received_s=3.0 + 1e-4 * i)
        if i < n - vanished - 1:
            assert not core.newest_nearly_complete or i >= n - 2 * vanished - 1
    last = 3.0 + 1e-4 * (n - vanished - 1)
    assert core.newest_nearly_complete and not core.newest_complete
    quiet = core.cfg.arriving_quiet_s
    assert core.ready_at_s(settle) == pytest.approx(last + quiet) and last + quiet < 3.0 + settle
    for i in range(n):  # the next step: only half of the burst so far
        if i < n // 2:
            core.on_track(f"t{i}", T0 + 4 * NS // 10, 4.0, 4.0 * i, "map", received_s=4.0 + 1e-4 * i)
    assert not core.newest_nearly_complete and core.ready_at_s(settle) == pytest.approx(4.0 + settle)


def test_a_step_whose_few_missing_tracks_were_replaced_by_new_ids_is_due_as_complete() -> None:
    """A tracker's churn: the few tracks of the previous step missing now (at most
    VANISHED_SHARE) were replaced by new ids, so the step holds as many tracks as the last:
    due BURST_QUIET_S after its last observation, as a complete one, not arriving_quiet_s.
    One track fewer than the last step (a track that vanished, none born): the quiet wait."""
    from eqdrive_ros.core.predictor_core import BURST_QUIET_S, VANISHED_SHARE

    n, settle = 40, 0.02
    core = _core_with_complete_steps(n)
    replaced = int(VANISHED_SHARE * n)
    assert replaced >= 1
    for i in range(n):  # the last `replaced` ids are new ones
        tid = f"t{i}" if i < n - replaced else f"new{i}"
        core.on_track(tid, T0 + 3 * NS // 10, 3.0, 4.0 * i, "map", received_s=3.0 + 1e-4 * i)
        if i < n - 1:
            assert not core.newest_replaced  # fewer tracks than the last step so far: maybe still coming
    last = 3.0 + 1e-4 * (n - 1)
    assert core.newest_replaced and not core.newest_complete
    assert core.ready_at_s(settle) == pytest.approx(last + BURST_QUIET_S)
    for i in range(n - 1):  # the next step: one of the last step's tracks missing, no new one
        tid = f"t{i}" if i < n - replaced else f"new{i}"
        core.on_track(tid, T0 + 4 * NS // 10, 4.0, 4.0 * i, "map", received_s=4.0 + 1e-4 * i)
    assert core.newest_nearly_complete and not core.newest_replaced
    assert core.ready_at_s(settle) == pytest.approx(4.0 + 1e-4 * (n - 2) + core.cfg.arriving_quiet_s)


def _valid_at_ready(core: PredictorCore, msgs: list[tuple[float, str, int]], settle: float = 0.02) -> list[int]:
    """Feed (arrival s, id, stamp ns) in arrival order; whenever the newest step becomes due
    (as the node's input cycle asks: ready_at_s, not inside a burst of many stamps), the
    number of tracks valid at that t0 -- once per step."""
    counts, last_t0 = [], None

    def check(wall: float) -> None:
        nonlocal last_t0
        if core.burst_continues and wall < core.ready_at_s(settle):
            return
        t0 = core.prediction_time(core.newest_step_ns, wall, settle)
        if t0 is not None and (last_t0 is None or t0 >= last_t0 + 0.9 * NS // 10):
            counts.append(int(core.buffer.window(t0).valid[:, -1].sum()))
            last_t0 = t0

    for i, (at, tid, stamp) in enumerate(msgs):
        if core.newest_step_ns is not None and core.ready_at_s(settle) <= at:
            check(max(core.ready_at_s(settle), msgs[i - 1][0]))
        core.on_track(tid, stamp, stamp / NS, float(hash(tid) % 1000), "map", received_s=at)
        check(at)
    check(msgs[-1][0] + 1.0)
    return counts


def test_every_agent_is_due_with_slow_back_to_back_bursts_and_with_shuffled_per_object_stamps() -> None:
    """A synchronous tracker whose 128-message bursts fill 91.5 % of the step (8.5 ms apart:
    closer than arriving_quiet_s) and, every step, one track vanished; and a tracker that
    stamps each object at its own time within the step but publishes in id order: every
    agent of each step is valid when the step is due (a review found 1 and 90 of 128)."""
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1))
    rng = np.random.default_rng(0)
    step = NS // 10
    back_to_back, shuffled = [], []
    offsets = rng.uniform(0.0, 0.085, 128)  # [128] s: each object's own stamp within the step
    for k in range(25):
        for i in range(128):
            if not (i == k % 128 and k > 20):  # churn: one track missing from each of the last steps
                back_to_back.append((0.1 * k + 0.0915 * i / 127, f"c{i}", T0 + k * step))
            shuffled.append((0.1 * k + 0.090 + 0.04 * i / 127, f"o{i}", T0 + k * step + round(offsets[i] * NS)))
    for msgs, want in ((back_to_back, 127), (shuffled, 128)):
        core = PredictorCore(Forecaster(model), CoreConfig(max_agents=128))
        counts = _valid_at_ready(core, msgs)
        assert counts[-3:] and min(counts[-3:]) >= want, counts[-5:]
