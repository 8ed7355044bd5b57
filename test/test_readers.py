"""Tests of the ROS-free Argoverse readers (eqdrive_ros.data).

Part (a) runs everywhere on small files written into ``tmp_path``; part (b) reads the
real data in ``../shared/data`` (relative to the repository root) and skips, saying
why, when it is absent.
"""

from __future__ import annotations

import gzip
import json
import logging
import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from eqdrive_ros.data.argoverse1 import AV1_COLUMNS, AV1_NUM_OBSERVED, AV1_NUM_STEPS, read_av1_csv
from eqdrive_ros.data.argoverse2 import AV2_NUM_OBSERVED, read_av2_map, read_av2_scenario
from eqdrive_ros.data.directory import SkippedFile, list_scene_sources, read_scene, read_scenes
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.navmap import NavMapStore, chain_edges, load_navmap
from eqdrive_ros.geometry import densify
from eqdrive_ros.data.records import Centerline, Scene

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
AV1_DIR = SHARED_DATA / "argoverse1" / "forecasting"
AV1_SAMPLE_DIR = SHARED_DATA / "argoverse1" / "forecasting_sample"
NAVMAP_DIR = SHARED_DATA / "argoverse1" / "navmap"
AV2_DIR = SHARED_DATA / "argoverse2" / "forecasting"
AV2_TEST_SPLIT_PREFIX = "0a0af725"
NUM_AV2_SCENARIOS = 9
NUM_REAL_AV1_SCENES = 20
NUM_NAVMAP_SCENES = 50
MAX_MEDIAN_ROAD_DISTANCE_M = 5.0

Row = dict[str, str]

# ----------------------------------------------------------------------------------
# (a) synthetic files
# ----------------------------------------------------------------------------------

T0 = 315971499.0250085
GAP_STEP = 30  # the synthetic stamps jump by an extra 0.3 s before this step
PARTIAL_STEPS = range(10, 30)  # steps where the partial OTHERS track is seen


def av1_stamps() -> list[float]:
    """50 nominally 10 Hz stamps with one gap: [50]."""
    return [T0 + 0.1 * t + (0.3 if t >= GAP_STEP else 0.0) for t in range(AV1_NUM_STEPS)]


def av1_rows(city: str = "PIT") -> list[Row]:
    """Rows of a valid scene: AV, AGENT, a full and a partial OTHERS, time-major."""
    tracks = [("av-0", "AV", (100.0, 50.0)), ("oth-1", "OTHERS", (90.0, 40.0)),
              ("agent-2", "AGENT", (2687.0, 1170.0)), ("oth-3", "OTHERS", (10.0, -5.0))]
    rows = []
    for t, stamp in enumerate(av1_stamps()):
        for track_id, kind, (x0, y0) in tracks:
            if track_id == "oth-3" and t not in PARTIAL_STEPS:
                continue
            rows.append({"TIMESTAMP": repr(stamp), "TRACK_ID": track_id, "OBJECT_TYPE": kind,
                         "X": repr(x0 + 1.5 * t), "Y": repr(y0 - 0.25 * t), "CITY_NAME": city})
    return rows


def write_av1(path: Path, rows: list[Row], columns: tuple[str, ...] = AV1_COLUMNS) -> Path:
    """Write ``rows`` as an AV1 CSV (gzipped when ``path`` ends in .gz)."""
    lines = [",".join(columns)] + [",".join(row[c] for c in columns) for row in rows]
    data = ("\n".join(lines) + "\n").encode()
    path.write_bytes(gzip.compress(data) if path.name.endswith(".gz") else data)
    return path


