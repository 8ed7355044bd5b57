"""Tests of the Argoverse 1 HD map readers (GeoJSON, vector-map XML), the map-folder
loader that detects the kind of map, and AV2 lane successors.

Small files are written into ``tmp_path``; the tests on the real data in
``../shared/data`` skip, saying why, when it is absent.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.data.argoverse2 import read_av2_map
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.hd_map import (
    LaneAttributes,
    read_geojson_centerlines,
    read_vector_map_xml,
    read_vector_map_xml_with_attributes,
    vector_map_city,
)
from eqdrive_ros.data.map_store import MapStore
from eqdrive_ros.data.synthetic import write_navmap
from eqdrive_ros.training.samples import cache_key

XML_NAME = "pruned_argoverse_MIA_10316_vector_map.xml"
REAL_LANE_COUNTS = {"MIA": 12_574, "PIT": 4_952}
ENDPOINT_TOLERANCE_M = 0.01
MIN_CONNECTED_FRACTION = 0.95

# A junction in the official schema: approach 101 (right neighbour 104) splits into 102
# (straight, through the intersection, into 105) and 103 (left turn); 104 has no
# successor tag at all, 105 one with the value "None".
VECTOR_MAP_XML = """<?xml version="1.0" encoding="utf-8"?>
<ArgoverseVectorMap>
  <node id="0" x="0.0" y="0.0" />
  <node id="1" x="10.0" y="0.0" />
  <node id="2" x="20.0" y="0.0" height="1.5" />
  <node id="3" x="30.0" y="0.0" />
  <node id="4" x="25.0" y="2.0" />
  <node id="5" x="28.0" y="8.0" />
  <node id="6" x="0.0" y="-3.5" />
  <node id="7" x="20.0" y="-3.5" />
  <node id="8" x="40.0" y="0.0" />
  <way lane_id="101">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="104" />
    <nd ref="0" />
    <nd ref="1" />
    <nd ref="2" />
    <tag k="successor" v="102" />
    <tag k="successor" v="103" />
  </way>
  <way lane_id="102">
    <tag k="has_traffic_control" v="True" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="2" />
    <nd ref="3" />
    <tag k="predecessor" v="101" />
    <tag k="successor" v="105" />
  </way>
  <way lane_id="103">
    <tag k="has_traffic_control" v="True" />
    <tag k="turn_direction" v="LEFT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="2" />
    <nd ref="4" />
    <nd ref="5" />
    <tag k="predecessor" v="101" />
  </way>
  <way lane_id="104">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="101" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="6" />
    <nd ref="7" />
  </way>
  <way lane_id="105">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="3" />
    <nd ref="8" />
    <tag k="predecessor" v="102" />
    <tag k="successor" v="None" />
  </way>
