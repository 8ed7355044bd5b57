"""SceneBuilder: slots, masks, centring, lanes, futures; one builder for every caller."""

from __future__ import annotations

import numpy as np
import pytest

from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.scene_builder import AgentWindow, SceneBatch, SceneBuilder, SceneConfig, nearest_first
from eqdrive_ros.data.records import Centerline

CITY = np.array([3000.0, -1500.0])  # large city-frame offset, as in Argoverse


def _window() -> AgentWindow:
    t_in, t_out = 20, 30
    steps = np.arange(t_in + t_out, dtype=np.float64)
    tracks = {
        "focal": np.stack([steps * 1.0, np.zeros_like(steps)], -1),
        "near": np.stack([steps * 1.0, np.full_like(steps, 3.0)], -1),
        "mid": np.stack([steps * 0.5, np.full_like(steps, -8.0)], -1),
        "far": np.stack([steps * 0.0 + 60.0, np.full_like(steps, 40.0)], -1),
        "gone": np.stack([steps, np.full_like(steps, 1.0)], -1),  # absent at t0
        "partial": np.stack([steps * 1.0, np.full_like(steps, 5.0)], -1),  # 1 valid step
    }
    xy = np.stack(list(tracks.values())) + CITY  # [N, 50, 2]
    valid = np.ones(xy.shape[:2], dtype=bool)
    valid[4, t_in - 1 :] = False
    valid[5, : t_in - 1] = False
    valid[2, 40:] = False  # "mid" leaves during the future
    xy[~valid] = np.nan
    return AgentWindow(list(tracks), xy[:, :t_in], valid[:, :t_in], xy[:, t_in:], valid[:, t_in:])


def _lanes() -> LaneMap:
    return LaneMap(
        [
            Centerline("road", np.array([[-200.0, 0.0], [400.0, 0.0]]) + CITY),
            Centerline("side", np.array([[19.0, -100.0], [19.0, 100.0]]) + CITY),
            Centerline("away", np.array([[1000.0, 0.0], [1100.0, 0.0]]) + CITY),
        ]
    )


def test_eligible_and_full_length() -> None:
    w = _window()
    assert w.eligible_focals(2).tolist() == [0, 1, 2, 3]  # "partial" has 1 step, "gone" absent
    assert w.eligible_focals(1).tolist() == [0, 1, 2, 3, 5]
    assert w.full_length().tolist() == [0, 1, 3]
    assert w.full_length(20).tolist() == [0, 1, 3]  # t_in past steps = every past step
    # fewer past steps admit "partial" (seen at t0 only) but never "mid" (leaves in the
    # future) or "gone" (absent at t0)
    assert w.full_length(2).tolist() == [0, 1, 3]
    assert w.full_length(1).tolist() == [0, 1, 3, 5]


def test_slots_nearest_present_others_and_padding() -> None:
    w = _window()
    cfg = SceneConfig()
    b = SceneBuilder(cfg).build(w, [0, 3], _lanes())
    assert b.focal_ids == ["focal", "far"]
    # focal at (19, 0): near (3 m), partial (5 m), mid (~12.9 m); far (~58 m) is 4th.
    assert b.agent_index[0].tolist() == [0, 1, 5, 2]
    assert b.agent_index[1, 0] == 3
    b6 = SceneBuilder(SceneConfig(num_agents=6)).build(w, [0], None)
    assert b6.agent_index[0].tolist() == [0, 1, 5, 2, 3, -1]  # "gone" is never a slot
    assert not b6.agent_mask[0, 5].any()
    assert np.all(b6.agents[0, 5] == 0.0)


def test_neighbours_beyond_the_radius_are_no_slots() -> None:
    """A car farther than neighbour_radius_m at t0 never becomes a neighbour slot (the
    training scenes' neighbours lie within ~200 m); within it, nearest first as before."""
    w = _window()
    b6 = SceneBuilder(SceneConfig(num_agents=6, neighbour_radius_m=50.0)).build(w, [0, 3], None)
    assert b6.agent_index[0].tolist() == [0, 1, 5, 2, -1, -1]  # "far" (~58 m) is left out
    assert b6.agent_index[1].tolist() == [3, -1, -1, -1, -1, -1]  # nobody within 50 m of "far"
    assert not b6.agent_mask[1, 1:].any()


