"""Lane candidate paths: where an agent could drive, read off the lane graph.

For one agent at position p with heading u (unit, or 0 when it is not moving):

1. **Start lanes**: the lanes near p whose direction at p's projection is within
   ``max_heading_deg`` of u (any direction when u = 0), nearest first, at most
   ``start_lanes`` of those within ``start_radius_m``; when there is none, the nearest
   heading-compatible lane within ``fallback_radius_m``, else the nearest lane of any
   direction there.
2. **Paths**: from every start lane, every chain of successors that reaches ``ahead_m``
   past the projection (branching at junctions, depth-first, first successor first,
   at most ``max_paths_per_start``; a dead end ends a path early), extended
   ``behind_m`` back through first predecessors.
3. **Resampling**: each path is sampled at ``num_points`` uniformly spaced arc lengths
   from ``behind_m`` behind the projection to ``ahead_m`` ahead, so point
   ``round(behind_m / spacing)`` is the projection itself. Where the path ends sooner (the
   map stops, a dead end) it goes straight on along its end segment.
4. Paths that stay within ``duplicate_m`` of an earlier path of the same agent (at
   every 9th point) are dropped (two start lanes that meet, branches that part beyond
   the horizon); the first ``count`` remain, in the order above.

All choices use distances and angles only, so they rotate and translate with the scene.
The graph search is per start lane (a handful of lanes each); the geometry is one
vectorised pass over every candidate of every agent. A :class:`LaneGraphCache` memoises
the graph searches of a static lane map across cycles (with results identical to a fresh
search: see the class).
"""

from __future__ import annotations

import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from eqdrive_ros.core.lane_map import LaneHits, LaneMap

TANGENT_STEP_M = 0.5  # half-width of the finite difference giving a lane's direction
END_SLACK_M = 1e-6  # a projection this close to a lane end is "at" the end
DUPLICATE_PROBE_STRIDE = 9  # duplicates are judged on every 9th point (12 of 100, both ends)
# A memoised graph search is reused only this far inside the cells of its inputs (see
# LaneGraphCache): far above the rounding of the compared length sums (~1e-13 m).
CELL_MARGIN_M = 1e-6
DEFAULT_CACHE_ENTRIES = 4096  # memoised start-lane searches per LaneGraphCache (~1 KB each)
DEFAULT_CACHE_MAPS = 4  # lane maps whose memos a LaneGraphCache keeps apart (two cities, map updates)
MAX_CELLS_PER_LANE = 32  # memoised searches kept per start lane (the oldest go first)


@dataclass(frozen=True)
class CandidateConfig:
    """How lane candidate paths are chosen and sampled (see the module docstring)."""

    count: int = 10  # L: candidates per agent
    num_points: int = 100  # K
    behind_m: float = 20.0
    ahead_m: float = 79.0
    start_lanes: int = 2
    start_radius_m: float = 4.0
    fallback_radius_m: float = 20.0
    max_heading_deg: float = 60.0
    query_lanes: int = 12  # nearest lanes examined per agent
    max_paths_per_start: int = 8
    max_depth: int = 24  # lanes chained ahead of a start lane at most
    duplicate_m: float = 0.5

    def __post_init__(self) -> None:
        # the candidate points run forward along the path (lane_candidates relies on it)
        for name in ("behind_m", "ahead_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 m, got {getattr(self, name)}")
        if self.num_points < 1:
            raise ValueError(f"num_points must be >= 1, got {self.num_points}")


@dataclass(frozen=True)
class Cell:
    """An interval [lo, hi] of one input of a graph search within which every comparison
    the search made keeps its outcome: the search gives the same result anywhere inside."""

    lo: float = -math.inf
    hi: float = math.inf

    def holds(self, x: float, margin: float) -> bool:
        """``x`` lies at least ``margin`` inside the cell."""
        return self.lo + margin <= x <= self.hi - margin


