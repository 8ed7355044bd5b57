"""The map server over real DDS on localhost, started through its executable.

* Lanelet2 (the real Karlsruhe example map): map_server and predictor side by side with
  their defaults (no remapping), a tracker driving cars along lanelets in real time, and
  forecasts that follow the lanelets.
* The ego input: lanes within radius_m, republished after the ego moved republish_m.
* A generated Autoware-style map (local_x / local_y).
* Argoverse 1 (real scenes and HD map, ../shared/data): the lanes the map server serves
  around a scene are the scene bag's own lanes, and the predictor gives the same
  predictions from either (to 1e-5 m).
* Bad map files: one clear line on stderr, exit 1.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

from eqdrive_ros.client import decode_predictions
from eqdrive_ros.maps import LaneSelector, LoadOptions, load_lane_map
from eqdrive_ros.ros.decoders import MarkerFields, decode_marker_array
from map_helpers import LANELET2_EXAMPLE, LANELET2_ORIGIN, autoware_osm, distance_to_lanes, straight_drives
from ros_harness import PREFIX, NodeProcess, RosHarness

pytest.importorskip("lanelet2", reason="the lanelet2 wheel (pip install lanelet2==1.2.3) is not installed")

MAP_SERVER = PREFIX / "lib" / "eqdrive_ros" / "map_server"  # what `ros2 run eqdrive_ros map_server` runs
NS = 1_000_000_000
STEP_NS = NS // 10
CENTERLINES = "/eqdrive_predictor/input/centerlines"  # both nodes' default
EGO = "/eqdrive_map_server/input/ego"
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
START_TIMEOUT_S = 120.0  # the predictor loads the shipped model and runs a warm-up cycle on a loaded machine
ORIGIN_ARGS = ("-p", f"origin_lat:={LANELET2_ORIGIN[0]}", "-p", f"origin_lon:={LANELET2_ORIGIN[1]}")
MARKER_ADD, MARKER_DELETEALL, MARKER_LINE_STRIP = 0, 3, 4


class MapServerProcess(NodeProcess):
    """The map server started through its installed executable."""

    def __init__(self, *ros_args: str, log: Path) -> None:
        self.log_path = log
        self._log = open(log, "w")
        cmd = [str(MAP_SERVER), "--ros-args", *ros_args]
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ))


class LaneListener:
    """Every centerline MarkerArray on a topic, raw (CDR bytes) and decoded."""

    def __init__(self, harness: RosHarness, topic: str = CENTERLINES) -> None:
        self.raw: list[bytes] = []
        harness.node.create_subscription(MarkerArray, topic, self.raw.append, LATCHED, raw=True)

    def markers(self, index: int = -1) -> list[MarkerFields]:
        return decode_marker_array(self.raw[index])


def _lanes_of(markers: list[MarkerFields]) -> dict[str, np.ndarray]:
    """text (lane id) -> [n, 2] points of the LINE_STRIP ADDs after the leading DELETEALL."""
    assert markers[0].action == MARKER_DELETEALL
    assert all(m.action == MARKER_ADD and m.type == MARKER_LINE_STRIP for m in markers[1:])
    return {m.text: m.points[:, :2] for m in markers[1:]}


def _odometry(t_ns: int, x: float, y: float, child: str, frame: str = "map") -> Odometry:
    m = Odometry()
    m.header.frame_id = frame
    m.header.stamp = Time(sec=t_ns // NS, nanosec=t_ns % NS)
    m.child_frame_id = child
    m.pose.pose.position.x = float(x)
    m.pose.pose.position.y = float(y)
    m.pose.pose.orientation.w = 1.0
    return m


def _send_ego_until(harness: RosHarness, ego, xy: np.ndarray, done, timeout_s: float = 10.0,
                    stamp_ns: int | None = None) -> bool:
    """The map server's ego input is best effort: send the same pose again until ``done()``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ego.publish(_odometry(time.time_ns() if stamp_ns is None else stamp_ns, *xy, child="base_link"))
        if harness.spin_until(done, 0.3):
            return True
    return False


