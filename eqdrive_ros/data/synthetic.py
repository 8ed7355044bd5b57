"""Synthetic Argoverse-format data the project makes itself (tests, sample bag, demo).

A four-way intersection: two-way roads along x and y through a centre placed at city
coordinates like Argoverse's (kilometres from the origin, so float64 handling matters),
written as lane centerlines (``hd_map/PIT_lane_centerlines.geojson``, one lane per direction
1.8 m right of the road axis, successors by coincident endpoints) and as an Argoverse 1
navmap JSON (``navmap/PIT.json``, the same lanes as a node-link graph), and scenes in the Argoverse 1 forecasting CSV format: 50 steps at ~10 Hz
(slightly uneven stamps), an AGENT, the AV and a few OTHERS (some partial) that drive
through the intersection straight, left or right at their own speed, with jitter.
Nothing here comes from the real datasets.
"""

from __future__ import annotations

import gzip
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eqdrive_ros.geometry import points_at

CITY = "PIT"  # the readers accept the Argoverse cities only; the map file is our own
CENTRE = np.array([2650.0, 1150.0])  # city-frame metres, Argoverse-like magnitude
ROAD_HALF_LENGTH_M = 160.0
LANE_OFFSET_M = 1.8  # right-hand traffic: each direction 1.8 m right of the road axis
JUNCTION_HALF_M = 12.0
STEP_S = 0.1
NUM_STEPS = 50
STAMP_JITTER_S = 0.004
POSITION_NOISE_M = 0.05
SPEED_RANGE_MPS = (4.0, 14.0)
START_TIME_S = 315_970_000.0

# Approaches by the direction of travel into the junction (unit vectors).
HEADINGS = {"east": (1.0, 0.0), "north": (0.0, 1.0), "west": (-1.0, 0.0), "south": (0.0, -1.0)}
TURNS = {"straight": 0, "left": 1, "right": -1}  # quarter turns counter-clockwise


def _rot90(v: np.ndarray, k: int) -> np.ndarray:
    for _ in range(k % 4):
        v = np.array([-v[1], v[0]])
    return v


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def route(approach: str, turn: str) -> np.ndarray:
    """Polyline (city frame) of a route: in along ``approach``, through, out after ``turn``."""
    d_in = np.array(HEADINGS[approach])
    d_out = _rot90(d_in, TURNS[turn])
    start = CENTRE - d_in * ROAD_HALF_LENGTH_M + _right(d_in) * LANE_OFFSET_M
    entry = CENTRE - d_in * JUNCTION_HALF_M + _right(d_in) * LANE_OFFSET_M
    exit_ = CENTRE + d_out * JUNCTION_HALF_M + _right(d_out) * LANE_OFFSET_M
    end = CENTRE + d_out * ROAD_HALF_LENGTH_M + _right(d_out) * LANE_OFFSET_M
    if turn == "straight":
        return np.array([start, entry, exit_, end])
    # A smooth quarter circle through the junction for turns.
    corner = entry + d_in * np.dot(exit_ - entry, d_in)
    t = np.linspace(0.0, 1.0, 9)[:, None]
    curve = (1 - t) ** 2 * entry + 2 * (1 - t) * t * corner + t**2 * exit_
    return np.vstack([start, curve, end])


def navmap_json() -> dict:
    """The junction as an Argoverse 1 navmap road graph (node-link JSON)."""
    nodes: list[dict] = []
    index: dict[tuple[float, float], int] = {}
    adjacency: dict[int, list[int]] = {}

    def node(p: np.ndarray) -> int:
        key = (round(float(p[0]), 3), round(float(p[1]), 3))
        if key not in index:
            index[key] = len(nodes)
            nodes.append({"id": len(nodes), "x": key[0], "y": key[1]})
            adjacency[index[key]] = []
        return index[key]

    for approach in HEADINGS:
        for turn in TURNS:
            pts = route(approach, turn)
            ids = [node(p) for p in pts]
            for a, b in zip(ids[:-1], ids[1:]):
                if b not in adjacency[a]:
                    adjacency[a].append(b)
    return {
        "directed": True,
        "multigraph": False,
        "graph": {},
        "nodes": nodes,
        "adjacency": [[{"id": b} for b in adjacency[i]] for i in range(len(nodes))],
    }


