"""Lane map readers for the map server (ROS-free): Lanelet2 (the real Karlsruhe example
map, a generated Autoware-style map), Argoverse 1 and 2, format detection, the
reconciliation of a map's successors with the predictor's endpoint rule, bad files."""

from __future__ import annotations

import gzip
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest

from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.data.records import Centerline
from eqdrive_ros.maps import (
    LaneSelector,
    LoadOptions,
    MapError,
    check_links,
    detect_format,
    load_lane_map,
    read_map,
    reconcile,
    resolve,
)
from eqdrive_ros.maps.topology import displace, endpoint_links
from map_helpers import AUTOWARE_OFFSET, LANELET2_EXAMPLE, LANELET2_ORIGIN, autoware_osm

lanelet2 = pytest.importorskip("lanelet2", reason="the lanelet2 wheel (pip install lanelet2==1.2.3) is not installed")

EXAMPLE_OPTIONS = LoadOptions(origin_lat=LANELET2_ORIGIN[0], origin_lon=LANELET2_ORIGIN[1])


@pytest.fixture(scope="module")
def example():
    return load_lane_map(LANELET2_EXAMPLE, EXAMPLE_OPTIONS)


def _routing_graph_links() -> set[tuple[str, str]]:
    """The lanelet2 RoutingGraph's successor links of the example map, computed here
    directly with the library (as its own examples do), by lane id."""
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    raw = gzip.decompress(LANELET2_EXAMPLE.read_bytes())
    with tempfile.NamedTemporaryFile(suffix=".osm") as f:
        f.write(raw)
        f.flush()
        lanelet_map, errors = lanelet2.io.loadRobust(f.name, UtmProjector(Origin(*LANELET2_ORIGIN)))
    assert not errors
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                          lanelet2.traffic_rules.Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lanelet_map, rules)

    def name(ll) -> str:
        return f"{ll.id}:inverted" if ll.inverted() else str(ll.id)

    links = set()
    for ll in lanelet_map.laneletLayer:
        for d in (ll, ll.invert()):
            if rules.canPass(d):
                links.update((name(d), name(f)) for f in graph.following(d, False))
    return links


def test_lanelet2_example_map_lanes_and_routing_graph(example) -> None:
    source = read_map(LANELET2_EXAMPLE, EXAMPLE_OPTIONS)
    assert source.format == "lanelet2" and source.coordinates == "UTM from origin 49, 8.4" and not source.notes
    # 371 lanelets, 328 a vehicle may drive, 60 of them both ways: 388 directed strips.
    assert len(example.lanes) == 388 and not example.dropped
    assert sum(c.lane_id.endswith(":inverted") for c in example.lanes) == 60
    ids = [c.lane_id for c in example.lanes]
    assert len(set(ids)) == len(ids)
    # The map's successors are the RoutingGraph's, link for link.
    by_id = [(c.lane_id, s) for c in example.lanes for s in c.successors]
    assert set(by_id) == _routing_graph_links() and len(by_id) == 378
    # A bidirectional lanelet's two strips are each other reversed.
    forward = {c.lane_id: c.xy for c in source.lanes}
    for lane_id, xy in forward.items():
        if lane_id.endswith(":inverted"):
            np.testing.assert_allclose(xy, forward[lane_id.removesuffix(":inverted")][::-1], atol=1e-9)


