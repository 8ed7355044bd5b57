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
from eqdrive_ros.geometry import arc_lengths, densify, points_at

DEFAULT_MAX_SPACING_M = 2.0
MIN_LANE_POINTS = 2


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


class LaneMap:
    """Immutable index over a set of centerlines (build a new one when the map changes)."""

    def __init__(self, centerlines: Sequence[Centerline], max_spacing: float = DEFAULT_MAX_SPACING_M):
        self.lane_ids: list[str] = []
        self.lanes: list[np.ndarray] = []  # each [m, 2] float64, densified
        self.arcs: list[np.ndarray] = []  # each [m] cumulative arc length
        for cl in centerlines:
            xy = clean_polyline(cl.xy)
            if xy is None:
                continue
            xy = densify(xy, max_spacing)
            self.lane_ids.append(cl.lane_id)
            self.lanes.append(xy)
            self.arcs.append(arc_lengths(xy))
        self.max_spacing = max_spacing
        if self.lanes:
            sizes = np.array([len(x) for x in self.lanes])
            self._points = np.vstack(self.lanes)  # [P, 2]
            self._lane_of = np.repeat(np.arange(len(self.lanes)), sizes)  # [P]
            starts = np.cumsum(sizes) - sizes
            # Index of the segment's start point; the last point of a lane starts none.
            is_last = np.zeros(len(self._points), dtype=bool)
            is_last[starts + sizes - 1] = True
            self._is_last = is_last
            self._start_of = np.repeat(starts, sizes)  # [P] first point index of its lane
            self._tree = cKDTree(self._points)
        else:
            self._tree = None

    def __len__(self) -> int:
        return len(self.lanes)

    def nearest(self, point: np.ndarray, count: int, radius: float) -> list[LaneHit]:
        """The ``count`` lanes nearest to ``point`` ([2], map frame) within ``radius`` m.

        Sorted by distance, ties by lane index (deterministic).
        """
        if self._tree is None or count <= 0:
            return []
        point = np.asarray(point, dtype=np.float64)
        # A point of the polyline lies within max_spacing/2 of any closer segment point.
        idx = np.asarray(self._tree.query_ball_point(point, radius + self.max_spacing), dtype=np.int64)
        if idx.size == 0:
            return []
        # Candidate segments: those starting at a candidate point and those ending there.
        starts = np.concatenate([idx[~self._is_last[idx]], idx[idx > self._start_of[idx]] - 1])
        starts = np.unique(starts)
        a = self._points[starts]  # [S, 2]
        b = self._points[starts + 1]  # [S, 2]
        ab = b - a
        denom = np.maximum((ab * ab).sum(-1), 1e-12)
        u = np.clip(((point - a) * ab).sum(-1) / denom, 0.0, 1.0)  # [S]
        closest = a + ab * u[:, None]
        diff = closest - point
        dist = np.sqrt((diff * diff).sum(-1))  # [S]
        lane = self._lane_of[starts]
        # Best segment per lane: sort by (lane, dist) and keep the first of each lane.
        order = np.lexsort((dist, lane))
        lane, dist, starts, u = lane[order], dist[order], starts[order], u[order]
        first = np.ones(len(lane), dtype=bool)
        first[1:] = lane[1:] != lane[:-1]
        lane, dist, starts, u = lane[first], dist[first], starts[first], u[first]
        inside = dist <= radius
        lane, dist, starts, u = lane[inside], dist[inside], starts[inside], u[inside]
        order = np.lexsort((lane, dist))[:count]
        hits = []
        for k in order:
            li = int(lane[k])
            local = int(starts[k] - self._start_of[starts[k]])
            arc = self.arcs[li]
            hits.append(LaneHit(li, float(dist[k]), float(arc[local] + u[k] * (arc[local + 1] - arc[local]))))
        return hits

    def window(self, lane: int, arc_from: float, arc_to: float, num_points: int) -> np.ndarray:
        """Resample the lane between two arc lengths (clipped to the lane) to [num_points, 2]."""
        arc = self.arcs[lane]
        xy = self.lanes[lane]
        return points_at(xy, np.linspace(max(arc_from, 0.0), min(arc_to, arc[-1]), num_points), arc)