@dataclass(frozen=True)
class LaneGraph:
    """The lane graph as the searches read it: per lane its successors and predecessors
    (lane indices, ascending) and its length. Either views of a LaneMap's arrays or the
    same values as Python lists (faster to walk: what a LaneGraphCache holds)."""

    successors: Sequence[Sequence[int]]  # [nL] each [n_succ]
    predecessors: Sequence[Sequence[int]]  # [nL] each [n_pred]
    lengths: Sequence[float]  # [nL] m

    @staticmethod
    def of(lane_map: LaneMap, as_lists: bool = False) -> "LaneGraph":
        """The graph of ``lane_map`` (``as_lists``: converted once, for many searches)."""
        if as_lists:
            return LaneGraph([x.tolist() for x in lane_map.successors], [x.tolist() for x in lane_map.predecessors],
                             lane_map.lane_lengths().tolist())
        return LaneGraph(lane_map.successors, lane_map.predecessors, lane_map.lane_lengths())


def _forward_chains(graph: LaneGraph, start: int, remaining: float, need: float, max_paths: int,
                    max_depth: int) -> tuple[list[list[int]], Cell]:
    """Successor chains after ``start`` (lane indices, start excluded) that cover ``need`` m
    given ``remaining`` m left on the start lane; depth-first, first successor first. Also
    the cell of ``remaining`` in which the chains stay the same: every popped chain compares
    covered = remaining + (its lanes' length) with ``need``, which flips at
    remaining = need - (its lanes' length); nothing else depends on ``remaining``."""
    successors, lengths = graph.successors, graph.lengths
    out: list[list[int]] = []
    lo, hi = -math.inf, math.inf
    stack: list[tuple[list[int], float, float]] = [([], remaining, 0.0)]  # (chain, covered, chain's length)
    while stack and len(out) < max_paths:
        chain, covered, run = stack.pop()
        last = chain[-1] if chain else start
        nxt = successors[last]
        edge = need - run
        reached = covered >= need
        if reached:
            if edge > lo:
                lo = edge
        elif edge < hi:
            hi = edge
        if reached or len(chain) >= max_depth or len(nxt) == 0:
            out.append(chain)
            continue
        seen = {start, *chain}
        options = [int(j) for j in nxt if int(j) not in seen]  # no loops
        if not options:
            out.append(chain)
            continue
        for j in reversed(options):  # pushed in reverse: the first successor is explored first
            length = float(lengths[j])
            stack.append((chain + [j], covered + length, run + length))
    return out, Cell(lo, hi)


def _backward_chain(graph: LaneGraph, start: int, covered: float, need: float,
                    max_depth: int) -> tuple[list[int], Cell]:
    """First-predecessor chain before ``start`` (nearest first) covering ``need`` m, given
    ``covered`` m (the projection's arc on ``start``); and the cell of ``covered`` in which
    the chain stays the same (each test covered + (chain's length) < need flips at
    covered = need - (chain's length))."""
    predecessors, lengths = graph.predecessors, graph.lengths
    chain: list[int] = []
    seen = {start}
    cur = start
    lo, hi = -math.inf, math.inf
    run = 0.0  # the chain's length
    while True:
        edge = need - run
        short = covered < need
        if short:
            if edge < hi:
                hi = edge
        elif edge > lo:
            lo = edge
        if not (short and len(chain) < max_depth):
            break
        preds = [int(j) for j in predecessors[cur] if int(j) not in seen]
        if not preds:
            break
        cur = preds[0]
        seen.add(cur)
        chain.append(cur)
        length = float(lengths[cur])
        covered += length
        run += length
    return chain, Cell(lo, hi)


@dataclass(frozen=True, eq=False)
class StartPaths:
    """The graph search from one start lane: its n candidate paths as lane sequences,
    concatenated. The same for every projection arc s0 on the lane in ``s0_cell`` (the
    backward chain) whose arc left on the lane lies in ``remaining_cell`` (the forward
    chains). Memoised and shared: the arrays are never written."""

    lane: int  # the start lane
    s0_cell: Cell
    remaining_cell: Cell
    seq: np.ndarray  # [N] int64 lane indices of candidate 0, then 1, ... (predecessors first)
    off: np.ndarray  # [N] float64 arc from the start lane's start to each lane's start
    sizes: np.ndarray  # [n] int64 lanes of each candidate (sum N)

    @property
    def count(self) -> int:
        """n: candidate paths from this start lane."""
        return len(self.sizes)


