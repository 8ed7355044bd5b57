"""The vectorised CDR encoders against rclpy's own serializer and deserializer.

For every layout case that changes alignment (track-id lengths 0..9, non-ASCII ids,
frame names of any length, stamps with and without nanoseconds, zero agents, a NaN
probability that lays markers out one by one), the encoded message must have the length
of ``serialize_message`` of the same message built from rclpy objects, and
``deserialize_message`` must give back exactly that message, field for field.
(Bytes are not compared directly: rclpy leaves padding bytes uninitialised.)
"""

from __future__ import annotations

import numpy as np
import pytest
from nav_msgs.msg import Path as PathMsg
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from eqdrive_ros.ros.encoders import MarkerStyle, encode_paths, encode_prediction_markers
from eqdrive_ros.ros.reference import reference_markers, reference_paths

NS = 1_000_000_000
STEP = NS // 10


def same_message(ours: bytes, reference: bytes, msg_type: type) -> bool:
    """Same length and the same deserialized message (floats compared bit for bit)."""
    return len(ours) == len(reference) and deserialize_message(ours, msg_type) == deserialize_message(reference, msg_type)


@pytest.mark.parametrize("frame", ["map", "", "a_much_longer_fixed_frame"])
@pytest.mark.parametrize("stamp_ns", [0, 1_700_000_000 * NS + 123_456_789])
def test_paths_match_rclpy_bytes(frame: str, stamp_ns: int) -> None:
    rng = np.random.default_rng(len(frame))
    xy = rng.normal(3000.0, 50.0, (5, 31, 2))
    xy[0, 10:12] = xy[0, 9]  # a stop: repeated poses keep the previous heading
    ours = encode_paths(xy, stamp_ns, STEP, frame)
    reference = reference_paths(xy, stamp_ns, STEP, frame)
    assert len(ours) == len(reference)
    assert all(same_message(o, r, PathMsg) for o, r in zip(ours, reference))
    msg = deserialize_message(ours[0], PathMsg)
    assert msg.header.frame_id == frame and len(msg.poses) == 31
    assert msg.poses[7].header.stamp.sec * NS + msg.poses[7].header.stamp.nanosec == stamp_ns + 7 * STEP
    assert msg.poses[7].pose.position.x == xy[0, 7, 0] and msg.poses[7].pose.position.y == xy[0, 7, 1]


def test_no_paths() -> None:
    assert encode_paths(np.zeros((0, 31, 2)), 0, STEP, "map") == []


@pytest.mark.parametrize("frame", ["map", "odom_x"])
def test_markers_match_rclpy_bytes_for_every_alignment(frame: str) -> None:
    rng = np.random.default_rng(7)
    ids = ["", "a", "ab", "abc", "abcd", "abcde", "ab-def", "0123456", "01234567", "é-ü-ß-9"]
    xy = rng.normal(-2000.0, 100.0, (len(ids), 6, 31, 2))
    probs = rng.dirichlet(np.ones(6), len(ids))
    probs[0] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # "1.0000" and "0.0000" texts, alpha bounds
    style = MarkerStyle()
    stamp = 1_700_000_000 * NS + 5 * STEP
    ours = encode_prediction_markers(ids, xy, probs, stamp, frame, style)
    assert same_message(ours, reference_markers(ids, xy, probs, stamp, frame, style), MarkerArray)
    back = deserialize_message(ours, MarkerArray)
    assert len(back.markers) == 1 + len(ids) * 6
    assert back.markers[0].action == Marker.DELETEALL
    m = back.markers[1 + 9 * 6 + 2]  # the non-ASCII id, rank 2
    assert (m.ns, m.id, m.type, m.header.frame_id) == ("é-ü-ß-9", 2, Marker.LINE_STRIP, frame)
    assert m.text == f"{probs[9, 2]:.6f}"
    got = np.array([[p.x, p.y] for p in m.points])
    np.testing.assert_array_equal(got, xy[9, 2])


def test_markers_with_non_uniform_text_fall_back_to_one_by_one() -> None:
    ids = ["car-1", "car-22"]
    probs = np.array([[np.nan, 0.5, 0.5], [0.2, 0.3, 0.5]])
    xy = np.arange(2 * 3 * 4 * 2, dtype=float).reshape(2, 3, 4, 2)
    style = MarkerStyle(line_width_m=0.5, rgb=(0.1, 0.2, 0.3), min_alpha=0.3)
    ours = encode_prediction_markers(ids, xy, probs, 42 * NS, "map", style)
    assert same_message(ours, reference_markers(ids, xy, probs, 42 * NS, "map", style), MarkerArray)
    assert deserialize_message(ours, MarkerArray).markers[1].text == "nan"


def test_empty_cycle_is_deleteall_only() -> None:
    ours = encode_prediction_markers([], np.zeros((0, 6, 31, 2)), np.zeros((0, 6)), 3 * NS, "map")
    reference = reference_markers([], np.zeros((0, 6, 31, 2)), np.zeros((0, 6)), 3 * NS, "map", MarkerStyle())
    assert same_message(ours, reference, MarkerArray)
    (only,) = deserialize_message(ours, MarkerArray).markers
    assert only.action == Marker.DELETEALL


