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