def search_start_paths(graph: LaneGraph, lane: int, s0: float, remaining: float, cfg: CandidateConfig) -> StartPaths:
    """The graph search from start lane ``lane`` for a projection at arc ``s0`` on it with
    ``remaining`` m left."""
    lengths = graph.lengths
    back, s0_cell = _backward_chain(graph, lane, s0, cfg.behind_m, cfg.max_depth)
    chains, remaining_cell = _forward_chains(graph, lane, remaining, cfg.ahead_m, cfg.max_paths_per_start,
                                             cfg.max_depth)
    back_offs, acc = [], 0.0
    for j in back:  # nearest predecessor first: negative offsets
        acc -= float(lengths[j])
        back_offs.append(acc)
    head_seq, head_off = back[::-1] + [lane], back_offs[::-1] + [0.0]
    seq: list[int] = []
    off: list[float] = []
    sizes: list[int] = []
    for chain in chains:
        o, acc = [], float(lengths[lane])
        for j in chain:
            o.append(acc)
            acc += float(lengths[j])
        seq += head_seq + chain
        off += head_off + o
        sizes.append(len(head_seq) + len(chain))
    return StartPaths(lane, s0_cell, remaining_cell, np.array(seq, dtype=np.int64), np.array(off, dtype=np.float64),
                      np.array(sizes, dtype=np.int64))


@dataclass(eq=False)
class _MapMemo:
    """The memos of one lane map (held through a weak reference) and candidate config."""

    lane_map: weakref.ref[LaneMap]
    cfg: CandidateConfig
    graph: LaneGraph  # the map's graph, as lists
    memo: OrderedDict[int, list[StartPaths]] = field(default_factory=OrderedDict)  # start lane -> cells, newest first
    ends: tuple[np.ndarray, np.ndarray] | None = None  # the map's end_directions()
    size: int = 0  # memos held

    def holds(self, lane_map: LaneMap) -> bool:
        return self.lane_map() is lane_map


