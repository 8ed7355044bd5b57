"""Make a map's own successors and the predictor's endpoint rule agree.

A MarkerArray carries no topology: the predictor derives it from the geometry (a lane
continues into every lane whose first point lies within 5 cm of its last point, unless
that lane turns back by more than 120 degrees; :func:`eqdrive_ros.core.lane_map.lane_graph`).
A map server that publishes a map with its own topology (Lanelet2's routing graph, the
AV1 vector map's and AV2's successor lists) must shape the strips so that the rule gives
exactly the map's successors. Two repairs, both moving lane ENDPOINTS only (the shift is
spread linearly over the last / first ``taper_m`` of the lane, the rest is untouched):

* snap: a junction (the ends and starts the map links, a connected set of successor
  links) whose points lie apart is moved to one point, the mean of its points (at most
  ``max_snap_m`` away);
* separate: coincident points of different junctions (e.g. the end of a lane and the
  start of a lane leaving the same spot in a way the map forbids) are moved apart: every
  junction of such a spot but the largest is shifted by ``separation_m`` (then larger
  steps), back along its mean direction, or ahead, or sideways, whichever is clear.

A junction whose links are not all pairs of its ends and starts (A -> B, A -> C, D -> C
but not D -> B) cannot be expressed by shared points at all: reported, left as it is.
The result is checked with the predictor's own :class:`LaneMap` built from the final
strips, exactly as the node will build it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from eqdrive_ros.core.lane_map import DEFAULT_SUCCESSOR_TOLERANCE_M, LaneMap, clean_polyline
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.geometry import arc_lengths, points_at

logger = logging.getLogger(__name__)

DEFAULT_TAPER_M = 2.0  # an endpoint shift is spread over this much of the lane
DEFAULT_MAX_SNAP_M = 3.0  # junction points farther apart are a map error, not rounding: left alone
SEPARATION_STEPS_M = (0.25, 0.5, 1.0)  # how far a junction is moved off a spot it must not share
CLEARANCE_FACTOR = 2.0  # a moved point keeps this many tolerances from points it must not meet
MAX_ROUNDS = 8
_MIN_DIRECTION_NORM = 1e-9

Link = tuple[int, int]  # (lane index, successor lane index)


@dataclass(frozen=True)
class LinkCheck:
    """The map's successor links and the endpoint rule's, over the same lanes."""

    map_links: frozenset[Link]
    endpoint_links: frozenset[Link]

    @property
    def agreed(self) -> frozenset[Link]:
        return self.map_links & self.endpoint_links

    @property
    def missing(self) -> frozenset[Link]:
        """Map successors the endpoint rule does not find."""
        return self.map_links - self.endpoint_links

    @property
    def extra(self) -> frozenset[Link]:
        """Endpoint-rule successors the map does not have."""
        return self.endpoint_links - self.map_links

    @property
    def agreement(self) -> float:
        """|agreed| / |map links ∪ endpoint links| (1.0 when both are empty)."""
        union = len(self.map_links | self.endpoint_links)
        return len(self.agreed) / union if union else 1.0

    def summary(self) -> str:
        return (f"{len(self.agreed)} of {len(self.map_links | self.endpoint_links)} successor links agree "
                f"({100.0 * self.agreement:.1f} %; map {len(self.map_links)}, endpoint rule {len(self.endpoint_links)}: "
                f"{len(self.missing)} missing, {len(self.extra)} extra)")


@dataclass(frozen=True)
class TopologyReport:
    """What :func:`reconcile` found and did."""

    lanes: int
    before: LinkCheck
    after: LinkCheck
    snapped_junctions: int = 0
    separated_junctions: int = 0
    moved_endpoints: int = 0
    max_shift_m: float = 0.0
    unresolved: tuple[str, ...] = field(default_factory=tuple)

    def summary(self) -> str:
        text = (f"successors: before {self.before.summary()}; published: {self.after.summary()}; "
                f"{self.snapped_junctions} junctions snapped, {self.separated_junctions} separated, "
                f"{self.moved_endpoints} endpoints moved (at most {self.max_shift_m:.2f} m)")
        if self.unresolved:
            text += f"; {len(self.unresolved)} unresolved (first: {self.unresolved[0]})"
        return text


def map_links(lanes: Sequence[Centerline]) -> frozenset[Link]:
    """The map's links between the given lanes (ids not among them, and self-loops, ignored;
    a duplicated id refers to its first lane, as in the node's lane graph)."""
    index: dict[str, int] = {}
    for i, c in enumerate(lanes):
        index.setdefault(c.lane_id, i)
    return frozenset((i, index[s]) for i, c in enumerate(lanes) for s in (c.successors or ())
                     if s in index and index[s] != i)


def endpoint_links(lanes: Sequence[Centerline], tolerance: float = DEFAULT_SUCCESSOR_TOLERANCE_M) -> frozenset[Link]:
    """The successors the predictor derives from these strips: a :class:`LaneMap` built
    from their points alone (no topology), exactly as the node builds it."""
    lane_map = LaneMap([Centerline(c.lane_id, c.xy) for c in lanes], successor_tolerance=tolerance)
    if len(lane_map) != len(lanes):
        raise ValueError("lanes must be cleaned (>= 2 distinct finite points) before the topology check")
    return frozenset((i, int(j)) for i in range(len(lanes)) for j in lane_map.successors[i])


