"""Metrics follow the argoverse-api conventions; baselines do what they claim."""

from __future__ import annotations

import numpy as np
import pytest

from eqdrive_ros.baselines.constant_velocity import predict_constant_velocity
from eqdrive_ros.baselines.lane_following import predict_lane_following
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.scene_builder import AgentWindow, SceneBuilder
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.metrics import forecast_errors, summarize


def test_metrics_pick_min_fde_mode_for_ade_and_brier() -> None:
    t = 30
    gt = np.zeros((1, t, 2))
    gt[0, :, 0] = np.arange(1, t + 1)
    # Mode 0: perfect except a 3 m final error; mode 1: 1 m lateral offset everywhere.
    m0 = gt[0].copy()
    m0[-1, 1] += 3.0
    m1 = gt[0] + [0.0, 1.0]
    pred = np.stack([m0, m1])[None]
    probs = np.array([[0.75, 0.25]])
    e = forecast_errors(pred, probs, gt)
    assert e["minFDE"][0] == pytest.approx(1.0)
    assert e["minADE"][0] == pytest.approx(1.0)  # ADE of the min-FDE mode (mode 1)
    assert e["minADE_indep"][0] == pytest.approx(0.1)  # mode 0 has the smaller ADE
    assert e["MR"][0] == 0.0
    assert e["brier_minFDE"][0] == pytest.approx(1.0 + 0.75**2)
    assert e["minFDE_1s"][0] == pytest.approx(0.0)
    assert e["minFDE_2s"][0] == pytest.approx(0.0)
    far = forecast_errors(pred + [0.0, 5.0], probs, gt)
    assert far["MR"][0] == 1.0
    assert summarize(e)["minFDE"] == pytest.approx(1.0)


def test_metrics_reject_bad_shapes() -> None:
    with pytest.raises(ValueError, match="shape mismatch"):
        forecast_errors(np.zeros((2, 6, 30, 2)), np.zeros((2, 6)), np.zeros((2, 20, 2)))


def _straight_window(speed: float, t_in: int = 20) -> AgentWindow:
    steps = np.arange(t_in, dtype=np.float64)
    xy = np.stack([steps * speed, np.zeros(t_in)], -1)[None] + [500.0, 500.0]
    valid = np.ones((1, t_in), dtype=bool)
    valid[0, 5] = False  # a gap must not matter
    return AgentWindow(["a"], xy, valid)


def test_constant_velocity_extrapolates() -> None:
    b = SceneBuilder().build(_straight_window(1.5), [0], None)
    traj, probs = predict_constant_velocity(b, 30)
    assert traj.shape == (1, 1, 30, 2)
    np.testing.assert_allclose(traj[0, 0, -1], [45.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(probs, 1.0)


def test_lane_following_follows_a_curve() -> None:
    # A lane through the agent's position that turns left by 90° after 10 m.
    theta = np.linspace(0, np.pi / 2, 30)
    arc = np.stack([10 + 20 * np.sin(theta), 20 - 20 * np.cos(theta)], -1)
    lane = np.vstack([[[-40.0, 0.0]], arc]) + [500.0 + 28.5, 500.0]
    lm = LaneMap([Centerline("curve", lane)])
    b = SceneBuilder().build(_straight_window(1.5), [0], lm)
    traj, probs = predict_lane_following(b, 30)
    assert probs[0].sum() == pytest.approx(1.0)
    assert probs[0, 0] == pytest.approx(1.0)
    end = traj[0, 0, -1]
    # Travelled 45 m along the lane: 10 m straight + 31.4 m quarter circle + 3.6 m north.
    np.testing.assert_allclose(end, [30.0, 23.6], atol=0.3)
    # Modes without a lane fall back to constant velocity.
    np.testing.assert_allclose(traj[0, 1, -1], [45.0, 0.0], atol=1e-5)


def test_lane_following_ignores_opposite_lane() -> None:
    lm = LaneMap([Centerline("back", np.array([[600.0, 500.0], [400.0, 500.0]]))])
    b = SceneBuilder().build(_straight_window(1.5), [0], lm)
    traj, probs = predict_lane_following(b, 30)
    np.testing.assert_allclose(traj[0, 0, -1], [45.0, 0.0], atol=1e-5)  # CV, not backwards


def test_lane_following_branches_into_successors() -> None:
    # The agent's lane ends at x=10; two lanes start there: straight on and left.
    base = np.array([500.0, 500.0])
    lanes = [
        Centerline("in", np.array([[-40.0, 0.0], [10.0, 0.0]]) + base + [28.5, 0.0]),
        Centerline("straight", np.array([[10.0, 0.0], [200.0, 0.0]]) + base + [28.5, 0.0]),
        Centerline("left", np.array([[10.0, 0.0], [10.0, 200.0]]) + base + [28.5, 0.0]),
    ]
    b = SceneBuilder().build(_straight_window(1.5), [0], LaneMap(lanes))
    traj, probs = predict_lane_following(b, 30)
    ends = {tuple(np.round(traj[0, h, -1], 1)) for h in range(2)}
    # 45 m travelled: 10 m to the junction then 35 m straight or left.
    assert ends == {(45.0, 0.0), (10.0, 35.0)}
    assert probs[0, :2].sum() == pytest.approx(1.0)