class LaneGraphCache:
    """Memoised graph searches (:class:`StartPaths`) of up to ``max_maps`` lane maps.

    The lane map is static between map changes (a new LaneMap is built whenever a lane
    changes) and an agent moves a few metres per cycle, so the same start lanes come back
    cycle after cycle with nearby projections. A search's result is piecewise constant in
    the projection: a memo is reused only where both its inputs (s0, remaining) lie
    ``margin_m`` inside its cells (far above the rounding of the length sums compared), so
    the result is exactly the one a fresh search gives. Up to ``MAX_CELLS_PER_LANE`` cells
    are kept per start lane.

    Each lane map's memos are kept apart (by identity, through a weak reference) with the
    candidate config they were made for: another config drops that map's memos, a map that
    is gone (garbage) drops its own, and beyond ``max_maps`` maps the least recently used one
    goes. So scenes that alternate between cities (training, evaluation) keep each city's
    memos, and a node that receives a new map soon holds only that one. At most
    ``max_entries`` memos are held in all (the least recently used start lanes of the least
    recently used map go first), so a long-running node's memory stays flat.
    Thread-safe: one lock around each :meth:`start_paths` call.
    """

    def __init__(self, max_entries: int = DEFAULT_CACHE_ENTRIES, margin_m: float = CELL_MARGIN_M,
                 max_maps: int = DEFAULT_CACHE_MAPS) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        if max_maps < 1:
            raise ValueError(f"max_maps must be >= 1, got {max_maps}")
        self.max_entries = max_entries
        self.max_maps = max_maps
        self.margin_m = margin_m
        self._cells_per_lane = min(MAX_CELLS_PER_LANE, max_entries)
        self._lock = threading.Lock()
        self._maps: OrderedDict[int, _MapMemo] = OrderedDict()  # id(lane map) -> its memos, most recent last
        self._size = 0
        self.hits = 0  # lookups answered by a memo, since construction
        self.misses = 0  # lookups that searched

    def __len__(self) -> int:
        """Memoised searches held (all maps)."""
        return self._size

    @property
    def maps_held(self) -> int:
        """Lane maps whose memos are held (a map gone is dropped at the next search)."""
        return len(self._maps)

    def bound_to(self, lane_map: LaneMap) -> bool:
        """Memos of ``lane_map`` are held."""
        held = self._maps.get(id(lane_map))
        return held is not None and held.holds(lane_map)

    def clear(self) -> None:
        """Drop every memo of every map."""
        with self._lock:
            self._maps.clear()
            self._size = 0

    def _drop(self, key: int) -> None:
        self._size -= self._maps.pop(key).size

    def _bind(self, lane_map: LaneMap, cfg: CandidateConfig) -> _MapMemo:
        """The memos of ``lane_map`` for ``cfg`` (new ones if none), most recently used now."""
        for key in [k for k, m in self._maps.items() if m.lane_map() is None]:  # maps gone
            self._drop(key)
        key = id(lane_map)
        held = self._maps.get(key)
        if held is not None and held.holds(lane_map) and held.cfg == cfg:
            self._maps.move_to_end(key)
            return held
        if held is not None:  # another config, or a freed map's id reused
            self._drop(key)
        held = self._maps[key] = _MapMemo(weakref.ref(lane_map), cfg, LaneGraph.of(lane_map, as_lists=True))
        while len(self._maps) > self.max_maps:
            self._drop(next(iter(self._maps)))
        return held

    def end_directions(self, lane_map: LaneMap) -> tuple[np.ndarray, np.ndarray]:
        """``lane_map.end_directions()`` ([nL, 2], [nL, 2]), computed once per map held."""
        with self._lock:
            held = self._maps.get(id(lane_map))
            if held is None or not held.holds(lane_map):
                return lane_map.end_directions()
            if held.ends is None:
                ends = lane_map.end_directions()
                for d in ends:  # shared: never written
                    d.flags.writeable = False
                held.ends = ends
            return held.ends

    def start_paths(self, lane_map: LaneMap, cfg: CandidateConfig, lanes: Sequence[int], s0: Sequence[float],
                    remaining: Sequence[float]) -> list[StartPaths]:
        """The search of every start (``lanes`` [S], ``s0`` [S], ``remaining`` [S]): a memo
        valid there, else a fresh search (memoised)."""
        margin = self.margin_m
        out: list[StartPaths] = []
        with self._lock:
            held = self._bind(lane_map, cfg)
            memo, graph = held.memo, held.graph
            hits = 0
            for lane, a, r in zip(lanes, s0, remaining):
                found = None
                cells = memo.get(lane)
                if cells is not None:
                    memo.move_to_end(lane)
                    for entry in cells:
                        if entry.s0_cell.holds(a, margin) and entry.remaining_cell.holds(r, margin):
                            found = entry
                            break
                if found is None:
                    found = search_start_paths(graph, lane, a, r, cfg)
                    self._store(held, found)
                else:
                    hits += 1
                out.append(found)
            self.hits += hits
            self.misses += len(out) - hits
        return out

    def _store(self, held: _MapMemo, entry: StartPaths) -> None:
        old = held.memo.pop(entry.lane, [])
        # a search within margin_m of its cell's edge (not reusable there) may find that cell again
        cells = [entry] + [e for e in old if (e.s0_cell, e.remaining_cell) != (entry.s0_cell, entry.remaining_cell)]
        held.memo[entry.lane] = cells  # the most recently used lane
        grown = len(cells) - len(old)
        if len(cells) > self._cells_per_lane:
            cells.pop()
            grown -= 1
        held.size += grown
        self._size += grown
        while self._size > self.max_entries:  # never the lane just stored: it holds <= max_entries
            victim = next(m for m in self._maps.values() if m.memo and not (m is held and len(m.memo) == 1))
            _, dropped = victim.memo.popitem(last=False)
            victim.size -= len(dropped)
            self._size -= len(dropped)


@dataclass(frozen=True)
class StartLanes:
    """The start lanes of F points, flattened: point by point (ascending), best first."""

    owner: np.ndarray  # [S] int64 point index, ascending
    lane: np.ndarray  # [S] int64 lane index
    arc: np.ndarray  # [S] float64 arc length of the point's projection on the lane