def check_valid_av1(scene: Scene, path: Path) -> None:
    assert scene.scene_id == "1234"
    assert scene.source == path
    assert scene.city == "PIT"
    assert scene.track_ids == ["av-0", "oth-1", "agent-2", "oth-3"]  # first appearance
    assert scene.object_types == ["AV", "OTHERS", "AGENT", "OTHERS"]
    assert scene.focal_index == 2
    assert scene.num_observed == AV1_NUM_OBSERVED
    assert scene.xy.shape == (4, AV1_NUM_STEPS, 2) and scene.xy.dtype == np.float64
    assert scene.valid.shape == (4, AV1_NUM_STEPS) and scene.valid.dtype == bool
    assert scene.has_future and scene.lanes is None
    np.testing.assert_array_equal(scene.timestamps, np.array(av1_stamps()))
    assert scene.valid[:3].all()
    partial = np.zeros(AV1_NUM_STEPS, dtype=bool)
    partial[list(PARTIAL_STEPS)] = True
    np.testing.assert_array_equal(scene.valid[3], partial)
    assert np.isnan(scene.xy[~scene.valid]).all() and np.isfinite(scene.xy[scene.valid]).all()
    t = np.arange(AV1_NUM_STEPS)
    np.testing.assert_allclose(scene.xy[2, :, 0], 2687.0 + 1.5 * t)
    np.testing.assert_allclose(scene.xy[2, :, 1], 1170.0 - 0.25 * t)
    np.testing.assert_allclose(scene.xy[3, 12], [10.0 + 18.0, -5.0 - 3.0])


def test_av1_valid_csv(tmp_path: Path) -> None:
    path = write_av1(tmp_path / "1234.csv", av1_rows())
    check_valid_av1(read_av1_csv(path), path)


def test_av1_gzip_and_column_order(tmp_path: Path) -> None:
    path = write_av1(tmp_path / "1234.csv.gz", av1_rows(), columns=tuple(reversed(AV1_COLUMNS)))
    check_valid_av1(read_av1_csv(path), path)


def test_av1_rows_in_any_order(tmp_path: Path) -> None:
    rows = av1_rows()
    rng = np.random.default_rng(0)
    shuffled = [rows[i] for i in rng.permutation(len(rows))]
    scene = read_av1_csv(write_av1(tmp_path / "1234.csv", shuffled))
    reference = read_av1_csv(write_av1(tmp_path / "ref.csv", rows))
    order = [scene.track_ids.index(track_id) for track_id in reference.track_ids]
    np.testing.assert_array_equal(scene.xy[order], reference.xy)
    assert scene.object_types[scene.focal_index] == "AGENT"


def drop_column(name: str) -> Callable[[Path], Path]:
    def write(path: Path) -> Path:
        return write_av1(path, av1_rows(), columns=tuple(c for c in AV1_COLUMNS if c != name))
    return write


def edit_row(index: int, **values: str) -> Callable[[Path], Path]:
    def write(path: Path) -> Path:
        rows = av1_rows()
        rows[index] = {**rows[index], **values}
        return write_av1(path, rows)
    return write


def edit_rows(change: Callable[[list[Row]], list[Row]]) -> Callable[[Path], Path]:
    def write(path: Path) -> Path:
        return write_av1(path, change(av1_rows()))
    return write


def raw_bytes(data: bytes) -> Callable[[Path], Path]:
    def write(path: Path) -> Path:
        path.write_bytes(data)
        return path
    return write


def last_stamp(rows: list[Row]) -> str:
    return rows[-1]["TIMESTAMP"]