def test_odometry_clock_string_and_line_strips_match_rclpy() -> None:
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from eqdrive_ros.ros.decoders import decode_odometry, marker_array_stamp
    from eqdrive_ros.ros.encoders import encode_clock, encode_line_strips, encode_odometry_track, encode_string

    stamps = np.array([1_700_000_000 * NS + 5, 1_700_000_000 * NS + STEP + 7])
    xy = np.array([[4321.5, -1234.25], [4322.0, -1234.0]])
    for child in ["", "a", "abcd", "scene-17/track-é"]:
        ours = encode_odometry_track(stamps, "map", child, xy, np.array([0.3, -2.0]), np.array([5.0, 0.0]))
        for k in range(2):
            ref = Odometry()
            ref.header.frame_id, ref.child_frame_id = "map", child
            ref.header.stamp.sec, ref.header.stamp.nanosec = divmod(int(stamps[k]), NS)
            ref.pose.pose.position.x, ref.pose.pose.position.y = float(xy[k, 0]), float(xy[k, 1])
            yaw = [0.3, -2.0][k]
            ref.pose.pose.orientation.z, ref.pose.pose.orientation.w = float(np.sin(yaw / 2)), float(np.cos(yaw / 2))
            ref.twist.twist.linear.x = [5.0, 0.0][k]
            assert same_message(ours[k], serialize_message(ref), Odometry)
            fields = decode_odometry(serialize_message(ref))  # the fast reader on rclpy's bytes
            assert (fields.stamp_ns, fields.frame_id, fields.child_frame_id, fields.x, fields.y) == (
                int(stamps[k]), "map", child, xy[k, 0], xy[k, 1])
    assert deserialize_message(encode_clock(12 * NS + 34), Clock).clock.nanosec == 34
    assert deserialize_message(encode_string('{"a": "é"}'), String).data == '{"a": "é"}'

    lanes = [np.array([[0.0, 0.0], [1.0, 2.0]]), np.array([[5.0, 5.0], [6.0, 5.0], [7.0, 4.0]])]
    raw = encode_line_strips([("lanes", 0), ("lanes", 7)], lanes, 3 * NS + 1, "map", texts=["a", "bb"])
    msg = deserialize_message(raw, MarkerArray)
    assert [m.action for m in msg.markers] == [Marker.DELETEALL, Marker.ADD, Marker.ADD]
    assert [(m.ns, m.id, m.text) for m in msg.markers[1:]] == [("lanes", 0, "a"), ("lanes", 7, "bb")]
    np.testing.assert_array_equal([[p.x, p.y] for p in msg.markers[2].points], lanes[1])
    assert marker_array_stamp(raw) == 3 * NS + 1


@pytest.mark.parametrize("frame", ["map", "odom_x"])
def test_cv_markers_match_rclpy_bytes(frame: str) -> None:
    """Agents with the constant-velocity forecast: text "<probability> cv" (a second body
    layout beside the model's), every other field as for model forecasts."""
    from eqdrive_ros.ros.encoders import marker_text

    rng = np.random.default_rng(11)
    ids = ["a", "ab", "abc", "abcd", "abcde", "é-9", "0123456"]
    kinds = ["model", "cv", "model", "cv", "cv", "model", "cv"]
    xy = rng.normal(500.0, 40.0, (len(ids), 6, 31, 2))
    probs = rng.dirichlet(np.ones(6), len(ids))
    for a, kind in enumerate(kinds):
        if kind == "cv":
            xy[a] = xy[a, :1]  # every mode the same path
            probs[a] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    stamp = 1_700_000_000 * NS + 3 * STEP
    ours = encode_prediction_markers(ids, xy, probs, stamp, frame, kinds=kinds)
    assert same_message(ours, reference_markers(ids, xy, probs, stamp, frame, kinds=kinds), MarkerArray)
    back = deserialize_message(ours, MarkerArray).markers
    assert [m.text for m in back[1 + 6 : 1 + 12]] == ["1.000000 cv"] + ["0.000000 cv"] * 5
    assert back[1].text == f"{probs[0, 0]:.6f}" and back[1].color.a == pytest.approx(0.15 + 0.85 * probs[0, 0])
    assert back[1 + 6].color.a == 1.0 and back[2 + 6].color.a == pytest.approx(0.15)  # alpha from the probability
    assert marker_text(0.25, "model") == "0.250000" and marker_text(0.25, "cv") == "0.250000 cv"
    with pytest.raises(ValueError, match="unknown forecast kind"):
        marker_text(0.25, "lane")
    with pytest.raises(ValueError, match="2 forecast kinds for 7 agents"):
        encode_prediction_markers(ids, xy, probs, stamp, frame, kinds=["cv", "cv"])


def test_model_only_markers_are_the_same_bytes_with_and_without_kinds() -> None:
    rng = np.random.default_rng(3)
    ids = ["car-1", "car-22", "x"]
    xy = rng.normal(size=(3, 6, 31, 2))
    probs = rng.dirichlet(np.ones(6), 3)
    plain = encode_prediction_markers(ids, xy, probs, 5 * NS, "map")
    assert plain == encode_prediction_markers(ids, xy, probs, 5 * NS, "map", kinds=["model"] * 3)
