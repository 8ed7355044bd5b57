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
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from eqdrive_ros.ros.encoders import MarkerStyle, encode_paths, encode_prediction_markers, path_yaws

NS = 1_000_000_000
STEP = NS // 10


def reference_paths(xy: np.ndarray, stamp_ns: int, frame: str) -> list[bytes]:
    yaw = path_yaws(xy)
    out = []
    for p in range(xy.shape[0]):
        msg = PathMsg()
        msg.header.frame_id = frame
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, NS)
        for k in range(xy.shape[1]):
            ps = PoseStamped()
            ps.header.frame_id = frame
            ps.header.stamp.sec, ps.header.stamp.nanosec = divmod(stamp_ns + k * STEP, NS)
            ps.pose.position.x, ps.pose.position.y = float(xy[p, k, 0]), float(xy[p, k, 1])
            ps.pose.orientation.z = float(np.sin(yaw[p, k] / 2))
            ps.pose.orientation.w = float(np.cos(yaw[p, k] / 2))
            msg.poses.append(ps)
        out.append(serialize_message(msg))
    return out


def reference_markers(ids: list[str], xy: np.ndarray, probs: np.ndarray, stamp_ns: int, frame: str,
                      style: MarkerStyle) -> bytes:
    arr = MarkerArray()
    clear = Marker(action=Marker.DELETEALL, type=Marker.LINE_STRIP)  # stamped and framed like the rest
    clear.header.frame_id = frame
    clear.header.stamp.sec, clear.header.stamp.nanosec = divmod(stamp_ns, NS)
    arr.markers.append(clear)
    for a, tid in enumerate(ids):
        for h in range(probs.shape[1]):
            m = Marker(ns=tid, id=h, type=Marker.LINE_STRIP, action=Marker.ADD)
            m.header.frame_id = frame
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, NS)
            m.pose.orientation.w = 1.0
            m.scale.x = style.line_width_m
            m.color.r, m.color.g, m.color.b = style.rgb
            p = float(probs[a, h])
            m.color.a = style.min_alpha + (1 - style.min_alpha) * (min(max(p, 0.0), 1.0) if p == p else 0.0)
            m.points = [Point(x=float(x), y=float(y)) for x, y in xy[a, h]]
            m.text = f"{probs[a, h]:.6f}"
            arr.markers.append(m)
    return serialize_message(arr)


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
    reference = reference_paths(xy, stamp_ns, frame)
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