MALFORMED_AV1: dict[str, tuple[Callable[[Path], Path], str]] = {
    "missing column": (drop_column("CITY_NAME"), "missing columns CITY_NAME"),
    "missing columns": (lambda p: write_av1(p, av1_rows(), columns=("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "CITY_NAME")),
                        "missing columns X, Y"),
    "nan": (edit_row(7, X="nan"), "line 9: non-finite X 'nan'"),
    "inf": (edit_row(3, Y="inf"), "line 5: non-finite Y 'inf'"),
    "nan timestamp": (edit_row(0, TIMESTAMP="NaN"), "non-finite TIMESTAMP"),
    "49 timesteps": (edit_rows(lambda rows: [r for r in rows if r["TIMESTAMP"] != last_stamp(rows)]),
                     "only 49 timesteps, expected 50 (or 20 for a test-split scene)"),
    "51 timesteps": (edit_rows(lambda rows: rows + [{**rows[-1], "TIMESTAMP": repr(T0 + 99.0)}]),
                     "51 timesteps, expected 50 (or 20 for a test-split scene)"),
    "unknown city": (edit_rows(lambda rows: [{**r, "CITY_NAME": "LAX"} for r in rows]),
                     "unknown city 'LAX' (expected MIA or PIT)"),
    "two cities": (edit_row(5, CITY_NAME="MIA"), "several cities MIA, PIT"),
    "empty file": (raw_bytes(b""), "empty file"),
    "blank file": (raw_bytes(b"\n \n"), "empty file"),
    "header only": (raw_bytes(",".join(AV1_COLUMNS).encode() + b"\n"), "no data rows"),
    "no agent": (edit_rows(lambda rows: [{**r, "OBJECT_TYPE": "OTHERS"} if r["OBJECT_TYPE"] == "AGENT" else r
                                         for r in rows]), "no AGENT tracks, expected exactly one"),
    "two agents": (edit_rows(lambda rows: [{**r, "OBJECT_TYPE": "AGENT"} if r["TRACK_ID"] == "oth-1" else r
                                           for r in rows]), "2 AGENT tracks"),
    "type changes": (edit_row(5, OBJECT_TYPE="AV"), "line 7: track agent-2 is 'AV' here but 'AGENT' on line 4"),
    "garbage number": (edit_row(4, X="12.3.4"), "line 6: cannot parse X '12.3.4' as a number"),
    "empty number": (edit_row(4, Y=""), "line 6: cannot parse Y ''"),
    "duplicate row": (edit_rows(lambda rows: rows + [rows[2]]), "duplicate row for track agent-2"),
    "short row": (raw_bytes(",".join(AV1_COLUMNS).encode() + b"\n315971499.0,a,AGENT,1.0\n"),
                  "line 2: 4 fields, expected 6"),
    "not utf-8": (raw_bytes(b"\xff\xfe\x00garbage"), "not UTF-8"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_AV1))
def test_av1_malformed(tmp_path: Path, case: str) -> None:
    write, expected = MALFORMED_AV1[case]
    path = write(tmp_path / "bad.csv")
    with pytest.raises(DataError) as caught:
        read_av1_csv(path)
    assert caught.value.path == path
    assert expected in caught.value.problem
    assert str(caught.value) == f"{path}: {caught.value.problem}"


def test_av1_corrupt_gzip_and_missing_file(tmp_path: Path) -> None:
    good = gzip.compress(b"TIMESTAMP,TRACK_ID\n1,2\n")
    path = tmp_path / "cut.csv.gz"
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(DataError, match="corrupt gzip"):
        read_av1_csv(path)
    with pytest.raises(DataError, match="file not found"):
        read_av1_csv(tmp_path / "absent.csv")


def test_data_error_message_and_pickle() -> None:
    error = DataError(Path("a/b.csv"), "row 17: non-finite X")
    assert str(error) == "a/b.csv: row 17: non-finite X"
    assert error.path == Path("a/b.csv") and error.problem == "row 17: non-finite X"
    copy = pickle.loads(pickle.dumps(error))
    assert (copy.path, copy.problem, str(copy)) == (error.path, error.problem, str(error))


# --- Argoverse 2 -------------------------------------------------------------------

AV2_ID = "0000aaaa-1111-2222-3333-444455556666"
AV2_START_NS = 315975040110492000
AV2_FULL_STEPS = 110


def av2_columns(num_steps: int = AV2_FULL_STEPS) -> dict[str, list[object]]:
    """Columns of a tiny scenario: focal '7' (all steps), 'AV' (all), '9' (steps 5..59)."""
    spans = {"9": range(5, min(60, num_steps)), "7": range(num_steps), "AV": range(num_steps)}
    categories = {"9": 1, "7": 3, "AV": 2}
    types = {"9": "pedestrian", "7": "vehicle", "AV": "vehicle"}
    columns: dict[str, list[object]] = {name: [] for name in (
        "observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
        "heading", "velocity_x", "velocity_y", "scenario_id", "start_timestamp", "end_timestamp",
        "num_timestamps", "focal_track_id", "city")}
    for k, (track_id, steps) in enumerate(spans.items()):
        for t in steps:
            row = {"observed": t < AV2_NUM_OBSERVED, "track_id": track_id, "object_type": types[track_id],
                   "object_category": categories[track_id], "timestep": t,
                   "position_x": 1000.0 + 10 * k + 0.5 * t, "position_y": -200.0 + t,
                   "heading": 0.01 * t, "velocity_x": 5.0, "velocity_y": 10.0 + k,
                   "scenario_id": AV2_ID, "start_timestamp": float(AV2_START_NS),
                   "end_timestamp": float(AV2_START_NS + 10_900_000_000), "num_timestamps": AV2_FULL_STEPS,
                   "focal_track_id": "7", "city": "austin"}
            for name, value in row.items():
                columns[name].append(value)
    return columns


AV2_LANES = {
    "lane_segments": {
        "101": {"id": 101, "centerline": [{"x": 0.0, "y": 0.0, "z": 1.0}, {"x": 5.0, "y": 0.0, "z": 1.0}],
                "is_intersection": False, "predecessors": [], "successors": [102]},
        "102": {"id": 102, "centerline": [{"x": 5.0, "y": 0.0, "z": 1.0}, {"x": 9.0, "y": 3.0, "z": 1.0},
                                          {"x": 9.0, "y": 8.0, "z": 1.0}],
                "is_intersection": True, "predecessors": [101], "successors": []},
    },
    "drivable_areas": {},
    "pedestrian_crossings": {},
}


def write_av2(folder: Path, columns: dict[str, list[object]] | None = None,
              lanes: object = AV2_LANES, scenario_id: str = AV2_ID) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns if columns is not None else av2_columns()),
                   folder / f"scenario_{scenario_id}.parquet")
    if lanes is not None:
        (folder / f"log_map_archive_{scenario_id}.json").write_text(json.dumps(lanes))
    return folder


