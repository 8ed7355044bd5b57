"""Lane graph (successors given or from coincident endpoints), lane candidate paths, and the
lane-graph cache (results identical to searching from scratch)."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from eqdrive_ros.core.lane_candidates import (CandidateConfig, LaneGraph, LaneGraphCache, _choose_start_lanes,
                                              _lane_of_points, lane_candidates, search_start_paths, start_lanes,
                                              travel_headings)
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.scene_builder import SceneBuilder, SceneConfig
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


def test_paths_go_straight_on_beyond_a_dead_end_and_before_a_lane_without_predecessors() -> None:
    """One lane, no neighbours: the 20 m behind the agent start before the lane does and the
    79 m ahead end after it, both straight on along the end segments (1 m apart)."""
    lm = LaneMap([Centerline("A", np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 40.0]]) + OFFSET)])
    ahead_only, ahead_mask = lane_candidates(lm, (OFFSET + [25.0, 0.0])[None], EAST, CFG)  # the path starts on A
    assert ahead_mask[0].sum() == 1
    np.testing.assert_allclose(ahead_only[0, 0, 0], OFFSET + [5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(ahead_only[0, 0, -1], OFFSET + [30.0, 74.0], atol=1e-9)  # 34 m beyond the end
    paths, mask = lane_candidates(lm, (OFFSET + [10.0, 0.0])[None], EAST, CFG)  # 10 m in, 60 of 70 m left
    assert mask[0].sum() == 1
    path = paths[0, 0]
    np.testing.assert_allclose(path[0], OFFSET + [-10.0, 0.0], atol=1e-9)  # 10 m before the lane starts
    np.testing.assert_allclose(path[20], OFFSET + [10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(path[-1], OFFSET + [30.0, 59.0], atol=1e-9)  # 19 m beyond its end, north
    step = np.sqrt((np.diff(path, axis=0) ** 2).sum(-1))  # [K - 1]
    np.testing.assert_allclose(step[:10], 1.0, atol=1e-9)  # straight on before the start...
    np.testing.assert_allclose(step[80:], 1.0, atol=1e-9)  # ...and beyond the end
    np.testing.assert_allclose(path[80:, 0], OFFSET[0] + 30.0, atol=1e-9)


def test_candidate_config_refuses_points_that_run_backwards() -> None:
    for bad in ({"behind_m": -1.0}, {"ahead_m": -5.0}, {"num_points": 0}, {"ahead_m": float("nan")}):
        with pytest.raises(ValueError):
            CandidateConfig(**bad)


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


# --- the lane-graph cache: identical to searching from scratch ------------------------------

DRIVE_STEP_M = (0.5, 3.0)  # metres an agent moves per cycle (5-30 m/s at 10 Hz)
LATERAL_NOISE_M = 0.3
UNKNOWN_HEADING_EVERY = 5  # every 5th agent stands still as far as its heading goes
REAL_SQUARE_CENTRE = np.array([2550.0, 1200.0])  # as bench/bench_node.py: busy Pittsburgh
REAL_SQUARE_HALF_M = 250.0


def _network(seed: int = 0) -> LaneMap:
    """A generated road network with branches, merges, loops, dead ends and short lanes:
    one lane per direction on every edge of a jittered 6 x 6 grid (1.5 m right of the
    edge, bent in the middle, some edges cut into 2-4 pieces of 2-40 m); a lane's
    successors (given) are the lanes leaving its end node except the U-turn, none at a
    few dead ends."""
    rng = np.random.default_rng(seed)
    n = 6
    nodes = {(i, j): OFFSET + 35.0 * np.array([i, j]) + rng.uniform(-8.0, 8.0, 2) for i in range(n) for j in range(n)}
    edges = [(a, (a[0] + di, a[1] + dj)) for a in nodes for di, dj in ((1, 0), (0, 1)) if (a[0] + di, a[1] + dj) in nodes]
    pieces: dict[tuple, list[tuple[str, np.ndarray]]] = {}  # directed edge -> its lanes, in order
    for a, b in edges:
        for u, v in ((a, b), (b, a)):
            d = nodes[v] - nodes[u]
            right = np.array([d[1], -d[0]]) / np.hypot(*d) * 1.5
            mid = (nodes[u] + nodes[v]) / 2 + rng.uniform(-3.0, 3.0, 2)
            line = np.array([nodes[u], mid, nodes[v]]) + right
            cuts = np.sort(rng.uniform(0.05, 0.95, rng.integers(0, 4)))  # fractions of the edge
            ts = np.concatenate([[0.0], cuts, [1.0]])
            parts = []
            for k in range(len(ts) - 1):
                s = np.linspace(ts[k], ts[k + 1], 4)
                xy = np.stack([np.interp(s, [0.0, 0.5, 1.0], line[:, c]) for c in range(2)], -1)
                parts.append((f"{u}->{v}#{k}", xy))
            pieces[(u, v)] = parts
    lanes = []
    for (u, v), parts in pieces.items():
        for k, (lane_id, xy) in enumerate(parts):
            if k + 1 < len(parts):
                succ: tuple[str, ...] = (parts[k + 1][0],)
            elif rng.uniform() < 0.05:
                succ = ()  # a dead end
            else:
                succ = tuple(pieces[(v, w)][0][0] for (x, w) in pieces if x == v and w != u)
            lanes.append(Centerline(lane_id, xy, succ))
    return LaneMap(lanes)


def _drive(lm: LaneMap, agents: int, cycles: int, seed: int = 0):
    """(points [F, 2], headings [F, 2]) of agents driving along the lane graph, cycle by
    cycle: 0.5-3 m a cycle, a random successor at every lane end (a random lane again at a
    dead end), lateral noise on two of three agents, some headings unknown (zero)."""
    rng = np.random.default_rng(seed)
    lengths = lm.lane_lengths()
    lane = rng.integers(0, len(lm), agents)
    arc = rng.uniform(0.0, 1.0, agents) * lengths[lane]
    step = rng.uniform(*DRIVE_STEP_M, agents)
    noisy = (np.arange(agents) % 3 != 0)[:, None]
    for _ in range(cycles):
        tangent = lm.sample(lane, arc + 0.5) - lm.sample(lane, arc - 0.5)
        heads = tangent / np.maximum(np.sqrt((tangent * tangent).sum(-1, keepdims=True)), 1e-9)
        heads[::UNKNOWN_HEADING_EVERY] = 0.0
        yield lm.sample(lane, arc) + noisy * rng.normal(0.0, LATERAL_NOISE_M, (agents, 2)), heads
        arc = arc + step
        for i in np.flatnonzero(arc > lengths[lane]):
            while arc[i] > lengths[lane[i]]:
                nxt = lm.successors[lane[i]]
                if len(nxt) == 0:
                    lane[i], arc[i] = rng.integers(0, len(lm)), 0.0
                    break
                arc[i] -= lengths[lane[i]]
                lane[i] = int(nxt[rng.integers(0, len(nxt))])


def _assert_cached_equals_fresh(lm: LaneMap, cfg: CandidateConfig, agents: int, cycles: int,
                                cache: LaneGraphCache) -> int:
    """Drive ``agents`` for ``cycles`` cycles, the cached candidates equal to fresh ones at
    every cycle; returns the cache misses of the first cycle (when it was cold)."""
    cold_misses = 0
    for cycle, (points, heads) in enumerate(_drive(lm, agents, cycles)):
        fresh, fresh_mask = lane_candidates(lm, points, heads, cfg)
        paths, mask = lane_candidates(lm, points, heads, cfg, cache)
        assert np.array_equal(mask, fresh_mask), f"cycle {cycle}"
        assert np.array_equal(paths, fresh), f"cycle {cycle}"
        cold_misses = cold_misses or cache.misses
    return cold_misses


def test_network_has_branches_merges_and_dead_ends() -> None:
    lm = _network()
    assert lm.num_successors.max() >= 3 and lm.num_predecessors.max() >= 3  # junctions both ways
    assert (lm.num_successors == 0).any()
    assert lm.lane_lengths().min() < 5.0 and lm.lane_lengths().max() > 30.0


def test_cache_equals_fresh_search_while_agents_drive_through_junctions() -> None:
    lm = _network()
    cfg = SceneConfig().candidate_config()
    cache = LaneGraphCache()
    cold = _assert_cached_equals_fresh(lm, cfg, agents=96, cycles=60, cache=cache)
    assert cache.hits > 2 * cache.misses  # the searches are reused (short lanes, many junctions: often left)...
    assert cache.misses > 2 * cold  # ...and redone where an agent left a cell


def test_cache_equals_fresh_search_on_a_real_map_square(shared_data) -> None:
    hd_map = shared_data / "argoverse1" / "hd_map"
    if not hd_map.is_dir():
        pytest.skip(f"no Argoverse 1 HD map at {hd_map}")
    from eqdrive_ros.data.map_store import MapStore

    lanes = [c for c in MapStore(hd_map).centerlines("PIT")
             if np.abs(c.xy - REAL_SQUARE_CENTRE).max() < REAL_SQUARE_HALF_M]
    lm = LaneMap(lanes)
    assert len(lm) > 300
    cache = LaneGraphCache()
    cold = _assert_cached_equals_fresh(lm, SceneConfig().candidate_config(), agents=128, cycles=40, cache=cache)
    assert cache.hits > 4 * cache.misses and cache.misses > cold


def test_memo_is_reused_only_inside_its_cells() -> None:
    """A -> B -> {C, D} after P: the forward search from A flips where (50 - s0) + 30 = 79
    (s0 = 1: B alone reaches 79 m, or C and D are needed), the backward one where s0 = 20
    (P needed or not). Sweeping s0 across both edges, down to 1e-12 m off, every cached
    search equals a fresh one."""
    lanes = [Centerline("P", np.array([[-25.0, 0.0], [0.0, 0.0]]) + OFFSET),
             Centerline("A", np.array([[0.0, 0.0], [50.0, 0.0]]) + OFFSET),
             Centerline("B", np.array([[50.0, 0.0], [80.0, 0.0]]) + OFFSET),
             Centerline("C", np.array([[80.0, 0.0], [140.0, 0.0]]) + OFFSET),
             Centerline("D", np.array([[80.0, 0.0], [80.0, 60.0]]) + OFFSET)]
    lm = LaneMap(lanes)
    a = lm.lane_ids.index("A")
    lengths = lm.lane_lengths()
    cfg = SceneConfig().candidate_config()
    graph = LaneGraph.of(lm)
    before, after = (search_start_paths(graph, a, s, float(lengths[a]) - s, cfg) for s in (0.5, 1.5))
    assert before.count == 1 and after.count == 2  # the cell edge at s0 = 1 is real
    cache = LaneGraphCache()
    offsets = [-0.5, -1e-5, -1e-6, -1e-7, -1e-9, -1e-12, 0.0, 1e-12, 1e-9, 1e-7, 1e-6, 1e-5, 0.5]
    sweep = [edge + o for edge in (1.0, 20.0) for o in offsets]
    for s0 in sweep + sweep[::-1]:
        remaining = float(lengths[a]) - s0
        got = cache.start_paths(lm, cfg, [a], [s0], [remaining])[0]
        want = search_start_paths(graph, a, s0, remaining, cfg)
        for field in ("seq", "off", "sizes"):
            assert np.array_equal(getattr(got, field), getattr(want, field)), (s0, field)
        points = (OFFSET + [s0, 0.0])[None]
        fresh = lane_candidates(lm, points, EAST, cfg)
        cached = lane_candidates(lm, points, EAST, cfg, cache)
        assert all(np.array_equal(x, y) for x, y in zip(fresh, cached)), s0
    assert cache.hits > 0 and len(cache) <= 6  # 3 cells of s0 (< 1, 1..20, > 20), each found once or twice


def test_cache_keeps_each_lane_map_apart_and_drops_the_gone_and_the_oldest() -> None:
    cache = LaneGraphCache(max_maps=2)
    cfg = CFG
    point = (OFFSET + [40.0, 0.5])[None]
    old = _junction()
    paths, mask = lane_candidates(old, point, EAST, cfg, cache)
    assert mask[0].sum() == 2 and cache.bound_to(old) and len(cache) == 1
    new = _junction(a_successors=("C",))  # the same lane indices, A now only turns left
    assert not cache.bound_to(new)
    paths, mask = lane_candidates(new, point, EAST, cfg, cache)
    fresh, fresh_mask = lane_candidates(new, point, EAST, cfg)
    assert np.array_equal(mask, fresh_mask) and np.array_equal(paths, fresh) and mask[0].sum() == 1
    assert cache.bound_to(new) and cache.bound_to(old) and len(cache) == 2  # each map its own memos
    hits = cache.hits
    paths, mask = lane_candidates(old, point, EAST, cfg, cache)  # back to the first map: its memo answers
    assert cache.hits == hits + 1 and mask[0].sum() == 2
    shorter = CandidateConfig(count=6, num_points=100, behind_m=20.0, ahead_m=79.0, max_paths_per_start=1)
    paths, mask = lane_candidates(old, point, EAST, shorter, cache)  # another config: old's memos made again
    fresh, fresh_mask = lane_candidates(old, point, EAST, shorter)
    assert np.array_equal(mask, fresh_mask) and np.array_equal(paths, fresh)
    assert mask[0].sum() == 1  # one path a start lane: B only, where CFG's memo holds B and C
    paths, mask = lane_candidates(new, point, EAST, shorter, cache)
    assert len(cache) == 2 and cache.maps_held == 2
    del old
    gc.collect()
    lane_candidates(new, point, EAST, shorter, cache)  # the next search drops the map that is gone
    assert cache.maps_held == 1 and len(cache) == 1
    again = _junction()  # may reuse a freed map's id: the weak reference tells them apart
    assert not cache.bound_to(again)
    third = _junction(a_successors=("B",))
    for lane_map in (again, third):
        lane_candidates(lane_map, point, EAST, cfg, cache)
    assert cache.maps_held == 2 and not cache.bound_to(new)  # beyond max_maps the least recently used goes
    assert cache.bound_to(again) and cache.bound_to(third) and len(cache) == 2
    cache.clear()
    assert len(cache) == 0 and cache.maps_held == 0
    with pytest.raises(ValueError):
        LaneGraphCache(max_maps=0)


def test_cache_equals_fresh_search_with_scenes_alternating_between_maps() -> None:
    """Two networks in turn (scenes of two cities, as training reads them): every cached
    result equals a fresh one, and one cache finds exactly the memos that a cache per map
    would (none lost at a switch); a small bound holds across both maps."""
    maps = [_network(seed=0), _network(seed=3)]
    cfg = SceneConfig().candidate_config()
    shared, small, own = LaneGraphCache(), LaneGraphCache(max_entries=50), [LaneGraphCache(), LaneGraphCache()]
    drives = [list(_drive(lm, agents=24, cycles=8, seed=k)) for k, lm in enumerate(maps)]
    for cycle in range(8):
        for lm, drive, alone in zip(maps, drives, own):
            points, heads = drive[cycle]
            fresh, fresh_mask = lane_candidates(lm, points, heads, cfg)
            for cache in (shared, small, alone):
                paths, mask = lane_candidates(lm, points, heads, cfg, cache)
                assert np.array_equal(mask, fresh_mask) and np.array_equal(paths, fresh), cycle
            assert len(small) <= 50
    assert shared.maps_held == 2 and shared.hits > 0
    assert (shared.hits, shared.misses) == (sum(c.hits for c in own), sum(c.misses for c in own))
    assert small.hits < shared.hits  # the bound evicted


def test_cache_size_stays_bounded() -> None:
    lm = _network(seed=1)
    cfg = SceneConfig().candidate_config()
    small = LaneGraphCache(max_entries=10)
    sizes = []
    for points, heads in _drive(lm, agents=64, cycles=30, seed=1):
        paths, mask = lane_candidates(lm, points, heads, cfg, small)
        fresh, fresh_mask = lane_candidates(lm, points, heads, cfg)
        assert np.array_equal(mask, fresh_mask) and np.array_equal(paths, fresh)
        sizes.append(len(small))
    assert max(sizes) == 10  # full, never over
    with pytest.raises(ValueError):
        LaneGraphCache(max_entries=0)


def test_scene_builder_caches_by_default_and_can_run_uncached() -> None:
    lm = _network(seed=2)
    cached, plain = SceneBuilder(), SceneBuilder(cache_entries=None)
    assert cached.lane_cache is not None and plain.lane_cache is None
    for points, heads in _drive(lm, agents=32, cycles=10, seed=2):
        a, b = cached.lanes_for(lm, points, heads), plain.lanes_for(lm, points, heads)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert cached.lane_cache.hits > 0


# --- the vectorised pieces against plain references -----------------------------------------

def test_start_lanes_in_two_queries_equal_one_over_the_fallback_radius() -> None:
    """The close lanes first, the fallback radius only for the points left without one: the
    same start lanes (and arcs) as one query over the fallback radius, for agents on lanes,
    beside them, between roads and off the map, moving or not."""
    lm = _network()
    cfg = SceneConfig().candidate_config()
    rng = np.random.default_rng(5)
    for cycle, (points, heads) in enumerate(_drive(lm, agents=96, cycles=10, seed=2)):
        points = points + rng.normal(0.0, 1.0, points.shape) * rng.uniform(0.0, 12.0, (len(points), 1))
        got = start_lanes(lm, points, heads, cfg)
        hits = lm.nearest_many(points, cfg.query_lanes, cfg.fallback_radius_m)
        owner, lane, arc, has_close = _choose_start_lanes(lm, hits, heads, cfg)
        np.testing.assert_array_equal(got.owner, owner, err_msg=f"cycle {cycle}")
        np.testing.assert_array_equal(got.lane, lane)
        np.testing.assert_array_equal(got.arc, arc)
        assert has_close.any() and not has_close.all()  # both queries were needed


def test_lane_of_points_counts_like_the_full_comparison() -> None:
    """Which lane of its sequence each candidate point lies on, against counting u >= off
    over every lane: lanes starting exactly at a point (where rounding the division by the
    spacing would put the point on the wrong side) and anywhere between points."""
    rng = np.random.default_rng(0)
    n_c, n_k = 60, 100
    for spacing in (1.0, 0.7, 79.0 / 99.0):
        sizes = rng.integers(1, 6, n_c)
        row = np.repeat(np.arange(n_c), sizes)
        u = rng.uniform(-30.0, 10.0, n_c)[:, None] + spacing * np.arange(n_k)  # [C, K] as the candidates'
        at_point = u[row, rng.integers(0, n_k, len(row))]  # a lane starting exactly at a point
        between = u[row, 0] + rng.uniform(-10.0, 1.2 * n_k * spacing, len(row))
        off = np.where(rng.uniform(size=len(row)) < 0.5, at_point, between)
        off = np.concatenate([np.sort(o) for o in np.split(off, np.cumsum(sizes)[:-1])])  # ascending per candidate
        want = np.zeros((n_c, n_k), dtype=np.int64)
        for n in range(len(row)):
            want[row[n]] += u[row[n]] >= off[n]
        np.testing.assert_array_equal(_lane_of_points(u, row, off), want - 1, err_msg=f"spacing {spacing}")


def test_centred_candidates_are_the_map_frame_ones_minus_the_point_in_float32() -> None:
    lm = _network()
    cfg = SceneConfig().candidate_config()
    points, heads = next(_drive(lm, agents=64, cycles=1))
    paths, mask = lane_candidates(lm, points, heads, cfg)
    centred, centred_mask = lane_candidates(lm, points, heads, cfg, centred=True)
    np.testing.assert_array_equal(centred_mask, mask)
    assert centred.dtype == np.float32
    want = np.where(mask[:, :, None, None], paths - points[:, None, None, :], 0.0).astype(np.float32)
    np.testing.assert_array_equal(centred, want)