def check_links(lanes: Sequence[Centerline], tolerance: float = DEFAULT_SUCCESSOR_TOLERANCE_M) -> LinkCheck:
    """The map's links against the endpoint rule's. Lanes whose map lists no successors
    (``successors`` None) have no map topology: their endpoint links are left out."""
    known = {i for i, c in enumerate(lanes) if c.successors is not None}
    derived = frozenset(link for link in endpoint_links(lanes, tolerance) if link[0] in known)
    return LinkCheck(map_links(lanes), derived)


def displace(xy: np.ndarray, start_shift: np.ndarray, end_shift: np.ndarray, taper_m: float) -> np.ndarray:
    """Polyline ``xy`` [n, 2] with its first point moved by ``start_shift`` [2] and its last
    by ``end_shift`` [2], each shift fading linearly to 0 over ``taper_m`` of arc (at most
    half the lane); a vertex is added where a taper ends, so the rest keeps its shape."""
    arc = arc_lengths(xy)
    length = float(arc[-1])
    taper = max(min(taper_m, length / 2.0), 1e-9)
    cuts = []
    if np.any(start_shift != 0.0):
        cuts.append(taper)
    if np.any(end_shift != 0.0):
        cuts.append(length - taper)
    s = np.unique(np.concatenate([arc, [c for c in cuts if 0.0 < c < length]]))
    pts = points_at(xy, s, arc)
    pts[np.searchsorted(s, arc)] = xy  # the original vertices exactly
    w_start = np.clip(1.0 - s / taper, 0.0, 1.0)
    w_end = np.clip(1.0 - (length - s) / taper, 0.0, 1.0)
    out = pts + w_start[:, None] * start_shift + w_end[:, None] * end_shift
    out[0] = xy[0] + start_shift  # exact endpoints: junction points must coincide to the bit
    out[-1] = xy[-1] + end_shift
    cleaned = clean_polyline(out)
    return out if cleaned is None else cleaned


class _Junctions:
    """Lane endpoints as nodes (2 i = start of lane i, 2 i + 1 = its end), grouped into
    junctions: the connected sets of map successor links (end of i -- start of j)."""

    def __init__(self, lanes: Sequence[Centerline], links: frozenset[Link]) -> None:
        n = len(lanes)
        parent = list(range(2 * n))

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for i, j in links:
            ra, rb = find(2 * i + 1), find(2 * j)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        self.of = np.array([find(a) for a in range(2 * n)], dtype=np.int64)  # [2n] junction id of each node
        self.members: dict[int, list[int]] = {}
        for node, root in enumerate(self.of):
            self.members.setdefault(int(root), []).append(node)

    def nodes(self, junction: int) -> list[int]:
        return self.members[junction]


def _node_points(lanes: Sequence[np.ndarray]) -> np.ndarray:
    """[2n, 2]: start and end point of every lane, node order."""
    out = np.empty((2 * len(lanes), 2))
    for i, xy in enumerate(lanes):
        out[2 * i], out[2 * i + 1] = xy[0], xy[-1]
    return out


def _node_directions(lanes: Sequence[np.ndarray]) -> np.ndarray:
    """[2n, 2]: unit direction of every lane's first and last segment, node order."""
    out = np.empty((2 * len(lanes), 2))
    for i, xy in enumerate(lanes):
        for node, d in ((2 * i, xy[1] - xy[0]), (2 * i + 1, xy[-1] - xy[-2])):
            out[node] = d / max(float(np.hypot(*d)), _MIN_DIRECTION_NORM)
    return out