def test_av2_scenario(tmp_path: Path) -> None:
    folder = write_av2(tmp_path / AV2_ID)
    scene = read_av2_scenario(folder)
    assert scene.scene_id == AV2_ID and scene.city == "austin" and scene.source == folder
    assert scene.track_ids == ["9", "7", "AV"]
    assert scene.object_types == ["pedestrian", "vehicle", "vehicle"]
    assert scene.focal_index == 1
    assert scene.num_observed == AV2_NUM_OBSERVED and scene.has_future
    assert scene.xy.shape == (3, AV2_FULL_STEPS, 2) and scene.valid.shape == (3, AV2_FULL_STEPS)
    assert scene.valid[1:].all()
    np.testing.assert_array_equal(np.flatnonzero(scene.valid[0]), np.arange(5, 60))
    assert np.isnan(scene.xy[0, :5]).all()
    t = np.arange(AV2_FULL_STEPS)
    np.testing.assert_allclose(scene.xy[1, :, 0], 1010.0 + 0.5 * t)
    np.testing.assert_allclose(scene.timestamps, AV2_START_NS / 1e9 + 0.1 * t)
    heading, velocity = scene.extra["heading"], scene.extra["velocity"]
    assert heading.shape == (3, AV2_FULL_STEPS) and velocity.shape == (3, AV2_FULL_STEPS, 2)
    np.testing.assert_allclose(heading[1], 0.01 * t)
    np.testing.assert_allclose(velocity[2, 0], [5.0, 12.0])
    assert np.isnan(heading[0, :5]).all()
    assert scene.extra["object_category"] == [1, 3, 2]
    assert [lane.lane_id for lane in scene.lanes or []] == ["101", "102"]
    np.testing.assert_array_equal(scene.lanes[1].xy, [[5.0, 0.0], [9.0, 3.0], [9.0, 8.0]])
    # The parquet file itself is accepted too.
    assert read_av2_scenario(folder / f"scenario_{AV2_ID}.parquet").track_ids == scene.track_ids


def test_av2_test_split_has_no_future(tmp_path: Path) -> None:
    scene = read_av2_scenario(write_av2(tmp_path / "s", av2_columns(num_steps=AV2_NUM_OBSERVED)))
    assert scene.xy.shape[1] == AV2_NUM_OBSERVED == scene.timestamps.shape[0]
    assert not scene.has_future


def av2_edit(change: Callable[[dict[str, list[object]]], None]) -> dict[str, list[object]]:
    columns = av2_columns()
    change(columns)
    return columns


def _set(name: str, index: int, value: object) -> Callable[[dict[str, list[object]]], None]:
    def change(columns: dict[str, list[object]]) -> None:
        columns[name][index] = value
    return change


def _fill(name: str, value: object) -> Callable[[dict[str, list[object]]], None]:
    def change(columns: dict[str, list[object]]) -> None:
        columns[name] = [value] * len(columns[name])
    return change


def _duplicate_row(columns: dict[str, list[object]]) -> None:
    for values in columns.values():
        values.append(values[0])