def hd_map_json() -> dict:
    """The junction's lanes as an HD-map GeoJSON document (the format of
    ../shared/data/argoverse1/hd_map): every directed lane from one junction node to the
    next, right of the road axis, successors by coincident endpoints."""
    from eqdrive_ros.data.navmap import chain_edges  # the navmap's own chaining: one geometry

    doc = navmap_json()
    xy = np.array([(n["x"], n["y"]) for n in doc["nodes"]])
    chains = chain_edges([[a["id"] for a in adj] for adj in doc["adjacency"]])
    features = [{"type": "Feature", "properties": {"lane_id": 1000 + i},
                 "geometry": {"type": "LineString", "coordinates": xy[c].tolist()}} for i, c in enumerate(chains)]
    return {"type": "FeatureCollection", "city": CITY, "features": features}


def write_hd_map(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{CITY}_lane_centerlines.geojson"
    path.write_text(json.dumps(hd_map_json()))
    return path


def write_navmap(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{CITY}.json"
    path.write_text(json.dumps(navmap_json()))
    return path


@dataclass
class SyntheticTrack:
    track_id: str
    object_type: str
    steps: np.ndarray  # [n] int, observed timesteps
    xy: np.ndarray  # [n, 2] float64


def make_scene(rng: np.random.Generator, num_others: int = 3) -> list[SyntheticTrack]:
    """One scene: AGENT and AV full length, OTHERS full or partial."""
    tracks = []
    kinds = ["AGENT", "AV"] + ["OTHERS"] * num_others
    used: set[tuple[str, str]] = set()
    for k, kind in enumerate(kinds):
        approach, turn = str(rng.choice(list(HEADINGS))), str(rng.choice(list(TURNS)))
        while (approach, turn) in used and len(used) < 12:
            approach, turn = str(rng.choice(list(HEADINGS))), str(rng.choice(list(TURNS)))
        used.add((approach, turn))
        poly = route(approach, turn)
        speed = rng.uniform(*SPEED_RANGE_MPS)
        # Position at the last observed step (index 19): 5..35 m before the junction.
        s_t0 = ROAD_HALF_LENGTH_M - JUNCTION_HALF_M - rng.uniform(5.0, 35.0)
        t = np.arange(NUM_STEPS) - 19
        s = s_t0 + speed * STEP_S * t
        xy = points_at(poly, s) + rng.normal(0.0, POSITION_NOISE_M, (NUM_STEPS, 2))
        steps = np.arange(NUM_STEPS)
        if kind == "OTHERS" and rng.random() < 0.4:  # partial track
            a = int(rng.integers(0, 15))
            b = int(rng.integers(25, NUM_STEPS + 1))
            steps = steps[a:b]
            xy = xy[a:b]
        track_id = "00000000-0000-0000-0000-000000000000" if kind == "AV" else f"synthetic-{k:04d}-{int(rng.integers(1e6)):06d}"
        tracks.append(SyntheticTrack(track_id, kind, steps, xy))
    return tracks


def scene_csv(tracks: list[SyntheticTrack], rng: np.random.Generator) -> str:
    stamps = START_TIME_S + np.arange(NUM_STEPS) * STEP_S + rng.uniform(-STAMP_JITTER_S, STAMP_JITTER_S, NUM_STEPS)
    rows = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for step in range(NUM_STEPS):
        for tr in tracks:
            hit = np.flatnonzero(tr.steps == step)
            if hit.size:
                x, y = tr.xy[hit[0]]
                rows.append(f"{float(stamps[step])!r},{tr.track_id},{tr.object_type},{float(x)!r},{float(y)!r},{CITY}")
    return "\n".join(rows) + "\n"


def write_dataset(folder: Path, num_scenes: int, seed: int = 0, compress: bool = False) -> list[Path]:
    """``num_scenes`` AV1-format CSVs in ``folder/scenes`` and the map, as lane centerlines
    in ``folder/hd_map`` (GeoJSON) and as a road graph in ``folder/navmap``."""
    rng = np.random.default_rng(seed)
    scenes = folder / "scenes"
    scenes.mkdir(parents=True, exist_ok=True)
    write_navmap(folder / "navmap")
    write_hd_map(folder / "hd_map")
    paths = []
    for i in range(num_scenes):
        text = scene_csv(make_scene(rng, num_others=int(rng.integers(1, 5))), rng)
        if compress:
            path = scenes / f"{i + 1}.csv.gz"
            path.write_bytes(gzip.compress(text.encode(), mtime=0))
        else:
            path = scenes / f"{i + 1}.csv"
            path.write_text(text)
        paths.append(path)
    return paths
