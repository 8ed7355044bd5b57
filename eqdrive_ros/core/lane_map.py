"""LaneMap: a spatial index over lane centerlines, answering "the L nearest lanes".

Polylines are kept in float64 in the map frame. Each is densified so that no segment is
longer than ``max_spacing``; a KD-tree over all points gives candidate segments near a
query point, and the exact point-to-segment distance ranks the lanes. For every lane
found, the query also returns the arc length of the closest point on it, which the scene
builder uses to clip a window of the lane around the agent (an SE(2)-invariant choice).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from eqdrive_ros.data.records import Centerline
from eqdrive_ros.geometry import arc_lengths, densify_many

DEFAULT_MAX_SPACING_M = 2.0
DEFAULT_SUCCESSOR_TOLERANCE_M = 0.05  # a lane starting this close to a lane's end continues it
MIN_SUCCESSOR_COS = -0.5  # ... unless it turns back by more than 120 degrees (derived topology only)
MIN_LANE_POINTS = 2
PRUNE_SLACK_M = 1e-6  # rounding margin of the exact candidate pruning in nearest_many


@dataclass(frozen=True)
class LaneHit:
    """One lane near a query point."""

    lane: int  # index into LaneMap.lanes
    distance: float  # metres from the query point to the polyline
    arc: float  # arc length (m) along the lane of the closest point


def clean_polyline(xy: np.ndarray) -> np.ndarray | None:
    """Drop non-finite and consecutive duplicate points; None if < 2 points remain."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(axis=1)]
    if len(xy) < MIN_LANE_POINTS:
        return None
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.any(np.diff(xy, axis=0) != 0.0, axis=1)
    xy = xy[keep]
    return xy if len(xy) >= MIN_LANE_POINTS else None


@dataclass(frozen=True)
class LaneHits:
    """The nearest lanes of F query points, best first; padded slots have lane = -1."""

    lane: np.ndarray  # [F, count] int64 index into LaneMap.lanes, -1 = no lane
    distance: np.ndarray  # [F, count] float64 metres (inf where padded)
    arc: np.ndarray  # [F, count] float64 arc length of the closest point (0 where padded)

    @property
    def mask(self) -> np.ndarray:
        """[F, count] bool: slot holds a lane."""
        return self.lane >= 0