def test_executable_is_in_the_ament_lib_dir() -> None:
    assert os.access(MAP_SERVER, os.X_OK), "pip/dev install must provide <prefix>/lib/eqdrive_ros/map_server"


def test_lanelet2_map_server_and_predictor_forecasts_follow_the_lanelets(tmp_path: Path) -> None:
    served = load_lane_map(LANELET2_EXAMPLE, LoadOptions(origin_lat=LANELET2_ORIGIN[0], origin_lon=LANELET2_ORIGIN[1]))
    drives = straight_drives(served.lanes, count=5, speed=8.0)
    assert len(drives) == 5
    server = MapServerProcess("-p", f"map_path:={LANELET2_EXAMPLE}", *ORIGIN_ARGS, log=tmp_path / "map_server.log")
    predictor = NodeProcess("-p", "backend:=torch", log=tmp_path / "predictor.log")  # the shipped model
    harness = RosHarness("eqdrive_test_lanelet2")
    try:
        node = harness.node
        lanes = LaneListener(harness)
        tracks = node.create_publisher(Odometry, "/eqdrive_predictor/input/tracks", RELIABLE)
        predictions: list[bytes] = []
        node.create_subscription(MarkerArray, "/eqdrive_predictor/output/predictions", predictions.append, 50,
                                 raw=True)
        diagnostics: list[DiagnosticArray] = []
        node.create_subscription(DiagnosticArray, "/diagnostics", diagnostics.append, 50)

        def lanes_in_predictor() -> str | None:
            for msg in reversed(diagnostics):
                for status in msg.status:
                    if status.name.startswith("eqdrive_predictor"):
                        return {kv.key: kv.value for kv in status.values}.get("lanes")
            return None

        up = harness.spin_until(lambda: bool(lanes.raw) and tracks.get_subscription_count() > 0
                                and lanes_in_predictor() == str(len(served.lanes)), START_TIMEOUT_S)
        assert up, f"no map in the predictor\n{server.output()}\n{predictor.output()}"
        # What the map server published is the loaded map: key (ns, id) = ("lanes", index),
        # text = the lanelet id, points = the reconciled centerlines, frame "map".
        markers = lanes.markers()
        assert [(m.ns, m.id) for m in markers[1:]] == [("lanes", i) for i in range(len(served.lanes))]
        assert all(m.frame_id == "map" for m in markers)
        published = _lanes_of(markers)
        assert list(published) == [c.lane_id for c in served.lanes]
        for c in served.lanes:
            np.testing.assert_array_equal(published[c.lane_id], c.xy)
        assert "378 of 379 successor links agree" in server.output()
        assert "378 of 378 successor links agree (100.0 %" in server.output()

        # A tracker: 5 cars at 8 m/s along straight stretches of lanelet chains, 20 steps at 10 Hz.
        start = (time.time_ns() // STEP_NS + 1) * STEP_NS
        for k in range(20):
            t = start + k * STEP_NS
            harness.spin_until(lambda: time.time_ns() >= t, 1.0)
            for j, drive in enumerate(drives):
                tracks.publish(_odometry(t, *drive.at(k), child=f"car{j}"))
        last = start + 19 * STEP_NS
        ids = {f"car{j}" for j in range(len(drives))}

        def forecast():
            for raw in reversed(predictions):
                pred = decode_predictions(raw)
                if pred.stamp_ns == last and set(pred.track_ids) == ids:
                    return pred
            return None

        assert harness.spin_until(lambda: forecast() is not None, 20.0), predictor.output()
        pred = forecast()
    finally:
        harness.close()
        server_code, _ = server.stop()
        predictor_code, _ = predictor.stop()
    assert server_code == 0 and predictor_code == 0
    for j, drive in enumerate(drives):
        a = pred.track_ids.index(f"car{j}")
        np.testing.assert_allclose(pred.xy[a, :, 0], [drive.at(19)] * pred.xy.shape[1], atol=1e-6)
        at_3s = pred.xy[a, :, 30]  # [H, 2]
        truth = drive.at(19 + 30)  # still on its lanelet chain, straight ahead
        errors = np.hypot(*(at_3s - truth).T)
        best = int(np.argmin(errors))
        print(f"car{j}: best mode {errors[best]:.2f} m from the car at 3 s, "
              f"{distance_to_lanes(at_3s[best], served.lanes):.2f} m from a centerline")
        assert errors[best] < 2.0, f"car{j} on {drive.lane_ids}: best mode {errors[best]:.2f} m from the lane at 3 s"
        assert distance_to_lanes(at_3s[best], served.lanes) < 2.0


def test_ego_radius_and_republish(tmp_path: Path) -> None:
    served = load_lane_map(LANELET2_EXAMPLE, LoadOptions(origin_lat=LANELET2_ORIGIN[0], origin_lon=LANELET2_ORIGIN[1]))
    selector = LaneSelector(served.lanes)
    radius, republish = 100.0, 30.0
    server = MapServerProcess("-p", f"map_path:={LANELET2_EXAMPLE}", *ORIGIN_ARGS, "-p", f"radius_m:={radius}",
                              "-p", f"republish_m:={republish}", "-r", "__ns:=/ego_test",
                              "-p", "centerlines_topic:=/ego_test/centerlines", log=tmp_path / "map_server.log")
    harness = RosHarness("eqdrive_test_ego")
    try:
        lanes = LaneListener(harness, "/ego_test/centerlines")
        ego = harness.node.create_publisher(Odometry, f"/ego_test{EGO}", RELIABLE)
        assert harness.spin_until(lambda: bool(lanes.raw) and ego.get_subscription_count() > 0, 30.0), server.output()
        assert len(lanes.markers()) == 1 + len(served.lanes)  # no ego yet: the whole map
        a = served.lanes[0].xy[0]
        assert _send_ego_until(harness, ego, a, lambda: len(lanes.raw) >= 2), server.output()
        near_a = [served.lanes[i].lane_id for i in selector.within(*a, radius)]
        assert 0 < len(near_a) < len(served.lanes)
        assert list(_lanes_of(lanes.markers())) == near_a
        # Moved less than republish_m: nothing new; in another frame: dropped.
        heading = served.lanes[0].xy[-1] - a
        heading /= np.hypot(*heading)
        for _ in range(3):  # best effort: a few times each
            ego.publish(_odometry(time.time_ns(), *(a + 10.0 * heading), child="base_link"))
            ego.publish(_odometry(time.time_ns(), *(a + 90.0 * heading), child="base_link", frame="odom"))
            harness.spin_for(0.5)
        assert len(lanes.raw) == 2
        # Moved farther than republish_m: the lanes around the new position replace the old.
        b = a + 60.0 * heading
        assert _send_ego_until(harness, ego, b, lambda: len(lanes.raw) >= 3), server.output()
        near_b = [served.lanes[i].lane_id for i in selector.within(*b, radius)]
        assert near_b != near_a and list(_lanes_of(lanes.markers())) == near_b
        # A late joiner gets the newest set (transient_local).
        late = RosHarness("eqdrive_test_ego_late")
        try:
            late_lanes = LaneListener(late, "/ego_test/centerlines")
            assert late.spin_until(lambda: bool(late_lanes.raw), 10.0)
            assert list(_lanes_of(late_lanes.markers())) == near_b
        finally:
            late.close()
        assert server.alive()
    finally:
        harness.close()
        code, _ = server.stop()
    assert code == 0
    assert "dropping ego odometry in frame 'odom'" in server.output()


def test_autoware_style_map_over_dds(tmp_path: Path) -> None:
    text, expected = autoware_osm(lat=35.68, lon=139.76)
    path = tmp_path / "autoware_map.osm"
    path.write_text(text)
    server = MapServerProcess("-p", f"map_path:={path}", "-p", "frame_id:=local", "-r", "__ns:=/aw_test",
                              "-p", "centerlines_topic:=/aw_test/lanes", log=tmp_path / "map_server.log")
    harness = RosHarness("eqdrive_test_autoware")
    try:
        lanes = LaneListener(harness, "/aw_test/lanes")
        assert harness.spin_until(lambda: bool(lanes.raw), 30.0), server.output()
        markers = lanes.markers()
    finally:
        harness.close()
        code, _ = server.stop()
    assert code == 0
    assert all(m.frame_id == "local" for m in markers)
    published = _lanes_of(markers)
    assert set(published) == {"1", "2", "3", "4", "4:inverted", "5"}
    for lane_id, xy in expected.items():
        np.testing.assert_allclose(published[lane_id][[0, -1]], xy, atol=1e-9)
    assert "local_x/local_y" in server.output()


@pytest.mark.parametrize("scene_file", ["forecasting_sample/2645.csv.gz", "forecasting/1642.csv.gz"])
def test_argoverse1_map_server_gives_the_bags_lanes_and_predictions(scene_file: str, shared_data: Path,
                                                                      tmp_path: Path) -> None:
    """One real AV1 scene: its bag (eqdrive-bag convert) carries the HD-map lanes within
    80 m of the scene's positions; the map server, given the city's HD map and the scene's
    ego car (track AV) at the observation end, serves the lanes within radius_m (200 m) of
    it. Those include every lane of the bag, point for point; restricted by the
    converter's own rule they are exactly the bag's lanes; and a PredictorCore with the
    shipped model given either set predicts the same (to 1e-5 m)."""
    from eqdrive_ros.bags.converter import ConvertConfig, convert
    from eqdrive_ros.bags.reader import SceneBag, deserialize
    from eqdrive_ros.bags.topics import CENTERLINES as BAG_CENTERLINES
    from eqdrive_ros.bags.topics import TRACKS
    from eqdrive_ros.core.lane_map import LaneMap
    from eqdrive_ros.core.predictor_core import PredictorCore
    from eqdrive_ros.data.directory import read_scene
    from eqdrive_ros.data.records import Centerline
    from eqdrive_ros.inference import Forecaster
    from eqdrive_ros.resources import default_model_path
    from eqdrive_ros.ros.decoders import decode_odometry
    from eqdrive_ros.ros.inputs import apply_centerlines

    av1 = shared_data / "argoverse1"
    source = av1 / scene_file
    scene = read_scene(source)
    city_map = av1 / "hd_map" / f"{scene.city}_lane_centerlines.geojson.gz"
    result = convert([source], tmp_path / "bags", av1 / "hd_map", progress=False)
    with SceneBag(result.bags[0]) as bag:
        messages = list(bag.messages([TRACKS, BAG_CENTERLINES]))
        info = bag.scene_infos()[0]
    (bag_raw,) = [raw for topic, _, raw in messages if topic == BAG_CENTERLINES]
    bag_lanes = _lanes_of(decode_marker_array(bag_raw))
    ego_xy = scene.xy[scene.object_types.index("AV"), scene.num_observed - 1]

    server = MapServerProcess("-p", f"map_path:={city_map}", "-r", "__ns:=/av1_test",
                              "-p", "centerlines_topic:=/av1_test/lanes", log=tmp_path / "map_server.log")
    harness = RosHarness("eqdrive_test_av1")
    try:
        lanes = LaneListener(harness, "/av1_test/lanes")
        ego = harness.node.create_publisher(Odometry, f"/av1_test{EGO}", RELIABLE)
        assert harness.spin_until(lambda: bool(lanes.raw) and ego.get_subscription_count() > 0, 60.0), server.output()
        whole = len(lanes.markers()) - 1
        assert _send_ego_until(harness, ego, ego_xy, lambda: len(lanes.markers()) - 1 < whole, 20.0,
                               stamp_ns=info.observation_end_ns), server.output()
        server_raw = lanes.raw[-1]
    finally:
        harness.close()
        code, _ = server.stop()
    assert code == 0
    served = _lanes_of(decode_marker_array(server_raw))
    # Every lane of the bag is served, point for point.
    assert set(bag_lanes) <= set(served), sorted(set(bag_lanes) - set(served))[:5]
    for lane_id, xy in bag_lanes.items():
        assert served[lane_id].shape == xy.shape
        np.testing.assert_allclose(served[lane_id], xy, atol=1e-5, rtol=0)
    # The converter's rule (lanes within lane_radius_m of any position of the scene) picks
    # exactly the bag's lanes, in the bag's order, out of the served ones.
    ordered = list(served)
    index = LaneMap([Centerline(k, v) for k, v in served.items()])
    reach = ConvertConfig().lane_radius_m + index.max_spacing
    picked = [ordered[i] for i in index.lanes_near(scene.xy[scene.valid], reach)]
    assert picked == list(bag_lanes)
    # The same predictions from either set of lanes (the node's own adapters and core).
    forecaster = Forecaster.from_checkpoint(default_model_path(), backend="torch", threads=1)
    results = []
    for lane_raw in (bag_raw, server_raw):
        core = PredictorCore(forecaster)
        assert not apply_centerlines(core, deserialize(lane_raw, "visualization_msgs/msg/MarkerArray"))
        for topic, stamp, raw in messages:
            if topic == TRACKS and stamp <= info.observation_end_ns:
                odo = decode_odometry(raw)
                assert core.on_track(odo.child_frame_id, odo.stamp_ns, odo.x, odo.y, odo.frame_id)
        results.append(core.tick(info.observation_end_ns))
    from_bag, from_server = results
    assert from_bag is not None and from_server is not None
    assert from_bag.track_ids == from_server.track_ids and info.focal_track_id in from_bag.track_ids
    assert len(from_bag.track_ids) > 1
    np.testing.assert_allclose(from_server.xy, from_bag.xy, atol=1e-5, rtol=0)
    np.testing.assert_allclose(from_server.probs, from_bag.probs, atol=1e-6, rtol=0)


def _bad_files(tmp: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (ros args, what the one line must say)."""
    text, _ = autoware_osm()
    (tmp / "empty.osm").write_text("")
    (tmp / "partial.osm").write_text(text.replace("<tag k='local_x' v='89000.000000'/>", "", 1))
    (tmp / "lanes.txt").write_text("hello")
    (tmp / "log_map_archive_x.json").write_text("{not json")
    (tmp / "MIA_lane_centerlines.geojson").write_text('{"type": "FeatureCollection", "features": []}')
    (tmp / "broken.osm.gz").write_bytes(b"\x1f\x8b\x08\x00garbage")
    return {
        "missing": ([f"map_path:={tmp / 'nope.osm'}"], "map file not found"),
        "empty": ([f"map_path:={tmp / 'empty.osm'}", *ORIGIN_ARGS[1::2]], "not a readable Lanelet2 OSM file"),
        "partial_local_xy": ([f"map_path:={tmp / 'partial.osm'}"], "nodes carry local_x/local_y (node"),
        "no_origin": ([f"map_path:={LANELET2_EXAMPLE}"], "set origin_lat and origin_lon"),
        "unknown_format": ([f"map_path:={tmp / 'lanes.txt'}"], "cannot tell the map format"),
        "bad_json": ([f"map_path:={tmp / 'log_map_archive_x.json'}"], "invalid JSON"),
        "empty_geojson": ([f"map_path:={tmp / 'MIA_lane_centerlines.geojson'}"], "no lane features"),
        "corrupt_gzip": ([f"map_path:={tmp / 'broken.osm.gz'}", *ORIGIN_ARGS[1::2]], "corrupt gzip data"),
        "no_map_path": ([], "parameter map_path is required"),
        "bad_format": ([f"map_path:={LANELET2_EXAMPLE}", "format:=opendrive"], "parameter format: 'opendrive'"),
        "integer_origin": ([f"map_path:={LANELET2_EXAMPLE}", "origin_lat:=49", "origin_lon:=8.4"],
                           "write a decimal number"),
    }


BAD_CASES = ["missing", "empty", "partial_local_xy", "no_origin", "unknown_format", "bad_json", "empty_geojson",
             "corrupt_gzip", "no_map_path", "bad_format", "integer_origin"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_map_file_is_one_clear_line_and_exit_1(case: str, tmp_path: Path) -> None:
    params, expect = _bad_files(tmp_path)[case]
    args = [a for p in params for a in ("-p", p)]
    proc = subprocess.run([str(MAP_SERVER), "--ros-args", *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stderr
    lines = [line for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert lines[0].startswith("[FATAL] [eqdrive_map_server]: ") and expect in lines[0], lines[0]