MALFORMED_AV2: dict[str, tuple[dict[str, list[object]] | None, object, str]] = {
    "missing column": ({k: v for k, v in av2_columns().items() if k != "position_y"}, AV2_LANES,
                       "missing columns position_y"),
    "unknown city": (av2_edit(_fill("city", "gotham")), AV2_LANES, "unknown city 'gotham'"),
    "focal absent": (av2_edit(_fill("focal_track_id", "nobody")), AV2_LANES, "focal track 'nobody' has no rows"),
    "nan position": (av2_edit(_set("position_x", 3, float("nan"))), AV2_LANES, "row 3: non-finite position_x"),
    "duplicate": (av2_edit(_duplicate_row), AV2_LANES, "duplicate row for track 9 at timestep 5"),
    "too short": (av2_columns(num_steps=40), AV2_LANES, "only 40 timesteps, expected at least 50"),
    "two scenario ids": (av2_edit(_set("scenario_id", 0, "other")), AV2_LANES, "2 different scenario_id values"),
    "missing map": (None, None, "map file not found"),
    "bad map json": (None, "not json at all", "invalid JSON"),
    "lane one point": (None, {"lane_segments": {"5": {"id": 5, "centerline": [{"x": 0, "y": 0}]}}},
                       "lane 5: centerline needs at least 2 points"),
    "lane nan": (None, {"lane_segments": {"5": {"id": 5, "centerline": [{"x": 0, "y": 0}, {"x": "a", "y": 1}]}}},
                 "lane 5: centerline points need numeric 'x' and 'y'"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_AV2))
def test_av2_malformed(tmp_path: Path, case: str) -> None:
    columns, lanes, expected = MALFORMED_AV2[case]
    folder = write_av2(tmp_path / "s", columns=columns, lanes=lanes)
    if lanes == "not json at all":
        (folder / f"log_map_archive_{AV2_ID}.json").write_text("not json at all")
    with pytest.raises(DataError) as caught:
        read_av2_scenario(folder)
    assert expected in caught.value.problem, str(caught.value)


def test_av2_folder_problems(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="scenario folder not found"):
        read_av2_scenario(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"no scenario_\*.parquet"):
        read_av2_scenario(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "scenario_x.parquet").write_bytes(b"not parquet")
    with pytest.raises(DataError, match="not a readable parquet file"):
        read_av2_scenario(bad)


def test_av2_map_reader(tmp_path: Path) -> None:
    path = tmp_path / "map.json"
    path.write_text(json.dumps(AV2_LANES))
    lanes = read_av2_map(path)
    assert all(isinstance(lane, Centerline) and lane.xy.dtype == np.float64 for lane in lanes)
    assert [lane.xy.shape for lane in lanes] == [(2, 2), (3, 2)]
    path.write_text(json.dumps({"drivable_areas": {}}))
    with pytest.raises(DataError, match="no 'lane_segments'"):
        read_av2_map(path)


# --- navmap ------------------------------------------------------------------------

# 0 -> 1 -> 2 -> 3 one-way chain ending at a junction (3 -> 4, 3 -> 5);
# 6 <-> 7 <-> 8 two-way road; 9 -> 10 -> 11 -> 9 closed loop of pass-through nodes.
NAV_NODES = {0: (0.0, 0.0), 1: (10.0, 0.0), 2: (20.0, 0.0), 3: (25.0, 0.0), 4: (25.0, 7.0), 5: (31.0, 0.0),
             6: (100.0, 0.0), 7: (103.0, 4.0), 8: (103.0, 9.0), 9: (200.0, 0.0), 10: (203.0, 0.0),
             11: (203.0, 3.0)}
NAV_EDGES = {0: [1], 1: [2], 2: [3], 3: [4, 5], 6: [7], 7: [6, 8], 8: [7], 9: [10], 10: [11], 11: [9]}
NODE_ID_OFFSET = 1000  # node ids differ from list positions, as they may in node-link JSON


def write_navmap(path: Path, shuffle: bool = False) -> Path:
    ids = list(NAV_NODES)
    if shuffle:
        ids = ids[::-1]
    document = {
        "directed": True, "multigraph": False, "graph": [],
        "nodes": [{"x": NAV_NODES[i][0], "y": NAV_NODES[i][1], "id": i + NODE_ID_OFFSET} for i in ids],
        "adjacency": [[{"id": j + NODE_ID_OFFSET} for j in NAV_EDGES.get(i, [])] for i in ids],
    }
    path.write_text(json.dumps(document))
    return path