class LaneMap:
    """Immutable index over a set of centerlines (build a new one when the map changes).

    All lanes live in flat arrays (points, per-point arc length) so that queries for many
    agents and windows of many lanes are single vectorised passes.
    """

    def __init__(self, centerlines: Sequence[Centerline], max_spacing: float = DEFAULT_MAX_SPACING_M,
                 successor_tolerance: float = DEFAULT_SUCCESSOR_TOLERANCE_M):
        self.lane_ids: list[str] = []
        self.lanes: list[np.ndarray] = []  # each [m, 2] float64, densified
        self.arcs: list[np.ndarray] = []  # each [m] cumulative arc length
        cleaned = []
        given: list[tuple[str, ...] | None] = []
        for cl in centerlines:
            xy = clean_polyline(cl.xy)
            if xy is not None:
                self.lane_ids.append(cl.lane_id)
                cleaned.append(xy)
                given.append(cl.successors)
        self.lanes = densify_many(cleaned, max_spacing)  # one vectorised pass over all lanes
        self.arcs = [arc_lengths(xy) for xy in self.lanes]
        self.max_spacing = max_spacing
        self.successor_tolerance = successor_tolerance
        self._tree = None
        # lane graph: successors[i] / predecessors[i] are int64 lane indices (ascending)
        self.successors, self.predecessors = lane_graph(self.lanes, self.lane_ids, given, successor_tolerance)
        self.num_successors = np.array([len(x) for x in self.successors], dtype=np.int64)  # [nL]
        self.num_predecessors = np.array([len(x) for x in self.predecessors], dtype=np.int64)  # [nL]
        if not self.lanes:
            return
        sizes = np.array([len(x) for x in self.lanes])  # [nL]
        self._points = np.vstack(self.lanes)  # [P, 2]
        self._x, self._y = self._points[:, 0].copy(), self._points[:, 1].copy()  # [P] each
        self._arc = np.concatenate(self.arcs)  # [P] arc length along its own lane
        self._lane_of = np.repeat(np.arange(len(self.lanes)), sizes)  # [P]
        self._lane_start = np.cumsum(sizes) - sizes  # [nL] first point index of each lane
        self._lane_end = self._lane_start + sizes - 1  # [nL] last point index
        self._lane_length = self._arc[self._lane_end]  # [nL]
        # Arc lengths made strictly increasing across lanes, for one searchsorted over all.
        shift = np.cumsum(self._lane_length + 1.0) - (self._lane_length + 1.0)  # [nL]
        self._arc_global = self._arc + shift[self._lane_of]  # [P]
        self._lane_shift = shift
        is_last = np.zeros(len(self._points), dtype=bool)  # the last point of a lane starts no segment
        is_last[self._lane_end] = True
        self._is_last = is_last
        self._start_of = np.repeat(self._lane_start, sizes)  # [P] first point index of its lane
        self._tree = cKDTree(self._points)

    def __len__(self) -> int:
        return len(self.lanes)

    def lanes_near(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Indices (ascending) of the lanes with a (densified) point within ``radius`` m of
        any of ``points`` [P, 2]; radius r + max_spacing covers every lane within r."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self._tree is None or len(points) == 0:
            return np.zeros(0, dtype=np.int64)
        lo, hi = points.min(axis=0) - radius, points.max(axis=0) + radius
        cand = np.flatnonzero(((self._points >= lo) & (self._points <= hi)).all(axis=1))  # in the box
        if cand.size == 0:
            return np.zeros(0, dtype=np.int64)
        dist, _ = cKDTree(points).query(self._points[cand], k=1, distance_upper_bound=radius)
        return np.unique(self._lane_of[cand[dist <= radius]])

    def nearest_many(self, points: np.ndarray, count: int, radius: float) -> LaneHits:
        """The ``count`` lanes nearest to each of ``points`` ([F, 2], map frame) within
        ``radius`` m, by exact point-to-segment distance; ties by lane index."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n_query = len(points)
        lane_out = np.full((n_query, max(count, 0)), -1, dtype=np.int64)
        dist_out = np.full(lane_out.shape, np.inf)
        arc_out = np.zeros(lane_out.shape)
        if self._tree is None or count <= 0 or n_query == 0:
            return LaneHits(lane_out, dist_out, arc_out)
        # A point of the polyline lies within max_spacing/2 of any closer segment point, so
        # every lane within ``radius`` has a (densified) vertex within radius + max_spacing.
        pairs = cKDTree(points).sparse_distance_matrix(self._tree, radius + self.max_spacing, output_type="ndarray")
        if len(pairs) == 0:
            return LaneHits(lane_out, dist_out, arc_out)
        query, idx, vdist = pairs["i"], pairs["j"], pairs["v"]  # [C] (query, vertex, distance), unordered
        nearby = np.flatnonzero(np.bincount(self._lane_of[idx], minlength=len(self.lanes)))  # [nN] ascending
        local = np.zeros(len(self.lanes), dtype=np.int64)
        local[nearby] = np.arange(len(nearby))
        # Prune exactly: the closest segment of a lane (at distance d <= the lane's nearest
        # vertex distance dv) has an endpoint within d + spacing/2, so only vertices within
        # dv + spacing/2 can start or end it.
        key = query * len(nearby) + local[self._lane_of[idx]]  # [C] (query, nearby lane)
        vbest = np.full(n_query * len(nearby), np.inf)
        np.minimum.at(vbest, key, vdist)
        keep = vdist <= vbest[key] + self.max_spacing / 2 + PRUNE_SLACK_M
        idx, query = idx[keep], query[keep]
        # Candidate segments: those starting at a candidate point and those ending there.
        starts_a, starts_b = ~self._is_last[idx], idx > self._start_of[idx]
        seg = np.concatenate([idx[starts_a], idx[starts_b] - 1])  # [S] segment start points
        query = np.concatenate([query[starts_a], query[starts_b]])  # [S]
        p = points[query]  # [S, 2]
        a = self._points[seg]
        ab = self._points[seg + 1] - a
        denom = np.maximum((ab * ab).sum(-1), 1e-12)
        u = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)  # [S]
        diff = a + ab * u[:, None] - p
        dist = np.sqrt((diff * diff).sum(-1))  # [S]
        lane = self._lane_of[seg]
        # Best segment per (query, lane) by scatter-min into a dense [F, nearby lanes] table
        # (no sort of the candidates): the smallest distance, ties to the lowest segment.
        key = query * len(nearby) + local[lane]  # [S]
        best = np.full(n_query * len(nearby), np.inf)
        np.minimum.at(best, key, dist)
        winner = dist == best[key]
        best_seg = np.full(best.shape, np.iinfo(np.int64).max)
        np.minimum.at(best_seg, key[winner], seg[winner])
        best = best.reshape(n_query, len(nearby))  # [F, nN]
        # Rank per query by (distance, lane): a stable sort keeps lane order on ties.
        take = min(count, len(nearby))
        order = np.argsort(best, axis=1, kind="stable")[:, :take]  # [F, take]
        dist_top = np.take_along_axis(best, order, axis=1)
        found = dist_top <= radius
        rows = np.broadcast_to(np.arange(n_query)[:, None], order.shape)[found]
        seg_top = best_seg.reshape(n_query, len(nearby))[rows, order[found]]  # [N]
        a = self._points[seg_top]
        ab = self._points[seg_top + 1] - a
        denom = np.maximum((ab * ab).sum(-1), 1e-12)
        u = np.clip(((points[rows] - a) * ab).sum(-1) / denom, 0.0, 1.0)
        lane_out[:, :take][found] = nearby[order[found]]
        dist_out[:, :take][found] = dist_top[found]
        arc_out[:, :take][found] = self._arc[seg_top] + u * (self._arc[seg_top + 1] - self._arc[seg_top])
        return LaneHits(lane_out, dist_out, arc_out)

    def nearest(self, point: np.ndarray, count: int, radius: float) -> list[LaneHit]:
        """The ``count`` lanes nearest to one ``point`` ([2]) within ``radius`` m, best first."""
        hits = self.nearest_many(np.asarray(point, dtype=np.float64)[None], count, radius)
        return [LaneHit(int(li), float(d), float(s))
                for li, d, s in zip(hits.lane[0], hits.distance[0], hits.arc[0]) if li >= 0]

    def lane_lengths(self) -> np.ndarray:
        """[nL] float64 arc length of every lane."""
        return self._lane_length if self.lanes else np.zeros(0)

    def end_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions of every lane's first and last segment: ([nL, 2], [nL, 2])."""
        if not self.lanes:
            return np.zeros((0, 2)), np.zeros((0, 2))
        first = self._points[self._lane_start + 1] - self._points[self._lane_start]
        last = self._points[self._lane_end] - self._points[self._lane_end - 1]
        unit = [d / np.maximum(np.sqrt((d * d).sum(-1, keepdims=True)), 1e-12) for d in (first, last)]
        return unit[0], unit[1]

    def sample(self, lane: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Points at arc lengths ``s`` along lanes ``lane`` (same shape [...]; clamped to each
        lane's ends) -> [..., 2] float64, in one vectorised pass over all lanes."""
        lane = np.asarray(lane, dtype=np.int64)
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self._lane_length[lane])
        # Segment j of the lane with arc[j] <= s < arc[j + 1] (the last segment at its end).
        j = np.searchsorted(self._arc_global, s + self._lane_shift[lane], side="right") - 1
        j = np.clip(j, self._lane_start[lane], self._lane_end[lane] - 1)
        s0 = self._arc[j]
        t = (s - s0) / (self._arc[j + 1] - s0)  # position within the segment
        out = np.empty(s.shape + (2,))
        for axis, coord in enumerate((self._x, self._y)):  # 1-D gathers are much faster than 2-D
            c0 = coord[j]
            out[..., axis] = c0 + t * (coord[j + 1] - c0)
        return out

    def windows(self, lane: np.ndarray, arc_from: np.ndarray, arc_to: np.ndarray, num_points: int) -> np.ndarray:
        """Resample lanes between arc lengths (clipped to each lane): [N] each -> [N, num_points, 2].

        Point k of window n lies at arc length lo + (hi - lo)·k/(num_points - 1), clamped to
        the lane (a window beyond an end collapses onto it).
        """
        lane = np.asarray(lane, dtype=np.int64).reshape(-1)
        if lane.size == 0:
            return np.zeros((0, num_points, 2))
        lo = np.maximum(np.asarray(arc_from, dtype=np.float64).reshape(-1), 0.0)  # [N]
        hi = np.minimum(np.asarray(arc_to, dtype=np.float64).reshape(-1), self._lane_length[lane])
        frac = np.linspace(0.0, 1.0, num_points)  # [K]
        length = self._lane_length[lane][:, None]  # [N, 1]
        s = np.clip(lo[:, None] + (hi - lo)[:, None] * frac, 0.0, length)  # [N, K] arc along the lane
        return self.sample(np.broadcast_to(lane[:, None], s.shape), s)  # [N, K, 2]

    def window(self, lane: int, arc_from: float, arc_to: float, num_points: int) -> np.ndarray:
        """Resample one lane between two arc lengths (clipped to the lane) to [num_points, 2]."""
        return self.windows(np.array([lane]), np.array([arc_from]), np.array([arc_to]), num_points)[0]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.sqrt(v @ v)), 1e-12)