def test_centred_float32_with_masks() -> None:
    w = _window()
    b = SceneBuilder().build(w, [0], _lanes())
    assert b.agents.dtype == np.float32 and b.agents.shape == (1, 4, 20, 2)
    np.testing.assert_allclose(b.origin[0], CITY + [19.0, 0.0])
    np.testing.assert_allclose(b.agents[0, 0, -1], [0.0, 0.0])
    np.testing.assert_allclose(b.agents[0, 0, 0], [-19.0, 0.0])
    np.testing.assert_allclose(b.agents[0, 1, -1], [0.0, 3.0])
    # "partial" has only its last step: others are masked and zero (never NaN).
    assert b.agent_mask[0, 2].tolist() == [False] * 19 + [True]
    assert np.isfinite(b.agents).all()
    # Futures: centred too; "mid" future is masked after step 40.
    assert b.future is not None and b.future_mask is not None
    np.testing.assert_allclose(b.future[0, 0, 0], [1.0, 0.0])
    np.testing.assert_allclose(b.future[0, 0, -1], [30.0, 0.0])
    assert b.future_mask[0, 3].sum() == 20


def test_lane_candidates_centred_resampled() -> None:
    cfg = SceneConfig()
    b = SceneBuilder(cfg).build(_window(), [0], _lanes())
    assert b.lanes.shape == (1, cfg.num_lanes, cfg.lane_points, 2)
    # the focal agent drives +x along "road"; "side" crosses it at 90 degrees: not a candidate
    assert b.lane_mask[0].tolist() == [True] + [False] * 9
    road = b.lanes[0, 0]
    np.testing.assert_allclose(road[0], [-cfg.lane_behind_m, 0.0], atol=1e-4)
    np.testing.assert_allclose(road[cfg.lane_origin_index], [0.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(road[-1], [cfg.lane_ahead_m, 0.0], atol=1e-4)
    np.testing.assert_allclose(np.diff(road[:, 0]), cfg.lane_spacing_m, atol=1e-4)
    assert np.all(b.lanes[0, 1:] == 0.0)


def test_no_lane_map_and_empty_focal() -> None:
    b = SceneBuilder().build(_window(), [1], None)
    assert not b.lane_mask.any()
    empty = SceneBuilder().build(_window(), [], _lanes())
    assert len(empty) == 0 and empty.agents.shape == (0, 4, 20, 2)


def test_focal_must_be_present() -> None:
    with pytest.raises(ValueError, match="observed at t0"):
        SceneBuilder().build(_window(), [4], None)


def test_concat_and_select_roundtrip() -> None:
    sb = SceneBuilder()
    w = _window()
    a, c = sb.build(w, [0, 1], _lanes()), sb.build(w, [2], _lanes())
    both = SceneBatch.concat([a, c])
    assert both.focal_ids == ["focal", "near", "mid"]
    sel = both.select(np.array([2]))
    np.testing.assert_array_equal(sel.agents, c.agents)
    np.testing.assert_array_equal(sel.lanes, c.lanes)


def test_scene_geometry_follows_the_model_config() -> None:
    """The one link between model sizes and the builder: defaults agree, and a model
    built for other candidate sampling gets a builder that samples that way."""
    from eqdrive_ros.inference import scene_config_for
    from eqdrive_ros.model.config import EqDriveConfig

    cfg = scene_config_for(EqDriveConfig())
    assert cfg == SceneConfig()
    assert cfg.lane_origin_index == EqDriveConfig().lane_origin_index
    assert cfg.lane_spacing_m == pytest.approx(EqDriveConfig().lane_spacing_m)
    other = scene_config_for(EqDriveConfig(lane_points=50, lane_origin_index=10, lane_spacing_m=2.0), lane_radius_m=9.0)
    assert (other.lane_points, other.lane_origin_index, other.lane_radius_m) == (50, 10, 9.0)
    assert other.lane_spacing_m == pytest.approx(2.0)


def test_nearest_first_orders_like_a_stable_sort() -> None:
    """The count smallest finite values per row, ties by column, -1 where a row has fewer:
    against a stable argsort of every row, with many ties (integer distances) and infs."""
    rng = np.random.default_rng(1)
    for count in (1, 4, 7, 40):
        dist = rng.integers(0, 6, (30, 25)).astype(float)
        dist[rng.uniform(size=dist.shape) < 0.4] = np.inf
        dist[3] = np.inf  # a row with nothing
        order = np.argsort(dist, axis=1, kind="stable")[:, :count]
        want = np.where(np.isfinite(np.take_along_axis(dist, order, axis=1)), order, -1)
        want = np.pad(want, ((0, 0), (0, count - want.shape[1])), constant_values=-1)
        np.testing.assert_array_equal(nearest_first(dist, count), want)
    np.testing.assert_array_equal(nearest_first(np.array([[1.0, np.nan, np.nan, 0.5]]), 2), [[3, 0]])  # NaN: absent
