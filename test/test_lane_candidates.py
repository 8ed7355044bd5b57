"""Lane graph (successors given or from coincident endpoints) and lane candidate paths."""

from __future__ import annotations

import numpy as np

from eqdrive_ros.core.lane_candidates import CandidateConfig, lane_candidates, travel_headings
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.data.records import Centerline

OFFSET = np.array([4000.0, -2000.0])  # city-frame magnitudes
CFG = CandidateConfig(count=6, num_points=100, behind_m=20.0, ahead_m=79.0)
EAST = np.array([[1.0, 0.0]])


def _junction(extra: list[Centerline] | None = None, a_successors: tuple[str, ...] | None = None) -> LaneMap:
    """P -> A -> {B straight, C left}; D runs the other way 3 m to the left."""
    lanes = [
        Centerline("P", np.array([[-50.0, 0.0], [0.0, 0.0]]) + OFFSET),
        Centerline("A", np.array([[0.0, 0.0], [25.0, 0.0], [50.0, 0.0]]) + OFFSET, a_successors),
        Centerline("B", np.array([[50.0, 0.0], [150.0, 0.0]]) + OFFSET),
        Centerline("C", np.array([[50.0, 0.0], [50.0, 100.0]]) + OFFSET),
        Centerline("D", np.array([[150.0, 3.0], [0.0, 3.0]]) + OFFSET),
    ]
    return LaneMap(lanes + (extra or []))


def test_successors_from_coincident_endpoints_or_given() -> None:
    lm = _junction()
    ids = lm.lane_ids
    succ = {ids[i]: sorted(ids[j] for j in lm.successors[i]) for i in range(len(ids))}
    assert succ == {"P": ["A"], "A": ["B", "C"], "B": [], "C": [], "D": []}
    assert [ids[j] for j in lm.predecessors[ids.index("A")]] == ["P"]
    given = _junction(a_successors=("C", "not-in-map"))  # the map's topology wins; unknown ids ignored
    assert [given.lane_ids[j] for j in given.successors[1]] == ["C"]