def lane_graph(lanes: Sequence[np.ndarray], lane_ids: Sequence[str], given: Sequence[tuple[str, ...] | None],
               tolerance: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Successor and predecessor lane indices of every lane: ([nL] arrays, [nL] arrays).

    A lane's successors are the ones its map lists (``given[i]``, lane ids; ids not in
    the map are ignored) or, where the map gives none (``None``: GeoJSON centerlines, the
    navmap, ROS line strips), every other lane whose FIRST point lies within
    ``tolerance`` m of its LAST point (98 % of Argoverse 1 lane ends coincide exactly)
    and whose first segment does not turn back by more than 120 degrees from its last one
    (coincident ends of opposite lanes at a road's end are U-turns, not continuations).
    """
    n = len(lanes)
    succ: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * n
    if n == 0:
        return succ, []
    firsts = np.array([xy[0] for xy in lanes])  # [nL, 2]
    lasts = np.array([xy[-1] for xy in lanes])  # [nL, 2]
    derive = [i for i in range(n) if given[i] is None]
    if derive:
        near = cKDTree(firsts).query_ball_point(lasts[derive], r=tolerance)
        first_dir = np.array([_unit(xy[1] - xy[0]) for xy in lanes])  # [nL, 2]
        last_dir = np.array([_unit(xy[-1] - xy[-2]) for xy in lanes])
        for i, hits in zip(derive, near):
            # a lane starting where this one ends but pointing back (the other direction of
            # a road's end, a U-turn) is no continuation
            succ[i] = np.array(sorted(j for j in hits if j != i and last_dir[i] @ first_dir[j] >= MIN_SUCCESSOR_COS),
                               dtype=np.int64)
    if len(derive) < n:
        index: dict[str, int] = {}
        for i, lane_id in enumerate(lane_ids):
            index.setdefault(lane_id, i)
        for i in range(n):
            ids = given[i]
            if ids is not None:
                succ[i] = np.array(sorted({index[x] for x in ids if x in index} - {i}), dtype=np.int64)
    pred_lists: list[list[int]] = [[] for _ in range(n)]
    for i in range(n):
        for j in succ[i]:
            pred_lists[int(j)].append(i)
    pred = [np.array(p, dtype=np.int64) for p in pred_lists]
    return succ, pred
