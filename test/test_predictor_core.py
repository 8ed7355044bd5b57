"""PredictorCore: the node's logic without ROS (batched forward, clock jumps, frames, lanes)."""

from __future__ import annotations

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
    t0 = _feed(core, 5)
    result = core.step(t0)
    assert result.track_ids == ["a2", "a3", "a4"]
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
