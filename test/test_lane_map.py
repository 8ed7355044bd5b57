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


def _brute_nearest(lanes: list[np.ndarray], point: np.ndarray, count: int, radius: float) -> list[tuple[int, float, float]]:
    """Reference: exact distance from the point to every segment of every lane."""
    best = []
    for li, xy in enumerate(lanes):
        a, b = xy[:-1], xy[1:]
        ab = b - a
        u = np.clip(((point - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        d = np.sqrt((((a + ab * u[:, None]) - point) ** 2).sum(-1))
        k = int(np.argmin(d))
        seg_len = np.sqrt((ab * ab).sum(-1))
        arc = float(seg_len[:k].sum() + u[k] * seg_len[k])
        if d[k] <= radius:
            best.append((li, float(d[k]), arc))
    best.sort(key=lambda t: (t[1], t[0]))
    return best[:count]


def test_nearest_many_equals_brute_force_on_random_curvy_lanes() -> None:
    rng = np.random.default_rng(3)
    centerlines = []
    for i in range(40):  # random walks: bends, U-turns and crossings
        steps = rng.normal(0.0, 1.0, (int(rng.integers(2, 30)), 2)) * rng.uniform(0.5, 15.0)
        centerlines.append(Centerline(f"l{i}", 3000.0 + rng.uniform(-80, 80, 2) + np.cumsum(steps, axis=0)))
    lm = LaneMap(centerlines)
    points = 3000.0 + rng.uniform(-100, 100, (200, 2))
    hits = lm.nearest_many(points, count=10, radius=30.0)
    assert hits.lane.shape == (200, 10)
    for q, point in enumerate(points):
        ref = _brute_nearest(lm.lanes, point, 10, 30.0)
        got = [(int(li), d, s) for li, d, s in zip(hits.lane[q], hits.distance[q], hits.arc[q]) if li >= 0]
        assert [g[0] for g in got] == [r[0] for r in ref], q
        np.testing.assert_allclose([g[1] for g in got], [r[1] for r in ref], atol=1e-9)
        np.testing.assert_allclose([g[2] for g in got], [r[2] for r in ref], atol=1e-6)
        assert not hits.mask[q, len(ref):].any()


def test_windows_equal_per_lane_interpolation() -> None:
    rng = np.random.default_rng(4)
    lm = LaneMap([Centerline(f"l{i}", np.cumsum(rng.normal(0, 5, (12, 2)), axis=0) + 1e4) for i in range(6)])
    lane = rng.integers(0, len(lm), 50)
    lo = rng.uniform(-20, 60, 50)
    hi = lo + rng.uniform(0, 80, 50)
    got = lm.windows(lane, lo, hi, 100)  # [50, 100, 2]
    for n, li in enumerate(lane):
        arc, xy = lm.arcs[li], lm.lanes[li]
        s = np.linspace(max(lo[n], 0.0), min(hi[n], arc[-1]), 100)
        ref = np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=-1)
        np.testing.assert_allclose(got[n], ref, atol=1e-9)
    assert lm.windows(lane[:0], lo[:0], hi[:0], 100).shape == (0, 100, 2)
