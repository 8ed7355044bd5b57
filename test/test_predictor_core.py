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
