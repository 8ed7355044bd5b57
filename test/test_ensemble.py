"""Ensemble mode selection: pooled modes of several members reduced to H."""

from __future__ import annotations

import numpy as np
import pytest

from eqdrive_ros.ensemble import select_modes


def _fan(b: int, h: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """h straight trajectories fanning out 30 degrees apart (endpoints far apart)."""
    t = np.arange(1, 31)[:, None] * 1.0
    angles = np.deg2rad(30.0 * np.arange(h))
    traj = np.stack([np.concatenate([np.cos(a) * t, np.sin(a) * t], -1) for a in angles])  # [h, 30, 2]
    probs = rng.dirichlet(np.ones(h), size=b)
    return np.broadcast_to(traj, (b, h, 30, 2)).copy(), probs


@pytest.mark.parametrize("method", ["merge", "nms"])
def test_identical_members_give_back_the_member(method: str) -> None:
    rng = np.random.default_rng(0)
    traj, probs = _fan(4, 6, rng)
    pooled_t = np.concatenate([traj, traj, traj], axis=1)
    pooled_p = np.concatenate([probs, probs, probs], axis=1) / 3
    t, p = select_modes(pooled_t, pooled_p, 6, radius_m=1.0, method=method)
    order = np.argsort(-probs, axis=1, kind="stable")
    np.testing.assert_allclose(t, np.take_along_axis(traj, order[:, :, None, None], 1), atol=1e-9)
    expected = np.take_along_axis(probs, order, 1)
    np.testing.assert_allclose(p, expected / expected.sum(1, keepdims=True), atol=1e-9)


def test_merge_averages_close_modes_and_sums_their_probability() -> None:
    traj = np.zeros((1, 3, 30, 2))
    traj[0, 0, :, 0] = np.arange(1, 31)  # ends at (30, 0)
    traj[0, 1, :, 0] = np.arange(1, 31) + 0.5 * np.arange(1, 31) / 30  # ends at (30.5, 0): merged
    traj[0, 2, :, 1] = np.arange(1, 31)  # ends at (0, 30)
    probs = np.array([[0.5, 0.3, 0.2]])
    t, p = select_modes(traj, probs, 2, radius_m=1.0, method="merge")
    np.testing.assert_allclose(p, [[0.8, 0.2]])
    np.testing.assert_allclose(t[0, 0, -1], [(0.5 * 30 + 0.3 * 30.5) / 0.8, 0.0])
    t, p = select_modes(traj, probs, 2, radius_m=1.0, method="nms")
    np.testing.assert_allclose(t[0, 0, -1], [30.0, 0.0])  # the close mode is suppressed, not averaged
    np.testing.assert_allclose(t[0, 1, -1], [0.0, 30.0])
    np.testing.assert_allclose(p, [[0.5 / 0.7, 0.2 / 0.7]])


def test_never_fewer_modes_than_asked() -> None:
    traj = np.zeros((2, 12, 30, 2))  # all identical: one cluster
    probs = np.full((2, 12), 1 / 12)
    for method in ("merge", "nms"):
        t, p = select_modes(traj, probs, 6, radius_m=5.0, method=method)
        assert t.shape == (2, 6, 30, 2) and np.allclose(p.sum(1), 1.0) and (p > 0).all()
    with pytest.raises(ValueError, match="cannot give"):
        select_modes(traj[:, :4], probs[:, :4], 6)


# --- heatmap averaging (goal-decoder members) -------------------------------------------

def test_heatmap_ensemble_of_one_model_twice_is_that_model() -> None:
    """Two copies of one goal model: the averaged heatmap is the model's own, so the
    ensemble chooses and completes exactly the model's modes."""
    import torch

    from eqdrive_ros.model.goal_ensemble import GoalEnsemble
    from test_model_symmetry import make_model, random_scene

    model = make_model(torch.float64, goal_decoder=True, goal_select_refine=2, goal_select_miss_cost_m=4.0)
    scene = random_scene(seed=31)
    with torch.no_grad():
        single = model(*scene)
        both = GoalEnsemble([model, model]).eval()(*scene)
    assert (both.traj[:, 0] - single.traj[:, 0]).abs().amax().item() < 1e-9
    assert (both.probs - single.probs).abs().amax().item() < 1e-9
    assert torch.equal(both.traj[:, 1:], single.traj[:, 1:])  # neighbours: the first member's


def test_heatmap_ensemble_changes_with_a_second_model_and_refuses_other_decoders() -> None:
    import torch

    from eqdrive_ros.ensemble import EnsembleForecaster
    from eqdrive_ros.inference import Forecaster
    from eqdrive_ros.model.goal_ensemble import GoalEnsemble
    from test_model_symmetry import make_model, random_scene

    a = make_model(torch.float64, goal_decoder=True)
    torch.manual_seed(5)
    from eqdrive_ros.model import EqDrive, EqDriveConfig
    b = EqDrive(EqDriveConfig(goal_decoder=True)).double().eval()
    scene = random_scene(seed=32)
    with torch.no_grad():
        out = GoalEnsemble([a, b]).eval()(*scene)
        alone = a(*scene)
    assert torch.isfinite(out.traj).all() and torch.allclose(out.probs.sum(-1), torch.ones(3, dtype=out.probs.dtype))
    assert (out.traj[:, 0] - alone.traj[:, 0]).abs().amax().item() > 1e-3
    with pytest.raises(ValueError, match="no goal decoder"):
        GoalEnsemble([a, make_model(torch.float64)])
    fc = EnsembleForecaster([Forecaster(a), Forecaster(b)], method="heatmap")
    assert len(fc.members) == 1 and isinstance(fc.members[0].model, GoalEnsemble)
    with pytest.raises(ValueError, match="selection"):
        EnsembleForecaster([Forecaster(a)], method="vote")


def test_inference_settings_keep_each_members_own_config() -> None:
    """--set on an ensemble changes the named setting in every member and nothing else:
    members trained with other settings keep theirs."""
    import torch

    from eqdrive_ros.inference import apply_inference_settings
    from eqdrive_ros.model.goal_ensemble import GoalEnsemble
    from test_model_symmetry import make_model

    a = make_model(torch.float64, goal_decoder=True, heading_window=12, goal_select_temperature=2.0)
    b = make_model(torch.float64, goal_decoder=True)
    ens = GoalEnsemble([a, b])
    apply_inference_settings(ens, {})
    assert a.cfg.heading_window == 12 and a.goal_decoder.cfg.goal_select_temperature == 2.0
    apply_inference_settings(ens, {"goal_select_r": 0.4})
    assert a.cfg.heading_window == 12 and a.goal_decoder.cfg.goal_select_temperature == 2.0
    assert b.cfg.heading_window == 10
    assert all(m.cfg.goal_select_r == 0.4 and m.goal_decoder.cfg.goal_select_r == 0.4 for m in (a, b))