def start_lanes(lane_map: LaneMap, points: np.ndarray, headings: np.ndarray, cfg: CandidateConfig) -> StartLanes:
    """Start lanes and the projection arc on each of ``points`` [F, 2] travelling along
    ``headings`` [F, 2] (see the module docstring), vectorised over the points.

    Two queries, the same result as one over ``fallback_radius_m``: the lanes within
    ``start_radius_m`` first (a few per agent, where the fallback radius holds dozens), then
    the fallback radius only for the points left without a close start lane. A point's close
    start lanes are ranked among the lanes nearer than them only, so the first query already
    ranks them as the full one does (the same nearest segment, distance and arc per lane)."""
    near_radius = min(cfg.start_radius_m, cfg.fallback_radius_m)
    hits = lane_map.nearest_many(points, cfg.query_lanes, near_radius)  # [F, Q]
    owner, lane, arc, has_close = _choose_start_lanes(lane_map, hits, headings, cfg)
    far = np.flatnonzero(~has_close)  # [F'] no close start lane: the fallback radius decides
    if far.size == 0 or near_radius >= cfg.fallback_radius_m:
        return StartLanes(owner, lane, arc)
    keep = has_close[owner]
    far_hits = lane_map.nearest_many(points[far], cfg.query_lanes, cfg.fallback_radius_m)  # [F', Q]
    far_owner, far_lane, far_arc, _ = _choose_start_lanes(lane_map, far_hits, headings[far], cfg)
    owner = np.concatenate([owner[keep], far[far_owner]])
    order = np.argsort(owner, kind="stable")  # point by point again, each point's own order kept
    return StartLanes(owner[order], np.concatenate([lane[keep], far_lane])[order],
                      np.concatenate([arc[keep], far_arc])[order])


