"""Argoverse 1 road graph ("navmap") turned into directed centerline polylines.

The navmap of a city is a networkx node-link JSON document: ``nodes`` [{id, x, y}] in
the AV1 city frame and ``adjacency`` [[{id}, ...]] (``adjacency[k]`` lists the
successors of ``nodes[k]``), a directed graph of straight road segments often 50-150 m
long. It is road-level, not lane-level; it stands in for the lane centerlines that
AV1's (unavailable) HD map would provide.

Conversion:

1. Chain edges into maximal paths. An edge ``u -> v`` continues into ``v -> w`` when
   ``v`` is a pass-through node: exactly one incoming and one outgoing edge
   (``u -> v -> w``, ``w != u``), or, for two-way roads, exactly the two neighbours
   ``u`` and ``w`` in both directions (``u <-> v <-> w``: each direction of travel is
   then its own chain, a U-turn at ``v`` is never taken). The continuation is unique in
   both directions, so every edge lies on exactly one chain; chains without a start
   (closed loops of pass-through nodes) are cut at their lowest edge.
2. Densify every chain by linear interpolation so that consecutive points are at most
   ``spacing`` metres apart (every original node is kept).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.files import read_json
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.geometry import densify_many

logger = logging.getLogger(__name__)

DEFAULT_SPACING_M = 2.0
NAVMAP_SUFFIX = ".json"
MIN_POLYLINE_POINTS = 2
_CITY_NAME = re.compile(r"^[A-Za-z0-9_-]+$")  # a city is a file stem, never a path

Edge = tuple[int, int]  # (from node, to node), node positions in the nodes list


def load_navmap(path: Path, spacing: float = DEFAULT_SPACING_M, two_way_roads: bool = True) -> list[Centerline]:
    """Directed centerline polylines of one navmap JSON file.

    Each polyline runs from one junction (or dead end) to the next along the direction
    of travel; its points ``xy`` [n, 2] float64 are at most ``spacing`` metres apart.
    ``lane_id`` is ``"<first node id>-<last node id>"`` (with ``#k`` appended when two
    polylines share both ends). ``two_way_roads=False`` chains only through nodes
    with exactly one incoming and one outgoing edge (two-way roads then break at
    every node).

    Raises:
        DataError: missing file, invalid JSON, or a document that is not a directed
            node-link graph with numeric finite x, y.
        ValueError: ``spacing`` is not a positive finite number.
    """
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive number of metres, got {spacing!r}")
    path = Path(path)
    node_ids, xy, successors = _read_graph(path)
    chains = chain_edges(successors, two_way_roads=two_way_roads)
    polylines = densify_many([xy[chain] for chain in chains], spacing)
    lanes: list[Centerline] = []
    seen: dict[str, int] = {}
    for chain, points in zip(chains, polylines):
        if len(points) < MIN_POLYLINE_POINTS:  # all its edges have zero length
            continue
        base = f"{node_ids[chain[0]]}-{node_ids[chain[-1]]}"
        seen[base] = seen.get(base, 0) + 1
        lane_id = base if seen[base] == 1 else f"{base}#{seen[base]}"
        lanes.append(Centerline(lane_id=lane_id, xy=points))
    logger.debug("%s: %d nodes, %d chains, %d polylines", path, len(node_ids), len(chains), len(lanes))
    return lanes


class NavMapStore:
    """Per-instance cache of navmap centerlines for the cities of one navmap folder.

    ``NavMapStore(folder).centerlines("MIA")`` loads ``folder / "MIA.json"`` on first
    use and returns the same list afterwards.
    """

    def __init__(self, folder: Path, spacing: float = DEFAULT_SPACING_M, two_way_roads: bool = True) -> None:
        self.folder = Path(folder)
        self.spacing = spacing
        self.two_way_roads = two_way_roads
        self._cache: dict[str, list[Centerline]] = {}
        if not self.folder.is_dir():
            raise DataError(self.folder, "navmap folder not found")

    def cities(self) -> list[str]:
        """City names available in the folder (stems of its ``*.json`` files), sorted."""
        return sorted(p.stem for p in self.folder.glob(f"*{NAVMAP_SUFFIX}"))

    def centerlines(self, city: str) -> list[Centerline]:
        """Centerline polylines of ``city`` (loaded once, then cached on this store).

        Raises:
            DataError: no ``<city>.json`` in the folder, or a malformed file.
        """
        if city not in self._cache:
            path = self.folder / f"{city}{NAVMAP_SUFFIX}"
            if not _CITY_NAME.match(city) or not path.is_file():
                available = ", ".join(self.cities()) or "none"
                raise DataError(path, f"unknown city {city!r} (navmaps available: {available})")
            self._cache[city] = load_navmap(path, spacing=self.spacing, two_way_roads=self.two_way_roads)
            logger.debug("navmap %s: %d polylines", city, len(self._cache[city]))
        return self._cache[city]


def chain_edges(successors: Sequence[Sequence[int]], two_way_roads: bool = True) -> list[list[int]]:
    """Maximal chains of a directed graph's edges, as node-position lists.

    ``successors[v]`` lists the nodes ``v`` has an edge to. Every edge appears in exactly
    one chain (node list ``[n0, n1, ..., nk]``, k >= 1); a chain passes through a node
    only where the way on is unambiguous (see the module docstring). Order is
    deterministic: chains are found from their first edges in node/adjacency order,
    then loops in the same order.
    """
    predecessors: list[list[int]] = [[] for _ in successors]
    for u, outs in enumerate(successors):
        for v in outs:
            predecessors[v].append(u)

    def next_node(u: int, v: int) -> int | None:
        """The node after ``v`` when arriving from ``u``, or None at a junction/dead end."""
        outs, ins = successors[v], predecessors[v]
        if len(outs) == 1 and len(ins) == 1:
            return outs[0] if outs[0] != u else None
        if two_way_roads and len(outs) == 2 and len(ins) == 2 and set(outs) == set(ins) and u in outs:
            return outs[1] if outs[0] == u else outs[0]
        return None

    has_previous: set[Edge] = set()
    for u, outs in enumerate(successors):
        for v in outs:
            w = next_node(u, v)
            if w is not None:
                has_previous.add((v, w))

    used: set[Edge] = set()

    def follow(u: int, v: int) -> list[int]:
        chain = [u, v]
        used.add((u, v))
        w = next_node(u, v)
        while w is not None and (v, w) not in used:
            used.add((v, w))
            chain.append(w)
            u, v, w = v, w, next_node(v, w)
        return chain

    chains = [follow(u, v) for u, outs in enumerate(successors) for v in outs if (u, v) not in has_previous]
    # Whatever is left lies on closed loops of pass-through nodes: cut each once.
    for u, outs in enumerate(successors):
        for v in outs:
            if (u, v) not in used:
                chains.append(follow(u, v))
    return chains


def _read_graph(path: Path) -> tuple[list[object], np.ndarray, list[list[int]]]:
    """Node ids [V], node positions [V, 2] float64 and successor positions per node."""
    document = read_json(path, "navmap file")
    if not isinstance(document, Mapping):
        raise DataError(path, "not a node-link graph (expected a JSON object)")
    nodes, adjacency = document.get("nodes"), document.get("adjacency")
    if not isinstance(nodes, list) or not isinstance(adjacency, list):
        raise DataError(path, "not a node-link graph (needs 'nodes' and 'adjacency' lists)")
    if document.get("directed") is False:
        raise DataError(path, "graph is undirected, expected a directed road graph")
    if len(adjacency) != len(nodes):
        raise DataError(path, f"{len(adjacency)} adjacency lists for {len(nodes)} nodes")
    if not nodes:
        raise DataError(path, "graph has no nodes")
    try:
        node_ids = [node["id"] for node in nodes]
        xy = np.array([(node["x"], node["y"]) for node in nodes], dtype=np.float64)  # [V, 2]
    except (KeyError, TypeError, ValueError):
        raise DataError(path, "every node needs 'id' and numeric 'x', 'y'") from None
    if not np.isfinite(xy).all():
        raise DataError(path, f"node {node_ids[int(np.argmin(np.isfinite(xy).all(axis=1)))]!r}: non-finite x/y")
    try:
        position = {node_id: k for k, node_id in enumerate(node_ids)}
    except TypeError:
        raise DataError(path, "node ids must be numbers or strings") from None
    if len(position) != len(node_ids):
        raise DataError(path, "duplicate node ids")
    successors: list[list[int]] = []
    for k, links in enumerate(adjacency):
        try:
            outs = [position[link["id"]] for link in links]
        except (KeyError, TypeError):
            raise DataError(path, f"node {node_ids[k]!r}: adjacency entry without a known node 'id'") from None
        # A node-link "multigraph" may repeat an edge; self-loops carry no road geometry.
        successors.append([v for v in dict.fromkeys(outs) if v != k])
    return node_ids, xy, successors