def test_lanelet2_example_successors_agree_with_the_endpoint_rule(example) -> None:
    report = example.topology
    assert report is not None
    # Before: the endpoint rule finds all 378 routing-graph links and one more: 45312 ends
    # where 45314 starts (the same bounds, swapped), a ~105 degree turn-back the routing
    # graph rightly does not allow.
    before = report.before
    assert len(before.map_links) == 378 and len(before.agreed) == 378
    assert not before.missing and len(before.extra) == 1
    assert before.agreement == pytest.approx(378 / 379)
    (extra,) = before.extra
    assert (example.lanes[extra[0]].lane_id, example.lanes[extra[1]].lane_id) == ("45312", "45314")
    # After: one junction moved 0.25 m, and the published strips give exactly the graph.
    assert report.after.agreement == 1.0 and not report.after.missing and not report.after.extra
    assert report.separated_junctions == 1 and report.snapped_junctions == 0 and not report.unresolved
    assert report.moved_endpoints == 2 and report.max_shift_m == pytest.approx(0.25)
    # What the predictor builds from the strips (a LaneMap of points only) is the graph.
    lane_map = LaneMap([Centerline(c.lane_id, c.xy) for c in example.lanes])
    derived = {(lane_map.lane_ids[i], lane_map.lane_ids[int(j)]) for i in range(len(lane_map)) for j in lane_map.successors[i]}
    assert derived == {(c.lane_id, s) for c in example.lanes for s in c.successors}
    # Only the two moved endpoints' lanes changed, by at most the shift, near their ends.
    source = {c.lane_id: c.xy for c in read_map(LANELET2_EXAMPLE, EXAMPLE_OPTIONS).lanes}
    changed = [c.lane_id for c in example.lanes if c.xy.shape != source[c.lane_id].shape
               or np.abs(c.xy - source[c.lane_id]).max() > 0]
    assert sorted(changed) == ["45314", "45318"]


def test_autoware_style_map_uses_local_xy(tmp_path: Path) -> None:
    text, expected = autoware_osm(lat=35.68, lon=139.76)  # lat/lon far from the local frame, all alike
    path = tmp_path / "autoware.osm"
    path.write_text(text)
    served = load_lane_map(path)  # no origin needed
    assert served.source.coordinates == "local_x/local_y"
    lanes = {c.lane_id: c for c in served.lanes}
    assert set(lanes) == {"1", "2", "3", "4", "4:inverted", "5"}
    for lane_id, xy in expected.items():
        got = lanes[lane_id].xy
        np.testing.assert_allclose(got[[0, -1]], xy, atol=1e-9)  # exact local coordinates, driving direction
        np.testing.assert_allclose(got[:, 1], xy[0, 1], atol=1e-9)  # straight lanes stay straight
    turn = lanes["3"].xy - np.array(AUTOWARE_OFFSET)
    np.testing.assert_allclose(turn[0], [50.0, 1.75], atol=1e-9)
    np.testing.assert_allclose(turn[-1], [71.75, -20.0], atol=1e-9)
    assert len(turn) > 5 and np.all(np.diff(turn[:, 1]) < 0)  # a curve heading south
    assert set(lanes["1"].successors) == {"2", "3"} and lanes["2"].successors == ("4",)
    assert lanes["4:inverted"].successors == () and lanes["5"].successors == ()
    report = served.topology
    assert report is not None and report.before.agreement == 1.0 and report.after.agreement == 1.0
    assert report.moved_endpoints == 0
    # Also from a gzip file, with an origin given (ignored: the nodes carry local_x/local_y).
    gz = tmp_path / "autoware.osm.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    again = load_lane_map(gz, EXAMPLE_OPTIONS)
    assert [c.lane_id for c in again.lanes] == [c.lane_id for c in served.lanes]
    for a, b in zip(again.lanes, served.lanes):
        np.testing.assert_array_equal(a.xy, b.xy)