def reconcile(lanes: Sequence[Centerline], tolerance: float = DEFAULT_SUCCESSOR_TOLERANCE_M,
              taper_m: float = DEFAULT_TAPER_M, max_snap_m: float = DEFAULT_MAX_SNAP_M) -> tuple[list[Centerline], TopologyReport]:
    """The lanes reshaped so that the endpoint rule gives the map's successors, and a report.

    ``lanes`` must be cleaned (>= 2 distinct finite points each). Lanes keep their order,
    ids and ``successors``; only points within ``taper_m`` of a moved endpoint change.
    """
    lanes = list(lanes)
    before = check_links(lanes, tolerance)
    if not any(c.successors is not None for c in lanes):  # no map topology: the rule is the topology
        return lanes, TopologyReport(len(lanes), before, before)
    original = [np.asarray(c.xy, dtype=np.float64) for c in lanes]
    links = before.map_links
    junctions = _Junctions(lanes, links)
    points = _node_points(original)
    shift = np.zeros_like(points)  # [2n, 2] accumulated shift of every node
    unresolved: list[str] = []
    snapped = separated = 0

    def name(node: int) -> str:
        return f"{'end' if node % 2 else 'start'} of {lanes[node // 2].lane_id}"

    # 1. snap: every junction whose linked ends and starts are not all within tolerance.
    for root, nodes in junctions.members.items():
        ends = [a for a in nodes if a % 2 == 1]
        starts = [a for a in nodes if a % 2 == 0]
        if not ends or not starts:
            continue
        pairs = {(e // 2, s // 2) for e in ends for s in starts}
        if not pairs <= links:
            absent = sorted(pairs - links)[0]
            unresolved.append(f"junction at {name(2 * absent[0] + 1)}: the map links some but not all of its lanes "
                              f"(not {lanes[absent[0]].lane_id} -> {lanes[absent[1]].lane_id}); shared points cannot "
                              "express that")
            continue
        gap = max(float(np.hypot(*(points[e] - points[s]))) for e in ends for s in starts)
        if gap <= tolerance:
            continue
        target = points[nodes].mean(axis=0)
        reach = float(np.hypot(*(points[nodes] - target).T).max())
        if reach > max_snap_m:
            unresolved.append(f"junction at {name(ends[0])}: its points lie {gap:.2f} m apart (more than "
                              f"{max_snap_m:g} m from their mean): not snapped")
            continue
        shift[nodes] = target - points[nodes]
        snapped += 1

    def build() -> list[Centerline]:
        out = []
        for i, c in enumerate(lanes):
            s, e = shift[2 * i], shift[2 * i + 1]
            xy = original[i] if not (s.any() or e.any()) else displace(original[i], s, e, taper_m)
            out.append(Centerline(c.lane_id, xy, c.successors))
        return out

    # 2. separate: endpoint-rule links the map does not have join two junctions at one spot.
    moved_junctions: set[int] = set()
    current = build()
    for _ in range(MAX_ROUNDS):
        extra = check_links(current, tolerance).extra
        if not extra:
            break
        spots = _spots(extra, junctions)
        progress = False
        geometry = [c.xy for c in current]
        node_pos = _node_points(geometry)
        node_dir = _node_directions(geometry)
        for spot in spots:
            anchor = max(spot, key=lambda j: (len(junctions.nodes(j)), -j))
            for junction in sorted(spot):
                if junction == anchor:
                    continue
                delta = _clear_shift(junction, junctions, node_pos, node_dir, links, tolerance)
                if delta is None:
                    unresolved.append(f"{name(junctions.nodes(junction)[0])}: no clear spot within "
                                      f"{SEPARATION_STEPS_M[-1]:g} m to move it off a lane it must not continue into")
                    continue
                nodes = junctions.nodes(junction)
                shift[nodes] += delta
                node_pos[nodes] += delta
                moved_junctions.add(junction)
                progress = True
        current = build()
        if not progress:
            break
    separated = len(moved_junctions)
    after = check_links(current, tolerance)
    norms = np.hypot(shift[:, 0], shift[:, 1])
    report = TopologyReport(
        lanes=len(lanes), before=before, after=after, snapped_junctions=snapped, separated_junctions=separated,
        moved_endpoints=int((norms > 0).sum()), max_shift_m=float(norms.max()) if len(norms) else 0.0,
        unresolved=tuple(dict.fromkeys(unresolved)),
    )
    if after.missing or after.extra:
        logger.warning("the endpoint rule still differs from the map's successors on %d links",
                       len(after.missing) + len(after.extra))
    return current, report


def _spots(extra: frozenset[Link], junctions: _Junctions) -> list[set[int]]:
    """Groups of junctions that share a spot (joined by an unwanted endpoint link)."""
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        parent.setdefault(a, a)
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in extra:
        a, b = find(int(junctions.of[2 * i + 1])), find(int(junctions.of[2 * j]))
        if a != b:
            parent[max(a, b)] = min(a, b)
    groups: dict[int, set[int]] = {}
    for a in list(parent):
        groups.setdefault(find(a), set()).add(a)
    return [g for g in groups.values() if len(g) > 1]


def _clear_shift(junction: int, junctions: _Junctions, node_pos: np.ndarray, node_dir: np.ndarray,
                 links: frozenset[Link], tolerance: float) -> np.ndarray | None:
    """A shift of the junction's points that leaves every point of another kind (an end for
    a start, a start for an end) it is not linked to at least CLEARANCE_FACTOR tolerances
    away; None if no candidate is clear."""
    nodes = junctions.nodes(junction)
    mine = set(nodes)
    heading = node_dir[nodes].sum(axis=0)
    norm = float(np.hypot(*heading))
    t = heading / norm if norm > _MIN_DIRECTION_NORM else np.array([1.0, 0.0])
    n = np.array([-t[1], t[0]])
    tree = cKDTree(node_pos)
    clearance = CLEARANCE_FACTOR * tolerance
    for step in SEPARATION_STEPS_M:
        for delta in (-step * t, step * t, step * n, -step * n):
            moved = node_pos[nodes] + delta
            clear = True
            for node, p in zip(nodes, moved):
                for other in tree.query_ball_point(p, clearance):
                    if other in mine or other % 2 == node % 2:
                        continue
                    end, start = (node, other) if node % 2 else (other, node)
                    if (end // 2, start // 2) not in links and end // 2 != start // 2:
                        clear = False
                        break
                if not clear:
                    break
            if clear:
                return delta
    return None