</ArgoverseVectorMap>
"""


def geojson_document(city: str | None = "PIT") -> dict:
    features = [
        {"type": "Feature", "properties": {"lane_id": 7}, "geometry": {
            "type": "LineString", "coordinates": [[0.0, 0.0], [5.0, 0.0], [10.0, 1.0]]}},
        {"type": "Feature", "properties": {"lane_id": 8}, "geometry": {
            "type": "LineString", "coordinates": [[10.0, 1.0, 0.5], [12, 6]]}},  # z dropped, ints ok
    ]
    document: dict = {"type": "FeatureCollection", "features": features}
    if city is not None:
        document["city"] = city
    return document


def write_geojson(path: Path, document: object, compress: bool | None = None) -> Path:
    raw = json.dumps(document).encode()
    compress = path.name.endswith(".gz") if compress is None else compress
    path.write_bytes(gzip.compress(raw) if compress else raw)
    return path


def write_xml(path: Path, text: str = VECTOR_MAP_XML) -> Path:
    path.write_text(text)
    return path


# --- GeoJSON ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["PIT_lane_centerlines.geojson", "PIT_lane_centerlines.geojson.gz"])
def test_geojson_plain_and_gzip(tmp_path: Path, name: str) -> None:
    city, lanes = read_geojson_centerlines(write_geojson(tmp_path / name, geojson_document()))
    assert city == "PIT"
    assert [lane.lane_id for lane in lanes] == ["7", "8"]
    assert lanes[0].xy.dtype == np.float64 and lanes[0].xy.shape == (3, 2)
    np.testing.assert_array_equal(lanes[1].xy, [[10.0, 1.0], [12.0, 6.0]])
    assert all(lane.successors is None for lane in lanes)


def test_geojson_city_from_file_name(tmp_path: Path) -> None:
    path = write_geojson(tmp_path / "MIA_lane_centerlines.geojson.gz", geojson_document(city=None))
    assert read_geojson_centerlines(path)[0] == "MIA"


def _feature(document: dict, index: int) -> dict:
    return document["features"][index]


def _set(document: dict, change) -> dict:
    change(document)
    return document


BAD_GEOJSON = {
    "invalid JSON": (b"{\"type\": \"FeatureCollection\", ", "invalid JSON"),
    "not a FeatureCollection": ({"type": "Feature"}, "FeatureCollection"),
    "features not a list": ({"type": "FeatureCollection", "features": {}}, "features"),
    "no features": ({"type": "FeatureCollection", "features": []}, "no lane features"),
    "bad city": (_set(geojson_document(), lambda d: d.update(city=["MIA"])), "city"),
    "no lane_id": (_set(geojson_document(), lambda d: _feature(d, 1)["properties"].pop("lane_id")),
                   "feature 1"),
    "bool lane_id": (_set(geojson_document(), lambda d: _feature(d, 1)["properties"].update(lane_id=True)),
                     "feature 1"),
    "no properties": (_set(geojson_document(), lambda d: _feature(d, 0).pop("properties")), "feature 0"),
    "duplicate lane id": (_set(geojson_document(), lambda d: _feature(d, 1)["properties"].update(lane_id=7)),
                          "feature 1 (lane 7): duplicate"),
    "non-LineString": (_set(geojson_document(), lambda d: _feature(d, 1)["geometry"].update(
        type="MultiLineString")), "feature 1 (lane 8): geometry is 'MultiLineString'"),
    "no geometry": (_set(geojson_document(), lambda d: _feature(d, 0).update(geometry=None)), "lane 7"),
    "one point": (_set(geojson_document(), lambda d: _feature(d, 1)["geometry"].update(coordinates=[[1.0, 2.0]])),
                  "feature 1 (lane 8): a LineString needs at least 2 points"),
    "string coordinate": (_set(geojson_document(), lambda d: _feature(d, 0)["geometry"]["coordinates"][2].__setitem__(
        0, "10.0")), "feature 0 (lane 7): point 2 is not a numeric"),
    "short position": (_set(geojson_document(), lambda d: _feature(d, 0)["geometry"]["coordinates"].__setitem__(
        1, [5.0])), "point 1"),
    "NaN coordinate": (_set(geojson_document(), lambda d: _feature(d, 1)["geometry"]["coordinates"][1].__setitem__(
        1, float("nan"))), "feature 1 (lane 8): point 1 has non-finite"),
    "infinite coordinate": (_set(geojson_document(), lambda d: _feature(d, 0)["geometry"]["coordinates"][0].__setitem__(
        0, float("inf"))), "point 0 has non-finite"),
}


@pytest.mark.parametrize("case", sorted(BAD_GEOJSON))
@pytest.mark.parametrize("suffix", [".geojson", ".geojson.gz"])
def test_bad_geojson_raises_data_error_naming_the_file(tmp_path: Path, case: str, suffix: str) -> None:
    content, expected = BAD_GEOJSON[case]
    path = tmp_path / f"PIT_bad{suffix}"
    raw = content if isinstance(content, bytes) else json.dumps(content).encode()
    path.write_bytes(gzip.compress(raw) if suffix.endswith(".gz") else raw)
    with pytest.raises(DataError) as info:
        read_geojson_centerlines(path)
    assert path.name in str(info.value) and expected in str(info.value)


def test_bad_geojson_files(tmp_path: Path) -> None:
    cases = {
        "missing.geojson": (None, "not found"),
        "plain_named.geojson.gz": (json.dumps(geojson_document()).encode(), "not a gzip file"),
        "truncated.geojson.gz": (gzip.compress(json.dumps(geojson_document()).encode())[:40], "corrupt gzip"),
    }
    for name, (raw, expected) in cases.items():
        path = tmp_path / name
        if raw is not None:
            path.write_bytes(raw)
        with pytest.raises(DataError) as info:
            read_geojson_centerlines(path)
        assert name in str(info.value) and expected in str(info.value), name


# --- vector-map XML -----------------------------------------------------------------


def test_vector_map_xml_lanes_successors_and_attributes(tmp_path: Path) -> None:
    path = write_xml(tmp_path / XML_NAME)
    city, lanes, attributes = read_vector_map_xml_with_attributes(path)
    assert city == "MIA"
    assert [lane.lane_id for lane in lanes] == ["101", "102", "103", "104", "105"]
    by_id = {lane.lane_id: lane for lane in lanes}
    np.testing.assert_array_equal(by_id["101"].xy, [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    np.testing.assert_array_equal(by_id["103"].xy, [[20.0, 0.0], [25.0, 2.0], [28.0, 8.0]])
    assert by_id["101"].xy.dtype == np.float64
    assert {k: lane.successors for k, lane in by_id.items()} == {
        "101": ("102", "103"), "102": ("105",), "103": (), "104": (), "105": ()}
    assert attributes["101"] == LaneAttributes(
        predecessors=(), l_neighbor_id=None, r_neighbor_id="104", turn_direction=None,
        is_intersection=False, has_traffic_control=False)
    assert attributes["103"] == LaneAttributes(
        predecessors=("101",), l_neighbor_id=None, r_neighbor_id=None, turn_direction="LEFT",
        is_intersection=True, has_traffic_control=True)
    assert attributes["104"].l_neighbor_id == "101"
    assert attributes["102"].predecessors == ("101",) and attributes["102"].is_intersection
    # every successor's first point is its predecessor's last point
    for lane in lanes:
        for successor in lane.successors or ():
            np.testing.assert_array_equal(by_id[successor].xy[0], lane.xy[-1])
    assert read_vector_map_xml(path)[1][0].successors == ("102", "103")
    with pytest.raises(AttributeError):
        attributes["101"].is_intersection = True  # type: ignore[misc]


def test_vector_map_city_from_file_name() -> None:
    assert vector_map_city(Path("pruned_argoverse_PIT_10314_vector_map.xml")) == "PIT"
    assert vector_map_city(Path("MIA_vector_map.xml")) == "MIA"
    with pytest.raises(DataError, match="city"):
        vector_map_city(Path("map.xml"))


def _way(body: str, lane_id: str = 'lane_id="201"') -> str:
    return VECTOR_MAP_XML.replace("</ArgoverseVectorMap>", f"<way {lane_id}>{body}</way></ArgoverseVectorMap>")


BAD_XML = {
    "malformed": (VECTOR_MAP_XML[:-40], "malformed XML"),
    "not XML": ("lane_id,x,y\n1,2,3\n", "malformed XML"),
    "unknown node ref": (_way('<nd ref="0" /><nd ref="99" />'), "lane 201: unknown node ref '99'"),
    "way without lane_id": (_way('<nd ref="0" /><nd ref="1" />', lane_id='id="5"'), "no lane_id"),
    "one node": (_way('<nd ref="0" />'), "lane 201: 1 <nd> nodes"),
    "duplicate lane id": (_way('<nd ref="0" /><nd ref="1" />', lane_id='lane_id="101"'), "lane 101: duplicate"),
    "bad boolean": (_way('<nd ref="0" /><nd ref="1" /><tag k="is_intersection" v="maybe" />'),
                    "lane 201: is_intersection is 'maybe'"),
    "duplicate node": (VECTOR_MAP_XML.replace('<node id="1" ', '<node id="0" '), "duplicate node id '0'"),
    "node without id": (VECTOR_MAP_XML.replace('<node id="1" ', '<node '), "without id"),
    "non-numeric x": (VECTOR_MAP_XML.replace('x="10.0"', 'x="ten"'), "node '1': x, y must be numbers"),
    "missing y": (VECTOR_MAP_XML.replace('x="10.0" y="0.0"', 'x="10.0"'), "node '1'"),
    "non-finite x": (VECTOR_MAP_XML.replace('x="10.0"', 'x="nan"'), "node '1': non-finite"),
    "no ways": ('<?xml version="1.0"?><ArgoverseVectorMap><node id="0" x="0" y="0" /></ArgoverseVectorMap>',
                "no lanes"),
}


@pytest.mark.parametrize("case", sorted(BAD_XML))
def test_bad_vector_map_raises_data_error_naming_the_file(tmp_path: Path, case: str) -> None:
    text, expected = BAD_XML[case]
    path = write_xml(tmp_path / XML_NAME, text)
    with pytest.raises(DataError) as info:
        read_vector_map_xml(path)
    assert XML_NAME in str(info.value) and expected in str(info.value)


def test_vector_map_missing_file_and_bad_name(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=f"{XML_NAME}: vector-map file not found"):
        read_vector_map_xml(tmp_path / XML_NAME)
    with pytest.raises(DataError, match="lanes.xml: cannot tell the city"):
        read_vector_map_xml(write_xml(tmp_path / "lanes.xml"))


# --- MapStore -----------------------------------------------------------------------


def test_map_store_hd_xml_folder(tmp_path: Path) -> None:
    path = write_xml(tmp_path / XML_NAME)
    store = MapStore(tmp_path)
    assert store.kind == "hd" and store.cities() == ["MIA"] and store.files() == [path]
    lanes = store.centerlines("MIA")
    assert len(lanes) == 5 and lanes[0].successors == ("102", "103")
    assert store.centerlines("MIA") is lanes  # cached


def test_map_store_hd_geojson_folder_with_two_cities(tmp_path: Path) -> None:
    pit = write_geojson(tmp_path / "PIT_lane_centerlines.geojson.gz", geojson_document("PIT"))
    mia = write_xml(tmp_path / XML_NAME)
    (tmp_path / "README.txt").write_text("not a map")
    store = MapStore(tmp_path)
    assert store.kind == "hd"
    assert store.cities() == ["MIA", "PIT"]
    assert store.files() == sorted([pit, mia])
    assert [lane.lane_id for lane in store.centerlines("PIT")] == ["7", "8"]
    assert store.centerlines("PIT") is store.centerlines("PIT")
    assert len(store.centerlines("MIA")) == 5
    with pytest.raises(DataError) as info:
        store.centerlines("WDC")
    assert "unknown city 'WDC'" in str(info.value) and "MIA, PIT" in str(info.value)


def test_map_store_single_file(tmp_path: Path) -> None:
    path = write_geojson(tmp_path / "x.geojson", geojson_document("MIA"))
    store = MapStore(path)
    assert store.kind == "hd" and store.cities() == ["MIA"] and store.files() == [path]
    assert len(store.centerlines("MIA")) == 2
    assert MapStore(write_xml(tmp_path / XML_NAME)).cities() == ["MIA"]
    with pytest.raises(DataError, match="not an HD map file"):
        MapStore(write_geojson(tmp_path / "MIA.json", geojson_document()))


def test_map_store_navmap_folder(tmp_path: Path) -> None:
    path = write_navmap(tmp_path / "navmap")
    store = MapStore(tmp_path / "navmap")
    assert store.kind == "navmap"
    assert store.cities() == [path.stem] and store.files() == [path]
    lanes = store.centerlines(path.stem)
    assert lanes and all(lane.successors is None for lane in lanes)
    assert store.centerlines(path.stem) is lanes
    with pytest.raises(DataError, match="unknown city 'MIA'"):
        store.centerlines("MIA")


def test_map_store_prefers_hd_files_over_navmap(tmp_path: Path) -> None:
    write_navmap(tmp_path)
    xml = write_xml(tmp_path / XML_NAME)
    store = MapStore(tmp_path)
    assert store.kind == "hd" and store.files() == [xml] and store.cities() == ["MIA"]


def test_map_store_empty_and_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no maps here")
    with pytest.raises(DataError) as info:
        MapStore(tmp_path)
    message = str(info.value)
    assert str(tmp_path) in message and ".geojson" in message and "vector_map" in message and "<CITY>.json" in message
    with pytest.raises(DataError, match="map folder not found"):
        MapStore(tmp_path / "absent")


def test_map_store_two_files_for_one_city(tmp_path: Path) -> None:
    write_xml(tmp_path / XML_NAME)
    write_geojson(tmp_path / "MIA_lane_centerlines.geojson", geojson_document("MIA"))
    store = MapStore(tmp_path)
    with pytest.raises(DataError, match="two map files for city MIA"):
        store.cities()


def test_map_store_bad_file_names_the_file(tmp_path: Path) -> None:
    (tmp_path / "PIT_lane_centerlines.geojson.gz").write_bytes(b"not gzip")
    with pytest.raises(DataError, match="PIT_lane_centerlines.geojson.gz: not a gzip file"):
        MapStore(tmp_path).cities()


def test_cache_key_hashes_the_map_files(tmp_path: Path) -> None:
    write_navmap(tmp_path / "navmap")
    (tmp_path / "hd").mkdir()
    write_xml(tmp_path / "hd" / XML_NAME)
    cfg = SceneConfig()
    navmap_key, hd_key = cache_key([], tmp_path / "navmap", cfg), cache_key([], tmp_path / "hd", cfg)
    assert navmap_key != hd_key != cache_key([], None, cfg)
    write_xml(tmp_path / "hd" / XML_NAME, VECTOR_MAP_XML + "\n")  # size changes
    assert cache_key([], tmp_path / "hd", cfg) != hd_key


# --- AV2 successors -----------------------------------------------------------------


def test_av2_map_successors_written(tmp_path: Path) -> None:
    segments = {
        "1": {"id": 1, "centerline": [{"x": 0, "y": 0, "z": 0}, {"x": 1, "y": 0, "z": 0}], "successors": [2, 3]},
        "2": {"id": 2, "centerline": [{"x": 1, "y": 0, "z": 0}, {"x": 2, "y": 0, "z": 0}], "successors": []},
        "3": {"id": 3, "centerline": [{"x": 1, "y": 0, "z": 0}, {"x": 1, "y": 1, "z": 0}]},
    }
    path = tmp_path / "log_map_archive_x.json"
    path.write_text(json.dumps({"lane_segments": segments}))
    assert [lane.successors for lane in read_av2_map(path)] == [("2", "3"), (), None]
    segments["2"]["successors"] = 4
    path.write_text(json.dumps({"lane_segments": segments}))
    with pytest.raises(DataError, match="log_map_archive_x.json: lane 2: 'successors'"):
        read_av2_map(path)


def test_av2_map_successors_real(shared_data: Path) -> None:
    paths = sorted((shared_data / "argoverse2" / "forecasting").glob("*/log_map_archive_*.json"))
    if not paths:
        pytest.skip(f"no AV2 log_map_archive_*.json under {shared_data / 'argoverse2' / 'forecasting'}")
    with_successors = 0
    for path in paths:
        segments = json.loads(path.read_text())["lane_segments"]
        lanes = read_av2_map(path)
        assert len(lanes) == len(segments)
        for lane in lanes:
            expected = tuple(str(s) for s in segments[lane.lane_id]["successors"])
            assert lane.successors == expected
            with_successors += bool(lane.successors)
    assert with_successors > 0


# --- the real Argoverse 1 HD map ----------------------------------------------------


def test_real_geojson_hd_map(shared_data: Path) -> None:
    folder = shared_data / "argoverse1" / "hd_map"
    if not folder.is_dir():
        pytest.skip(f"Argoverse 1 HD map not found at {folder}")
    store = MapStore(folder)
    assert store.kind == "hd" and store.cities() == ["MIA", "PIT"]
    for city, count in REAL_LANE_COUNTS.items():
        lanes = store.centerlines(city)
        assert len(lanes) == count
        assert len({lane.lane_id for lane in lanes}) == count
        assert all(lane.xy.ndim == 2 and lane.xy.shape[1] == 2 and len(lane.xy) >= 2 for lane in lanes)
        assert all(np.isfinite(lane.xy).all() for lane in lanes)
        starts = np.array([lane.xy[0] for lane in lanes])  # [L, 2]
        ends = np.array([lane.xy[-1] for lane in lanes])  # [L, 2]
        distance, index = cKDTree(starts).query(ends, k=2)  # [L, 2]: the own start may be nearest
        own = index == np.arange(count)[:, None]
        other = np.where(own[:, 0], distance[:, 1], distance[:, 0])  # nearest start of another lane
        connected = float((other < ENDPOINT_TOLERANCE_M).mean())
        assert connected >= MIN_CONNECTED_FRACTION, f"{city}: only {connected:.1%} of lane ends connect"