def test_branching_at_a_junction() -> None:
    lm = _junction()
    point = OFFSET + [40.0, 0.5]
    paths, mask = lane_candidates(lm, point[None], EAST, CFG)
    assert mask[0].tolist() == [True, True, False, False, False, False]  # A->B, A->C; D points the other way
    k0 = 20  # the projection
    np.testing.assert_allclose(paths[0, 0, k0], OFFSET + [40.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(paths[0, 0, 0], OFFSET + [20.0, 0.0], atol=1e-9)  # 20 m behind
    np.testing.assert_allclose(paths[0, 0, -1], OFFSET + [119.0, 0.0], atol=1e-9)  # 79 m ahead, straight
    np.testing.assert_allclose(paths[0, 1, -1], OFFSET + [50.0, 69.0], atol=1e-9)  # 10 m on A, 69 m up C
    steps = np.sqrt((np.diff(paths[0, 1], axis=0) ** 2).sum(-1))
    assert np.all(steps <= 1.0 + 1e-9) and np.all(steps > 0.7)  # 1 m apart (the corner cuts a little)


def test_heading_unknown_accepts_both_directions_and_behind_uses_predecessors() -> None:
    lm = _junction()
    paths, mask = lane_candidates(lm, (OFFSET + [5.0, 1.5])[None], np.zeros((1, 2)), CFG)
    assert mask[0].sum() == 3  # A->B, A->C and D (2 start lanes within 4 m, any direction)
    np.testing.assert_allclose(paths[0, 0, 0], OFFSET + [-15.0, 0.0], atol=1e-9)  # 15 m back on P
    d = paths[0, 2]
    assert d[-1, 0] < d[0, 0]  # D runs west
    np.testing.assert_allclose(d[20], OFFSET + [5.0, 3.0], atol=1e-9)


def test_far_agent_falls_back_and_no_map_is_empty() -> None:
    lm = _junction()
    paths, mask = lane_candidates(lm, (OFFSET + [100.0, -10.0])[None], EAST, CFG)  # 10 m from B
    assert mask[0].sum() == 1 and np.allclose(paths[0, 0, 20], OFFSET + [100.0, 0.0])
    _, mask = lane_candidates(lm, (OFFSET + [100.0, -60.0])[None], EAST, CFG)  # beyond the fallback radius
    assert not mask.any()
    paths, mask = lane_candidates(None, OFFSET[None], EAST, CFG)
    assert paths.shape == (1, 6, 100, 2) and not mask.any()


def test_near_duplicates_dropped() -> None:
    twin = Centerline("A2", np.array([[0.0, 0.2], [50.0, 0.2]]) + OFFSET)  # 0.2 m beside A, a dead end
    lm = _junction([twin, Centerline("E", np.array([[50.0, 0.2], [150.0, 0.2]]) + OFFSET)])
    paths, mask = lane_candidates(lm, (OFFSET + [40.0, 0.1])[None], EAST, CFG)
    # A->B, A->C, A2->E: A2->E stays within 0.2 m of A->B everywhere: dropped
    assert mask[0].sum() == 2


def test_candidates_rotate_and_translate_with_the_scene() -> None:
    rng = np.random.default_rng(3)
    lm = _junction()
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    shift = np.array([-1234.5, 678.9])
    moved = LaneMap([Centerline(i, (xy - OFFSET) @ rot.T + shift) for i, xy in zip(lm.lane_ids, lm.lanes)])
    points = OFFSET + rng.uniform([-10, -3], [140, 4], size=(16, 2))
    heads = np.tile(EAST, (16, 1))
    a, ma = lane_candidates(lm, points, heads, CFG)
    b, mb = lane_candidates(moved, (points - OFFSET) @ rot.T + shift, heads @ rot.T, CFG)
    assert np.array_equal(ma, mb)
    np.testing.assert_allclose(((a - OFFSET) @ rot.T + shift)[ma], b[mb], atol=1e-6)


def test_travel_headings() -> None:
    t = np.arange(20, dtype=np.float64)
    xy = np.stack([np.stack([t, 0 * t], -1), np.stack([0 * t, 0.01 * t], -1)])  # moving east; creeping
    valid = np.ones((2, 20), dtype=bool)
    h = travel_headings(xy, valid, 10, 1.0)
    np.testing.assert_allclose(h, [[1.0, 0.0], [0.0, 0.0]])


def test_a_lane_turning_back_is_no_successor() -> None:
    ids_xy = [("in", [[0.0, 0.0], [50.0, 0.0]]), ("back", [[50.0, 0.0], [0.0, 0.5]]), ("on", [[50.0, 0.0], [90.0, 5.0]])]
    lm = LaneMap([Centerline(i, np.array(xy) + OFFSET) for i, xy in ids_xy])
    assert [lm.lane_ids[j] for j in lm.successors[0]] == ["on"]  # "back" starts there but points back


def test_a_projection_pinned_to_a_lane_end_belongs_to_the_neighbour_lane() -> None:
    lm = _junction()
    # 1 m before A's end: B and C (starting at A's end, 1.02 m away) are not start lanes of their own
    paths, mask = lane_candidates(lm, (OFFSET + [49.0, 0.2])[None], EAST, CFG)
    assert mask[0].sum() == 2
    np.testing.assert_allclose(paths[0, :2, 20], [OFFSET + [49.0, 0.0]] * 2, atol=1e-9)


def test_waiting_agent_keeps_the_direction_it_came_from() -> None:
    t = np.arange(20, dtype=np.float64)
    creep = np.where(t < 8, t * 0.8, 5.6 + 0.01 * (t - 8))  # drove east, then waited 1.2 s
    xy = np.stack([creep, 0 * t], -1)[None]
    h = travel_headings(xy, np.ones((1, 20), dtype=bool), 10, 1.0)
    np.testing.assert_allclose(h, [[1.0, 0.0]])