def _choose_start_lanes(lane_map: LaneMap, hits: LaneHits, headings: np.ndarray,
                        cfg: CandidateConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The start lanes among ``hits`` [F, Q] (nearest first) of points travelling along
    ``headings`` [F, 2]: (owner [S] ascending, lane [S], arc [S], has_close [F]: the point has
    a start lane within ``start_radius_m``)."""
    mask = hits.mask
    lane = np.where(mask, hits.lane, 0)
    rows, cols = np.nonzero(mask)  # [H] the slots holding a lane
    tangent = (lane_map.sample(lane[rows, cols], hits.arc[rows, cols] + TANGENT_STEP_M)
               - lane_map.sample(lane[rows, cols], hits.arc[rows, cols] - TANGENT_STEP_M))  # [H, 2]
    norm = np.sqrt((tangent * tangent).sum(-1))
    cos = np.zeros(mask.shape)  # [F, Q] (0 where no lane: masked below)
    cos[rows, cols] = (tangent * headings[rows]).sum(-1) / np.maximum(norm, 1e-9)
    moving = (headings * headings).sum(-1) > 0.5  # [F] a unit heading is known
    compat = mask & (~moving[:, None] | (cos >= math.cos(math.radians(cfg.max_heading_deg))))
    # a projection pinned to a lane's start (end) while the lane has a predecessor
    # (successor) belongs to that neighbour lane: the same path, found from there
    pinned = ((hits.arc <= END_SLACK_M) & (lane_map.num_predecessors[lane] > 0)) | \
             ((hits.arc >= lane_map.lane_lengths()[lane] - END_SLACK_M) & (lane_map.num_successors[lane] > 0))
    mask = mask & ~pinned
    compat &= ~pinned
    close = compat & (hits.distance <= cfg.start_radius_m)
    # per point: the first start_lanes close ones; else the first compatible one; else the first
    has_close = close.any(axis=1)  # [F]
    pool = np.where(has_close[:, None], close, np.where(compat.any(axis=1)[:, None], compat, mask))  # [F, Q]
    take = np.where(has_close, cfg.start_lanes, 1)  # [F] taken from the pool
    owner, col = np.nonzero(pool & (np.cumsum(pool, axis=1) <= take[:, None]))  # row-major: [S] each
    return owner.astype(np.int64), hits.lane[owner, col], hits.arc[owner, col], has_close


def lane_candidates(lane_map: LaneMap | None, points: np.ndarray, headings: np.ndarray,
                    cfg: CandidateConfig, cache: LaneGraphCache | None = None,
                    centred: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Candidate paths of F agents: ([F, L, K, 2] float64 map frame — float32 centred with
    ``centred`` —, [F, L] bool mask).

    ``points`` [F, 2] float64 map frame; ``headings`` [F, 2] unit direction of travel, or
    zero rows for agents whose direction is unknown (standing still). ``cache``: memoised
    graph searches of this lane map (the result is identical); None searches from scratch.
    ``centred``: each agent's paths relative to its point, subtracted in float64, returned
    as float32 (what the model reads); 0 where masked either way. (Equal in value to the
    map-frame paths minus the point; a -0.0 coordinate of a map may stay -0.0.)
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    headings = np.asarray(headings, dtype=np.float64).reshape(-1, 2)
    n_f, L, K = len(points), cfg.count, cfg.num_points
    out = np.zeros((n_f, L, K, 2), dtype=np.float32 if centred else np.float64)
    mask = np.zeros((n_f, L), dtype=bool)
    if lane_map is None or len(lane_map) == 0 or n_f == 0 or L == 0:
        return out, mask
    lengths = lane_map.lane_lengths()
    starts = start_lanes(lane_map, points, headings, cfg)  # [S]
    # 1. graph search per start lane: every candidate as (agent, lane sequence, offset of each lane)
    lanes, s0 = starts.lane.tolist(), starts.arc.tolist()
    remaining = (lengths[starts.lane] - starts.arc).tolist()  # [S] m left on the start lane
    if cache is None:
        graph = LaneGraph.of(lane_map)
        found = [search_start_paths(graph, li, a, r, cfg) for li, a, r in zip(lanes, s0, remaining)]
    else:
        found = cache.start_paths(lane_map, cfg, lanes, s0, remaining)
    per_start = np.array([p.count for p in found], dtype=np.int64)  # [S]
    if per_start.sum() == 0:
        return out, mask
    n_lanes = np.concatenate([p.sizes for p in found])  # [C] lanes of each candidate
    flat_seq = np.concatenate([p.seq for p in found])  # [N]
    flat_off = np.concatenate([p.off for p in found])  # [N]
    owner_arr = np.repeat(starts.owner, per_start)  # [C] ascending
    anchor = np.repeat(starts.arc, per_start)  # [C] arc of the projection from the start lane's start
    # 2. sample every candidate at K arc lengths in one pass
    n_c, depth = len(n_lanes), int(n_lanes.max())
    ends = np.cumsum(n_lanes)  # [C]
    row = np.repeat(np.arange(n_c), n_lanes)  # [N] candidate of each flat entry
    col = np.arange(len(flat_seq)) - np.repeat(ends - n_lanes, n_lanes)  # [N] its place in the sequence
    seq_arr = np.repeat(flat_seq[ends - 1][:, None], depth, axis=1)  # [C, P] lane indices (padded: repeat last)
    seq_arr[row, col] = flat_seq
    off_arr = np.full((n_c, depth), np.inf)  # [C, P] offset of each lane (padded: inf)
    off_arr[row, col] = flat_off
    spacing = (cfg.behind_m + cfg.ahead_m) / max(K - 1, 1)
    u = anchor[:, None] - cfg.behind_m + spacing * np.arange(K)  # [C, K] arc from start lane start
    j = _lane_of_points(u, row, flat_off)  # [C, K] which lane of the sequence
    j = np.clip(j, 0, n_lanes[:, None] - 1)
    lane_k = np.take_along_axis(seq_arr, j, axis=1)  # [C, K]
    local = u - np.take_along_axis(off_arr, j, axis=1)  # [C, K] arc on that lane (clamped by sample)
    paths = lane_map.sample(lane_k, local)  # [C, K, 2]
    # beyond a path's ends (the map stops, or a dead end): straight on along the end segment
    first_dir, last_dir = lane_map.end_directions() if cache is None else cache.end_directions(lane_map)
    first_lane, last_lane = seq_arr[:, 0], seq_arr[np.arange(n_c), n_lanes - 1]
    before = np.minimum(u - off_arr[:, :1], 0.0)  # [C, K] <= 0
    path_end = off_arr[np.arange(n_c), n_lanes - 1] + lengths[last_lane]  # [C]
    after = np.maximum(u - path_end[:, None], 0.0)  # [C, K] >= 0
    beyond = np.flatnonzero((before[:, 0] < 0.0) | (after[:, -1] > 0.0))  # [C'] the others stay on their lanes
    paths[beyond] += (before[beyond, :, None] * first_dir[first_lane[beyond]][:, None, :]
                      + after[beyond, :, None] * last_dir[last_lane[beyond]][:, None, :])
    # 3. drop every candidate within duplicate_m (at every checked point) of an earlier one
    # of the same agent, then keep each agent's first L: vectorised over the sorted owners
    probe = paths[:, ::DUPLICATE_PROBE_STRIDE]  # [C, K', 2]
    dup = np.zeros(n_c, dtype=bool)
    for k in range(1, n_c):
        same = owner_arr[k:] == owner_arr[:-k]  # [C - k] pairs (c - k, c) of one agent
        if not same.any():
            break  # owners are sorted: no agent has more than k candidates
        d = probe[k:] - probe[:-k]
        close = (d * d).sum(-1).max(-1) <= cfg.duplicate_m ** 2  # [C - k]
        dup[k:] |= same & close
    keep = ~dup
    rank = np.cumsum(keep) - 1  # [C] rank among kept, made per agent below
    first = np.searchsorted(owner_arr, owner_arr, side="left")  # [C] first candidate of its agent
    rank = rank - np.concatenate([[0], np.cumsum(keep)])[first]
    keep &= rank < L
    kept = paths[keep]  # [C'', K, 2]
    if centred:
        kept -= points[owner_arr[keep]][:, None, :]
    out[owner_arr[keep], rank[keep]] = kept
    mask[owner_arr[keep], rank[keep]] = True
    return out, mask


def _lane_of_points(u: np.ndarray, row: np.ndarray, off: np.ndarray) -> np.ndarray:
    """For every point of every candidate (arc ``u`` [C, K], non-decreasing along K), how
    many of its candidate's lanes start at or before it, minus one: [C, K] int64. The lanes
    are given flat (lane n belongs to candidate ``row[n]`` and starts at arc ``off[n]``).

    The same as counting ``u[c, k] >= off[n]`` over every (k, n) of a candidate, without the
    [C, K, lanes] comparison: each lane's first point k_n is found from the spacing, put
    right by the exact comparison with its neighbours, and the counts accumulated along K."""
    n_c, n_k = u.shape
    if n_c == 0 or n_k == 0:
        return np.zeros((n_c, n_k), dtype=np.int64)
    u0 = u[row, 0]  # [N]
    step = (u[row, -1] - u0) / max(n_k - 1, 1)  # [N] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        guess = np.ceil((off - u0) / step)
    first = np.clip(np.nan_to_num(guess, nan=0.0, posinf=n_k, neginf=0.0), 0, n_k).astype(np.int64)  # [N]
    while True:  # the first k with u[k] >= off: one step at most either way after the rounding
        lower = (first > 0) & (u[row, np.maximum(first - 1, 0)] >= off)
        higher = (first < n_k) & (u[row, np.minimum(first, n_k - 1)] < off)
        if not (lower.any() or higher.any()):
            break
        first = first - lower + higher
    counts = np.bincount(row * (n_k + 1) + first, minlength=n_c * (n_k + 1)).reshape(n_c, n_k + 1)
    return np.cumsum(counts[:, :n_k], axis=1) - 1


def travel_headings(xy: np.ndarray, valid: np.ndarray, window: int, moving_m: float) -> np.ndarray:
    """Unit direction of travel [F, 2] from each track's displacement over its last
    ``window`` steps (xy [F, T, 2], valid [F, T]) or, where that is shorter than
    ``moving_m`` (stopping, waiting at a light), over its whole history; zero where even
    that is shorter (parked: any direction)."""
    recent = _displacement_heading(xy, valid, window, moving_m)
    whole = _displacement_heading(xy, valid, valid.shape[1], moving_m)
    known = (recent * recent).sum(-1) > 0.5
    return np.where(known[:, None], recent, whole)


def _displacement_heading(xy: np.ndarray, valid: np.ndarray, window: int, moving_m: float) -> np.ndarray:
    n, T = valid.shape
    steps = np.arange(T)
    last = np.where(valid, steps, -1).max(1)  # [F]
    early = np.where(valid & (steps >= (last - window)[:, None]), steps, T).min(1)
    rows = np.arange(n)
    ok = last >= 0
    last_c, early_c = np.maximum(last, 0), np.minimum(early, np.maximum(last, 0))
    d = np.where(ok[:, None], xy[rows, last_c] - xy[rows, early_c], 0.0)  # [F, 2]
    length = np.sqrt((d * d).sum(-1))
    return np.where((length >= moving_m)[:, None], d / np.maximum(length, 1e-9)[:, None], 0.0)