def node_chains(lanes: list[Centerline]) -> set[tuple[int, ...]]:
    """The original nodes each polyline passes through, in order (loops from their lowest node)."""
    by_xy = {xy: node for node, xy in NAV_NODES.items()}
    chains = set()
    for lane in lanes:
        chain = [by_xy[(float(x), float(y))] for x, y in lane.xy if (float(x), float(y)) in by_xy]
        if chain[0] == chain[-1]:  # closed loop: where it is cut is arbitrary
            start = chain.index(min(chain))
            chain = chain[start:-1] + chain[:start] + [chain[start]]
        chains.add(tuple(chain))
    return chains


@pytest.mark.parametrize("shuffle", [False, True])
def test_navmap_chaining_and_spacing(tmp_path: Path, shuffle: bool) -> None:
    spacing = 2.0
    lanes = load_navmap(write_navmap(tmp_path / "CITY.json", shuffle=shuffle), spacing=spacing)
    assert node_chains(lanes) == {(0, 1, 2, 3), (3, 4), (3, 5), (6, 7, 8), (8, 7, 6), (9, 10, 11, 9)}
    assert len(lanes) == 6
    for lane in lanes:
        steps = np.hypot(*np.diff(lane.xy, axis=0).T)
        assert lane.xy.shape[1] == 2 and lane.xy.dtype == np.float64
        assert steps.max() <= spacing + 1e-9 and steps.min() > 0
    main = next(lane for lane in lanes if node_chains([lane]) == {(0, 1, 2, 3)})
    assert main.lane_id == "1000-1003"
    assert len(main.xy) == 5 + 5 + 3 + 1  # 10 m -> 5 steps twice, 5 m -> 3 steps, + end point
    np.testing.assert_allclose(main.xy[[0, -1]], [[0.0, 0.0], [25.0, 0.0]])
    np.testing.assert_allclose(main.xy[:, 1], 0.0)
    ids = [lane.lane_id for lane in lanes]
    assert len(set(ids)) == len(ids)


def test_navmap_strict_one_in_one_out(tmp_path: Path) -> None:
    lanes = load_navmap(write_navmap(tmp_path / "CITY.json"), two_way_roads=False)
    assert node_chains(lanes) == {(0, 1, 2, 3), (3, 4), (3, 5), (6, 7), (7, 6), (7, 8), (8, 7), (9, 10, 11, 9)}


def test_chain_edges_covers_every_edge_once() -> None:
    rng = np.random.default_rng(1)
    num_nodes = 40
    successors = [sorted({int(v) for v in rng.integers(0, num_nodes, rng.integers(0, 3))} - {u})
                  for u in range(num_nodes)]
    chains = chain_edges(successors)
    edges = [(a, b) for chain in chains for a, b in zip(chain[:-1], chain[1:])]
    assert sorted(edges) == sorted((u, v) for u, outs in enumerate(successors) for v in outs)


def test_densify() -> None:
    points = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0], [3.0, 4.5]])  # a repeated point
    dense = densify(points, 2.0)
    np.testing.assert_allclose(dense, [[0, 0], [1, 4 / 3], [2, 8 / 3], [3, 4], [3, 4.5]])
    with pytest.raises(ValueError):
        load_navmap(Path("unused.json"), spacing=0.0)


def test_navmap_store(tmp_path: Path) -> None:
    write_navmap(tmp_path / "MIA.json")
    store = NavMapStore(tmp_path)
    first = store.centerlines("MIA")
    assert store.centerlines("MIA") is first  # cached on the instance
    assert NavMapStore(tmp_path).centerlines("MIA") is not first  # no global cache
    assert store.cities() == ["MIA"]
    with pytest.raises(DataError, match=r"unknown city 'PIT' \(navmaps available: MIA\)"):
        store.centerlines("PIT")
    with pytest.raises(DataError, match="unknown city"):
        store.centerlines("../MIA")
    with pytest.raises(DataError, match="navmap folder not found"):
        NavMapStore(tmp_path / "absent")


