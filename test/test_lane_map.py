"""LaneMap: nearest lanes, exact distances, arc lengths, windows, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest

from eqdrive_ros.core.lane_map import LaneMap, clean_polyline
from eqdrive_ros.geometry import densify
from eqdrive_ros.data.records import Centerline


def _map() -> LaneMap:
    return LaneMap(
        [
            Centerline("east", np.array([[0.0, 0.0], [100.0, 0.0]])),
            Centerline("north", np.array([[50.0, -50.0], [50.0, 50.0]])),
            Centerline("far", np.array([[0.0, 500.0], [10.0, 500.0]])),
            Centerline("bad", np.array([[1.0, 1.0]])),
            Centerline("nan", np.array([[np.nan, 0.0], [1.0, 1.0]])),
        ]
    )


def test_degenerate_lanes_are_dropped() -> None:
    lm = _map()
    assert lm.lane_ids == ["east", "north", "far"]
    assert clean_polyline(np.array([[1.0, 2.0], [1.0, 2.0]])) is None


def test_densify_bounds_spacing_and_keeps_endpoints() -> None:
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 3.0]])
    d = densify(xy, 2.0)
    step = np.sqrt((np.diff(d, axis=0) ** 2).sum(-1))
    assert step.max() <= 2.0 + 1e-9
    np.testing.assert_allclose(d[0], xy[0])
    np.testing.assert_allclose(d[-1], xy[-1])
    assert len(d) == 5 + 2 + 1


def test_nearest_sorted_by_exact_distance_with_arc() -> None:
    lm = _map()
    hits = lm.nearest(np.array([40.0, 3.0]), count=5, radius=50.0)
    assert [lm.lane_ids[h.lane] for h in hits] == ["east", "north"]
    assert hits[0].distance == pytest.approx(3.0)
    assert hits[0].arc == pytest.approx(40.0)
    assert hits[1].distance == pytest.approx(10.0)
    assert hits[1].arc == pytest.approx(53.0)
    assert lm.nearest(np.array([40.0, 3.0]), count=1, radius=50.0)[0].lane == hits[0].lane
    assert lm.nearest(np.array([40.0, 3.0]), count=5, radius=5.0) == hits[:1]
    assert lm.nearest(np.array([1000.0, 1000.0]), count=5, radius=50.0) == []


def test_large_city_coordinates_keep_precision() -> None:
    offset = np.array([4321.0, 2345.0])
    lm = LaneMap([Centerline("a", np.array([[0.0, 0.0], [100.0, 0.0]]) + offset)])
    (hit,) = lm.nearest(offset + [12.345678, 0.5], count=1, radius=10.0)
    assert hit.distance == pytest.approx(0.5, abs=1e-9)
    assert hit.arc == pytest.approx(12.345678, abs=1e-9)


def test_window_is_clipped_to_lane_and_resampled() -> None:
    lm = _map()
    w = lm.window(0, -30.0, 20.0, 11)
    assert w.shape == (11, 2)
    np.testing.assert_allclose(w[0], [0.0, 0.0])
    np.testing.assert_allclose(w[-1], [20.0, 0.0])
    np.testing.assert_allclose(np.diff(w[:, 0]), 2.0)


def test_empty_map() -> None:
    lm = LaneMap([])
    assert len(lm) == 0
    assert lm.nearest(np.zeros(2), 10, 50.0) == []
