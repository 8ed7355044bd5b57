"""Maps and traffic for the map-server tests: lane chains to drive along, a generated
Autoware-style Lanelet2 map (metric local_x/local_y tags), small Argoverse 1 vector maps."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eqdrive_ros.data.records import Centerline
from eqdrive_ros.geometry import arc_lengths, points_at

REPO_ROOT = Path(__file__).resolve().parents[1]
LANELET2_EXAMPLE = REPO_ROOT / "test" / "data" / "lanelet2" / "mapping_example.osm.gz"
LANELET2_ORIGIN = (49.0, 8.4)  # the lanelet2 examples' UtmProjector origin for this map
STEP_S = 0.1


@dataclass(frozen=True)
class Drive:
    """A car driving at constant speed along a chain of lanes (successor after successor)."""

    lane_ids: tuple[str, ...]
    path: np.ndarray  # [n, 2] the chain's centerline
    start_arc: float  # arc length of the car's first observed position
    speed: float  # m/s

    def at(self, step: int) -> np.ndarray:
        """Position [2] ``step`` 0.1 s steps after the first observation."""
        return points_at(self.path, np.array([self.start_arc + self.speed * STEP_S * step]))[0]


def chains(lanes: list[Centerline], min_length: float) -> list[tuple[tuple[str, ...], np.ndarray]]:
    """Every chain of lanes from each lane through FIRST successors until ``min_length`` m
    (lane ids, joined centerline), where every lane on the way has exactly one successor."""
    by_id = {c.lane_id: c for c in lanes}
    out = []
    for first in lanes:
        ids, parts, length, lane = [first.lane_id], [first.xy], float(arc_lengths(first.xy)[-1]), first
        while length < min_length:
            nxt = [s for s in (lane.successors or ()) if s in by_id]
            if len(nxt) != 1 or nxt[0] in ids:
                break
            lane = by_id[nxt[0]]
            ids.append(lane.lane_id)
            parts.append(lane.xy[1:])
            length += float(arc_lengths(lane.xy)[-1])
        if length >= min_length:
            out.append((tuple(ids), np.vstack(parts)))
    return out


def max_deviation(path: np.ndarray, s0: float, s1: float) -> float:
    """Largest distance (m) of the path between arcs s0 and s1 from the chord between them."""
    s = np.linspace(s0, s1, 50)
    pts = points_at(path, s)
    a, b = pts[0], pts[-1]
    d = (b - a) / max(np.hypot(*(b - a)), 1e-9)
    rel = pts - a
    return float(np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]).max())


def straight_drives(lanes: list[Centerline], count: int, speed: float, past_steps: int = 20,
                    future_steps: int = 30, straightness_m: float = 0.5, spacing_m: float = 30.0,
                    within_m: float = 150.0) -> list[Drive]:
    """``count`` cars on straight stretches of lane chains (deviation from the chord below
    ``straightness_m`` over the observed past and the 3 s future), at least ``spacing_m``
    apart and within ``within_m`` of the first (one neighbourhood, as a tracker sees it)."""
    past, future = speed * STEP_S * (past_steps - 1), speed * STEP_S * future_steps
    margin = 5.0
    drives: list[Drive] = []
    for ids, path in chains(lanes, past + future + 2 * margin):
        start = margin
        if max_deviation(path, start, start + past + future) > straightness_m:
            continue
        drive = Drive(ids, path, start, speed)
        current = drive.at(past_steps - 1)
        gaps = [float(np.hypot(*(current - d.at(past_steps - 1)))) for d in drives]
        if all(g > spacing_m for g in gaps) and (not gaps or gaps[0] <= within_m):
            drives.append(drive)
        if len(drives) == count:
            break
    return drives


def distance_to_lanes(point: np.ndarray, lanes: list[Centerline]) -> float:
    """Distance (m) from ``point`` [2] to the nearest of the lane centerlines."""
    best = np.inf
    for c in lanes:
        a, b = c.xy[:-1], c.xy[1:]
        ab = b - a
        u = np.clip(((point - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        best = min(best, float(np.hypot(*(a + ab * u[:, None] - point).T).min()))
    return best


# --- a generated Autoware-style Lanelet2 map -------------------------------------------
# Autoware maps are Lanelet2 OSM whose nodes carry metric local_x / local_y (MGRS grid) and
# ele tags; their lat/lon need not mean anything for a local map. This one has:
#   a: (0, 0) -> (50, 0) eastbound, 3.5 m wide   -> b (straight on) and c (right turn)
#   b: (50, 0) -> (100, 0)                       -> d
#   c: right turn from x = 50, radius ~21.75 m, heading south at its end
#   d: (100, 0) -> (130, 0), bidirectional (one_way=no): d and d:inverted
#   e: (0, 3.5) -> (100, 3.5), the lane left of a and b (shares their left bound): no successor
AUTOWARE_OFFSET = (89000.0, 42000.0)  # local_x / local_y of the map's (0, 0), as MGRS grid values look
LANE_WIDTH = 3.5
TURN_RADIUS = 20.0  # of the right turn's right bound


def autoware_osm(lat: float = 0.0, lon: float = 0.0) -> tuple[str, dict[str, np.ndarray]]:
    """OSM text of the map above and the expected centerline [n, 2] of each lane id.

    Every node carries the same (meaningless) lat/lon, so only local_x/local_y place them."""
    ox, oy = AUTOWARE_OFFSET
    nodes: list[str] = []
    ways: list[str] = []
    rels: list[str] = []
    ids = iter(range(1000, 100000))
    cache: dict[tuple[float, float], int] = {}

    def node(x: float, y: float) -> int:
        key = (round(x, 6), round(y, 6))
        if key not in cache:
            cache[key] = next(ids)
            nodes.append(f"  <node id='{cache[key]}' lat='{lat}' lon='{lon}'><tag k='local_x' v='{ox + x:.6f}'/>"
                         f"<tag k='local_y' v='{oy + y:.6f}'/><tag k='ele' v='0.0'/></node>")
        return cache[key]

    def way(points: list[tuple[float, float]], subtype: str = "solid") -> int:
        wid = next(ids)
        refs = "".join(f"<nd ref='{node(x, y)}'/>" for x, y in points)
        ways.append(f"  <way id='{wid}'>{refs}<tag k='type' v='line_thin'/><tag k='subtype' v='{subtype}'/></way>")
        return wid

    def lanelet(rid: int, left: int, right: int, one_way: bool = True) -> None:
        rels.append(f"  <relation id='{rid}'><member type='way' role='left' ref='{left}'/>"
                    f"<member type='way' role='right' ref='{right}'/><tag k='type' v='lanelet'/>"
                    f"<tag k='subtype' v='road'/><tag k='location' v='urban'/>"
                    f"<tag k='one_way' v='{'yes' if one_way else 'no'}'/><tag k='speed_limit' v='50'/></relation>")

    w = LANE_WIDTH
    xs_a, xs_b = np.linspace(0, 50, 6), np.linspace(50, 100, 6)
    lanelet(1, way([(x, w) for x in xs_a], "dashed"), way([(x, 0.0) for x in xs_a]))
    lanelet(2, way([(x, w) for x in xs_b], "dashed"), way([(x, 0.0) for x in xs_b]))
    theta = np.linspace(0.0, np.pi / 2, 10)
    cx, cy = 50.0, -TURN_RADIUS  # centre of the turn
    right = [(cx + TURN_RADIUS * np.sin(t), cy + TURN_RADIUS * np.cos(t)) for t in theta]
    left = [(cx + (TURN_RADIUS + w) * np.sin(t), cy + (TURN_RADIUS + w) * np.cos(t)) for t in theta]
    right[0], left[0] = (50.0, 0.0), (50.0, w)  # the same nodes as a's end (exactly)
    lanelet(3, way(left), way(right))
    xs_d = np.linspace(100, 130, 4)
    lanelet(4, way([(x, w) for x in xs_d]), way([(x, 0.0) for x in xs_d]), one_way=False)
    xs_e = np.linspace(0, 100, 11)
    lanelet(5, way([(x, 2 * w) for x in xs_e]), way([(x, w) for x in xs_e], "dashed"))
    text = "<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='eqdrive_ros tests'>\n"
    text += "\n".join(nodes + ways + rels) + "\n</osm>\n"
    mid = w / 2
    expected = {
        "1": np.array([[0.0, mid], [50.0, mid]]), "2": np.array([[50.0, mid], [100.0, mid]]),
        "4": np.array([[100.0, mid], [130.0, mid]]), "4:inverted": np.array([[130.0, mid], [100.0, mid]]),
        "5": np.array([[0.0, w + mid], [100.0, w + mid]]),
    }
    expected = {k: v + np.array(AUTOWARE_OFFSET) for k, v in expected.items()}
    return text, expected