def test_lanelet2_problems_are_clear_map_errors(tmp_path: Path) -> None:
    text, _ = autoware_osm()
    partial = tmp_path / "partial.osm"
    partial.write_text(text.replace("<tag k='local_x' v='89000.000000'/>", "", 1))
    cases = {
        partial: "nodes carry local_x/local_y (node",
        tmp_path / "nan.osm": "non-finite local_x/local_y",
        tmp_path / "empty.osm": "not a readable Lanelet2 OSM file",
        tmp_path / "truncated.osm": "not a readable Lanelet2 OSM file",
        tmp_path / "other.osm": "the root element is <foo>",
        tmp_path / "no_lanelets.osm": "no lanelets",
        tmp_path / "bad.osm.gz": "not a gzip file",
    }
    (tmp_path / "nan.osm").write_text(text.replace("v='89000.000000'", "v='nan'"))
    (tmp_path / "empty.osm").write_text("")
    (tmp_path / "truncated.osm").write_text(text[: len(text) // 2])
    (tmp_path / "other.osm").write_text("<foo><bar/></foo>")
    (tmp_path / "no_lanelets.osm").write_text("<osm version='0.6'><node id='1' lat='49' lon='8.4'/></osm>")
    (tmp_path / "bad.osm.gz").write_text("plain text")
    for path, expect in cases.items():
        with pytest.raises(MapError) as err:
            load_lane_map(path, EXAMPLE_OPTIONS)
        assert expect in str(err.value) and str(err.value).startswith(str(path)), str(err.value)
        assert "\n" not in str(err.value)
    with pytest.raises(MapError, match="set origin_lat and origin_lon"):
        load_lane_map(LANELET2_EXAMPLE)
    with pytest.raises(MapError, match="do not project from origin 35, 139.*check origin_lat/origin_lon"):
        load_lane_map(LANELET2_EXAMPLE, LoadOptions(origin_lat=35.0, origin_lon=139.0))
    with pytest.raises(MapError, match="set both origin_lat and origin_lon"):
        load_lane_map(LANELET2_EXAMPLE, LoadOptions(origin_lat=49.0))
    with pytest.raises(MapError, match="is not a latitude"):
        load_lane_map(LANELET2_EXAMPLE, LoadOptions(origin_lat=149.0, origin_lon=8.4))


def test_format_detection(tmp_path: Path) -> None:
    files = {
        "a.osm": "<osm/>", "b.OSM.gz": "<osm/>", "c_lane_centerlines.geojson": "{}",
        "MIA_lane_centerlines.geojson.gz": "{}", "pruned_argoverse_PIT_10314_vector_map.xml": "<ArgoverseVectorMap/>",
        "town.xml": "<?xml version='1.0'?>\n<osm version='0.6'/>", "log_map_archive_x.json": "{}",
        "lanes.json": '{"lane_segments": {}}', "features.json": '{"type": "FeatureCollection"}',
    }
    want = ["lanelet2", "lanelet2", "argoverse1", "argoverse1", "argoverse1", "lanelet2", "argoverse2", "argoverse2",
            "argoverse1"]
    for (name, content), fmt in zip(files.items(), want):
        path = tmp_path / name
        path.write_bytes(gzip.compress(content.encode()) if name.lower().endswith(".gz") else content.encode())
        assert detect_format(path) == fmt, name
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "other.json").write_text("[1, 2]")
    for name in ("notes.txt", "other.json"):
        with pytest.raises(MapError, match="cannot tell the map format.*or set format"):
            resolve(tmp_path / name)
    assert resolve(tmp_path / "notes.txt", "lanelet2") == ("lanelet2", tmp_path / "notes.txt")
    with pytest.raises(MapError, match="map file not found"):
        resolve(tmp_path / "missing.osm")
    with pytest.raises(MapError, match="unknown map format 'opendrive'"):
        resolve(tmp_path / "a.osm", "opendrive")
    scenario = tmp_path / "scenario"
    scenario.mkdir()
    with pytest.raises(MapError, match="Argoverse 2 scenario folder"):
        resolve(scenario)
    (scenario / "log_map_archive_s.json").write_text("{}")
    assert resolve(scenario) == ("argoverse2", scenario / "log_map_archive_s.json")


def _line(x0: float, y0: float, x1: float, y1: float, n: int = 5) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=1)