@pytest.mark.parametrize("text, expected", [
    ("{not json", "invalid JSON"),
    ("[1, 2]", "not a node-link graph"),
    ('{"nodes": [], "adjacency": []}', "graph has no nodes"),
    ('{"nodes": [{"id": 0, "x": 0, "y": 0}], "adjacency": []}', "0 adjacency lists for 1 nodes"),
    ('{"nodes": [{"id": 0, "x": "a", "y": 0}], "adjacency": [[]]}', "numeric 'x', 'y'"),
    ('{"nodes": [{"id": 0, "x": 0, "y": 0}], "adjacency": [[{"id": 5}]]}', "without a known node"),
    ('{"directed": false, "nodes": [{"id": 0, "x": 0, "y": 0}], "adjacency": [[]]}', "undirected"),
])
def test_navmap_malformed(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "MIA.json"
    path.write_text(text)
    with pytest.raises(DataError) as caught:
        NavMapStore(tmp_path).centerlines("MIA")
    assert expected in caught.value.problem and caught.value.path == path


# --- directories -------------------------------------------------------------------


def test_read_scenes_skips_bad_files(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_av1(tmp_path / "1234.csv.gz", av1_rows())
    MALFORMED_AV1["nan"][0](tmp_path / "2.csv")
    (tmp_path / "3.csv.gz").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("not a scene")
    with caplog.at_level(logging.WARNING, logger="eqdrive_ros.data.directory"):
        scenes, skipped = read_scenes(tmp_path)
    assert [scene.scene_id for scene in scenes] == ["1234"]
    assert [(s.path.name, s.reason) for s in skipped] == [
        ("2.csv", "line 9: non-finite X 'nan'"), ("3.csv.gz", "empty file")]
    assert all(isinstance(s, SkippedFile) for s in skipped)
    assert sum("skipping" in record.message for record in caplog.records) == 2


def test_list_scene_sources_mixed_tree(tmp_path: Path) -> None:
    (tmp_path / "b").mkdir()
    write_av1(tmp_path / "b" / "1234.csv", av1_rows())
    write_av1(tmp_path / "a.csv", av1_rows())
    write_av2(tmp_path / "b" / "av2" / AV2_ID)
    (tmp_path / ".hidden").mkdir()
    write_av1(tmp_path / ".hidden" / "x.csv", av1_rows())
    sources = list_scene_sources(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in sources] == ["a.csv", "b/1234.csv", f"b/av2/{AV2_ID}"]
    assert list_scene_sources(tmp_path) == sources  # deterministic
    assert list_scene_sources(tmp_path, limit=2) == sources[:2]
    assert [scene.num_observed for scene in map(read_scene, sources)] == [20, 20, 50]
    assert list_scene_sources(tmp_path / "b" / "av2" / AV2_ID) == [tmp_path / "b" / "av2" / AV2_ID]
    with pytest.raises(ValueError):
        list_scene_sources(tmp_path, limit=0)


def test_directory_without_scenes(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("nothing here")
    with pytest.raises(DataError, match="no scenes found"):
        read_scenes(tmp_path)
    with pytest.raises(DataError, match="scene directory not found"):
        read_scenes(tmp_path / "absent")
    with pytest.raises(DataError, match="not a scene file"):
        read_scene(tmp_path / "readme.txt")


# ----------------------------------------------------------------------------------
# (b) real data in ../shared/data
# ----------------------------------------------------------------------------------


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"../shared/data not found: {path} does not exist")
    return path


def spread(items: list[Path], count: int) -> list[Path]:
    """``count`` items evenly spread over ``items`` (deterministic)."""
    return [items[i] for i in np.linspace(0, len(items) - 1, min(count, len(items))).astype(int)]


def test_real_av1_scenes() -> None:
    files = spread(sorted(require(AV1_DIR).glob("*.csv.gz")), NUM_REAL_AV1_SCENES)
    assert len(files) == NUM_REAL_AV1_SCENES
    for path in files:
        scene = read_av1_csv(path)
        agent = scene.focal_index
        assert scene.object_types[agent] == "AGENT" and scene.object_types.count("AGENT") == 1
        assert scene.valid[agent].sum() == AV1_NUM_STEPS
        assert scene.num_observed == AV1_NUM_OBSERVED and scene.has_future
        assert np.isfinite(scene.xy[scene.valid]).all()
        assert scene.city in ("MIA", "PIT")
        assert np.all(np.diff(scene.timestamps) > 0)


def test_real_av1_sample_directory() -> None:
    scenes, skipped = read_scenes(require(AV1_SAMPLE_DIR))
    assert skipped == [] and len(scenes) >= 1
    assert all(scene.valid[scene.focal_index].all() for scene in scenes)


def test_real_av2_scenarios() -> None:
    folders = list_scene_sources(require(AV2_DIR))
    assert len(folders) == NUM_AV2_SCENARIOS
    for folder in folders:
        scene = read_av2_scenario(folder)
        test_split = scene.scene_id.startswith(AV2_TEST_SPLIT_PREFIX)
        assert scene.has_future is not test_split
        assert scene.num_steps == (AV2_NUM_OBSERVED if test_split else AV2_FULL_STEPS)
        assert scene.valid[scene.focal_index].all()
        assert scene.extra["object_category"][scene.focal_index] == 3
        assert np.isfinite(scene.xy[scene.valid]).all()
        assert scene.lanes and all(len(lane.xy) >= 2 for lane in scene.lanes)
        focal = scene.xy[scene.focal_index, scene.num_observed - 1]
        nearest = min(np.hypot(*(lane.xy - focal).T).min() for lane in scene.lanes)
        assert nearest < MAX_MEDIAN_ROAD_DISTANCE_M  # the map covers the focal agent


def test_real_navmaps_near_agents() -> None:
    store = NavMapStore(require(NAVMAP_DIR))
    points = {}
    for city in ("MIA", "PIT"):
        lanes = store.centerlines(city)
        assert len(lanes) > 1000
        points[city] = np.concatenate([lane.xy for lane in lanes])  # [P, 2]
        steps = np.concatenate([np.hypot(*np.diff(lane.xy, axis=0).T) for lane in lanes])
        assert steps.max() <= store.spacing + 1e-9
    distances = []
    for path in spread(sorted(require(AV1_DIR).glob("*.csv.gz")), NUM_NAVMAP_SCENES):
        scene = read_av1_csv(path)
        last = scene.xy[scene.focal_index, scene.num_observed - 1]  # [2]
        distances.append(np.sqrt(((points[scene.city] - last) ** 2).sum(axis=1)).min())
    assert np.median(distances) < MAX_MEDIAN_ROAD_DISTANCE_M


def test_av1_test_split_scene_is_observation_only(tmp_path: Path) -> None:
    from eqdrive_ros.data.synthetic import write_dataset

    (src,) = write_dataset(tmp_path / "syn", 1, seed=2)
    lines = src.read_text().splitlines()
    stamps = sorted({float(line.split(",")[0]) for line in lines[1:]})
    test_split = tmp_path / "7.csv"
    test_split.write_text("\n".join([lines[0]] + [ln for ln in lines[1:] if float(ln.split(",")[0]) <= stamps[19]]))
    scene = read_av1_csv(test_split)
    assert scene.num_steps == scene.num_observed == 20 and not scene.has_future


def test_official_layouts_as_users_unpack_them(tmp_path: Path) -> None:
    """AV1 ``train/data``, ``val/data``, ``test_obs/data`` and AV2 ``train/<id>/``: point
    --data at a split folder and exactly its scenes are found, in a stable order."""
    av1 = tmp_path / "argoverse1"
    for split, names in (("train", ["10", "2", "1"]), ("val", ["7"]), ("test_obs", ["9"])):
        (av1 / split / "data").mkdir(parents=True)
        for name in names:
            write_av1(av1 / split / "data" / f"{name}.csv", av1_rows())
    train = list_scene_sources(av1 / "train")
    assert [p.name for p in train] == ["1.csv", "10.csv", "2.csv"]  # sorted by relative path
    assert [p.name for p in list_scene_sources(av1 / "val")] == ["7.csv"]
    assert list_scene_sources(av1 / "train", limit=2) == train[:2]
    assert len(list_scene_sources(av1)) == 5
    av2 = tmp_path / "av2"
    write_av2(av2 / "train" / AV2_ID)
    write_av2(av2 / "val" / AV2_ID)
    assert list_scene_sources(av2 / "train") == [av2 / "train" / AV2_ID]
    assert read_scene(list_scene_sources(av2 / "val")[0]).num_observed == 50