def test_reconcile_snaps_gaps_and_separates_unwanted_contacts() -> None:
    lanes = [
        Centerline("a", _line(0, 0, 50, 0), ("b",)),
        Centerline("b", _line(50.08, 0, 100, 0), ()),  # the map links a -> b across an 8 cm gap
        Centerline("c", _line(50, 0, 50, -40), ()),  # starts exactly at a's end, but the map says a -> b only
        Centerline("d", _line(0, 10, 50, 10), ()),  # unrelated
    ]
    before = check_links(lanes)
    assert before.missing == {(0, 1)} and before.extra == {(0, 2)}
    out, report = reconcile(lanes)
    assert report.after.agreement == 1.0 and report.after.map_links == {(0, 1)}
    assert report.snapped_junctions == 1 and report.separated_junctions == 1 and not report.unresolved
    assert endpoint_links(out) == {(0, 1)}
    np.testing.assert_array_equal(out[0].xy[-1], out[1].xy[0])  # the snapped junction is one point
    np.testing.assert_array_equal(out[3].xy, lanes[3].xy)  # untouched lanes keep their points
    for new, old in zip(out, lanes):  # points move only within the taper (2 m) of a moved end
        far = np.abs(old.xy[:, 0] - 50.0) > 2.5
        assert new.lane_id == old.lane_id and new.successors == old.successors
        assert np.isin(old.xy[far], new.xy).all(axis=1).all()


def test_reconcile_without_topology_and_unexpressible_junctions() -> None:
    geo = [Centerline("a", _line(0, 0, 10, 0)), Centerline("b", _line(10, 0, 20, 0))]
    out, report = reconcile(geo)
    assert out == geo and report.after.agreement == 1.0 and not report.after.map_links
    # A -> B, A -> C, D -> C, but not D -> B: no set of shared points says that.
    lanes = [
        Centerline("A", _line(0, 0, 10, 0), ("B", "C")), Centerline("D", _line(0, 5, 10, 0), ("C",)),
        Centerline("B", _line(10, 0, 20, 0), ()), Centerline("C", _line(10, 0, 20, 5), ()),
    ]
    _, report = reconcile(lanes)
    assert report.unresolved and "cannot express" in report.unresolved[0]
    assert report.after.extra == {(1, 2)}


def test_displace_moves_only_the_ends_within_the_taper() -> None:
    xy = _line(0, 0, 10, 0, 11)
    out = displace(xy, np.array([0.0, 0.5]), np.array([0.0, 0.0]), taper_m=2.0)
    np.testing.assert_allclose(out[0], [0.0, 0.5])
    np.testing.assert_allclose(out[out[:, 0] >= 2.0], xy[xy[:, 0] >= 2.0])
    np.testing.assert_allclose(out[1], [1.0, 0.25])


def _vector_map_xml(lanes: dict[str, tuple[np.ndarray, list[str]]]) -> str:
    nodes, ways, k = [], [], 0
    for lane_id, (xy, successors) in lanes.items():
        refs = []
        for x, y in xy:
            nodes.append(f'<node id="{k}" x="{x}" y="{y}"/>')
            refs.append(f'<nd ref="{k}"/>')
            k += 1
        tags = "".join(f'<tag k="successor" v="{s}"/>' for s in successors) or '<tag k="successor" v="None"/>'
        ways.append(f'<way lane_id="{lane_id}">{"".join(refs)}{tags}</way>')
    return f"<ArgoverseVectorMap>{''.join(nodes)}{''.join(ways)}</ArgoverseVectorMap>"


def test_argoverse1_vector_map_xml_and_geojson(tmp_path: Path) -> None:
    xml = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    xml.write_text(_vector_map_xml({
        "1": (_line(0, 0, 30, 0), ["2", "3"]), "2": (_line(30, 0, 60, 0), []), "3": (_line(30, 0, 40, -20), []),
        # the other direction, ending 1 cm from where 2 and 3 start: 4 -> 2 is a U-turn (the
        # rule drops it), but 4 -> 3 turns by 63 degrees only: the endpoint rule would take it
        "4": (_line(60, 0.01, 30, 0.01), []),
    }))
    served = load_lane_map(xml)
    assert served.format == "argoverse1" and "PIT" in served.source.coordinates
    report = served.topology
    assert report is not None and report.before.map_links == {(0, 1), (0, 2)} and report.before.extra == {(3, 2)}
    assert report.after.agreement == 1.0 and report.separated_junctions == 1 and report.moved_endpoints == 1
    assert np.hypot(*(served.lanes[3].xy[-1] - [30, 0.01])) == pytest.approx(0.25)
    geojson = tmp_path / "PIT_lane_centerlines.geojson"
    geojson.write_text(json.dumps({"type": "FeatureCollection", "city": "PIT", "features": [
        {"type": "Feature", "properties": {"lane_id": 7}, "geometry": {"type": "LineString", "coordinates": [[0, 0], [5, 0]]}},
        {"type": "Feature", "properties": {"lane_id": 8}, "geometry": {"type": "LineString", "coordinates": [[1, 1], [1, 1]]}},
    ]}))
    served = load_lane_map(geojson)
    assert served.topology is None and [c.lane_id for c in served.lanes] == ["7"] and served.dropped == ("8",)
    assert "no successors in the map" in served.summary()
    bad = tmp_path / "MIA_lane_centerlines.geojson"
    bad.write_text('{"type": "FeatureCollection", "features": []}')
    with pytest.raises(MapError, match="no lane features"):
        load_lane_map(bad)
    with pytest.raises(MapError, match="cannot tell the city"):
        (tmp_path / "lanes.xml").write_text("<ArgoverseVectorMap/>")
        load_lane_map(tmp_path / "lanes.xml")


def test_argoverse2_maps_agree_with_the_endpoint_rule(shared_data: Path) -> None:
    archives = sorted((shared_data / "argoverse2" / "forecasting").glob("*/log_map_archive_*.json"))
    assert len(archives) == 9
    links = 0
    for archive in archives:
        served = load_lane_map(archive.parent)  # the scenario folder
        source = read_map(archive)
        assert served.format == "argoverse2" and served.topology is not None
        assert served.topology.before.agreement == 1.0 and served.topology.moved_endpoints == 0
        assert [c.lane_id for c in served.lanes] == [c.lane_id for c in source.lanes]
        for a, b in zip(served.lanes, source.lanes):
            np.testing.assert_array_equal(a.xy, b.xy)
        links += len(served.topology.before.map_links)
    assert links == 545


def test_argoverse2_bad_archive(tmp_path: Path) -> None:
    path = tmp_path / "log_map_archive_x.json"
    path.write_text('{"lane_segments": {"1": {"id": 1, "centerline": [{"x": 0, "y": 0}]}}}')
    with pytest.raises(MapError, match="lane 1: centerline needs at least 2 points"):
        load_lane_map(path)
    path.write_text('{"drivable_areas": {}}')
    with pytest.raises(MapError, match="no 'lane_segments' object"):
        load_lane_map(path)
    path.write_text('{"lane_segments": {}}')
    with pytest.raises(MapError, match="no lane segments"):
        load_lane_map(path)
    path.write_text("{not json")
    with pytest.raises(MapError, match="invalid JSON"):
        load_lane_map(path)


def test_lane_selector_is_exact(example) -> None:
    selector = LaneSelector(example.lanes)
    x, y = example.lanes[100].xy[0]
    for radius in (5.0, 50.0, 200.0):
        got = selector.within(x, y, radius)
        want = []
        for i, c in enumerate(example.lanes):
            a, b = c.xy[:-1], c.xy[1:]
            ab = b - a
            u = np.clip(((np.array([x, y]) - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
            if np.hypot(*(a + ab * u[:, None] - [x, y]).T).min() <= radius:
                want.append(i)
        assert got.tolist() == want
    assert len(selector.within(-1e6, -1e6, 100.0)) == 0


def test_maps_module_prints_the_agreement(capsys: pytest.CaptureFixture[str]) -> None:
    from eqdrive_ros.maps.__main__ import main

    assert main([str(LANELET2_EXAMPLE), "--origin", "49.0", "8.4"]) == 0
    out = capsys.readouterr().out
    assert "388 lanes" in out and "before 378 of 379 successor links agree (99.7 %" in out
    assert "published: 378 of 378 successor links agree (100.0 %" in out
    assert main([str(LANELET2_EXAMPLE)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "set origin_lat and origin_lon" in err and "\n" not in err
