"""The raw CDR readers (node input, planners' fast path) against rclpy's own serializer,
on fuzzed layouts: every string length around the alignment boundaries, non-ASCII ids,
non-finite coordinates, optional Marker fields filled in."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import Point
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray, UVCoordinate

from eqdrive_ros.client import PredictionFormatError, decode_predictions
from eqdrive_ros.ros import decoders
from eqdrive_ros.ros.decoders import DecodeError, decode_marker_array, decode_odometry, marker_records, points_of
from eqdrive_ros.ros.encoders import encode_prediction_markers

NS = 1_000_000_000
IDS = ["", "a", "ab", "abc", "abcd", "abcde", "é", "éé", "車両-7", "🚗🚕", "track/17\tx", "x" * 255]
COORDS = [(0.0, 0.0), (4321.123456789, -1234.000001), (math.nan, 1.0), (1.0, math.inf), (-math.inf, math.nan),
          (1e300, -1e-300)]


def _same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b  # both decoders read the same 8 bytes


@pytest.mark.parametrize("frame", ["", "m", "map", "odom", "world_frame", "é"])
def test_odometry_decoder_equals_rclpy_on_fuzzed_layouts(frame: str) -> None:
    rng = np.random.default_rng(len(frame))
    for child in IDS + ["".join(rng.choice(list("aé車🚗_/0"), size=n)) for n in range(1, 40)]:
        for x, y in COORDS:
            msg = Odometry()
            msg.header.frame_id, msg.child_frame_id = frame, child
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, NS))
            msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
            msg.pose.pose.position.z = float(rng.normal())
            msg.pose.covariance = rng.normal(size=36).tolist()
            msg.twist.twist.linear.x = float(rng.normal())
            raw = serialize_message(msg)
            ref = deserialize_message(raw, Odometry)
            got = decode_odometry(raw)
            assert got.stamp_ns == ref.header.stamp.sec * NS + ref.header.stamp.nanosec
            assert (got.frame_id, got.child_frame_id) == (ref.header.frame_id, ref.child_frame_id)
            assert _same_float(got.x, ref.pose.pose.position.x) and _same_float(got.y, ref.pose.pose.position.y)


def test_odometry_decoder_rejects_what_is_not_an_odometry() -> None:
    good = serialize_message(Odometry(child_frame_id="car"))
    for bad in (b"", b"\x00\x01\x00\x00", good[:20], good[:-300], b"\x01\x00" + good[2:], b"\x00\x01" + b"\xff" * 60):
        with pytest.raises(DecodeError):
            decode_odometry(bad)


def _marker(k: int, rng: np.random.Generator) -> Marker:
    """A marker with every optional field of length/alignment depending on k."""
    m = Marker(ns=IDS[k % len(IDS)], id=int(rng.integers(-2**31, 2**31 - 1)), type=k % 12, action=k % 4,
               text="t" * (k % 7) + "é" * (k % 3))
    m.header.frame_id = "f" * (k % 5)
    m.header.stamp.sec, m.header.stamp.nanosec = k, 7 * k
    m.points = [Point(x=float(v), y=float(-v), z=float(v) / 3) for v in rng.normal(size=k % 9)]
    m.colors = [ColorRGBA(r=0.5, a=1.0)] * (k % 3)
    m.texture_resource = "r" * (k % 6)
    m.texture.header.frame_id = "tx" * (k % 4)
    m.texture.format = "png"[: k % 4]
    m.texture.data = bytes(range(k % 11))
    m.uv_coordinates = [UVCoordinate(u=0.25, v=0.75)] * (k % 2)
    m.mesh_resource = "m" * (k % 5)
    m.mesh_file.filename = "mesh" * (k % 3)
    m.mesh_file.data = bytes(k % 13)
    m.frame_locked = bool(k % 2)
    m.mesh_use_embedded_materials = bool(k % 3)
    return m


def test_marker_array_decoder_equals_rclpy_on_fuzzed_markers() -> None:
    rng = np.random.default_rng(0)
    msg = MarkerArray(markers=[_marker(k, rng) for k in range(60)])
    raw = serialize_message(msg)
    got = decode_marker_array(raw)
    ref = deserialize_message(raw, MarkerArray).markers
    assert len(got) == len(ref)
    for g, m in zip(got, ref):
        assert (g.ns, g.id, g.type, g.action, g.text, g.frame_id) == (m.ns, m.id, m.type, m.action, m.text,
                                                                      m.header.frame_id)
        assert g.stamp_ns == m.header.stamp.sec * NS + m.header.stamp.nanosec
        np.testing.assert_array_equal(g.points, np.array([(p.x, p.y, p.z) for p in m.points]).reshape(-1, 3))
    assert decode_marker_array(serialize_message(MarkerArray())) == []
    with pytest.raises(DecodeError):
        decode_marker_array(raw[: len(raw) // 2])


def test_markers_with_empty_tails_take_the_short_read_and_equal_rclpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Markers whose colors, texture, uv coordinates and mesh are empty (what the node
    writes) are read without the field-by-field walk: every alignment of frame, ns and text,
    0-9 points, mixed in one array with markers that have one tail field set (which must
    take the walk: a mesh file name, a texture stamp only, a colour). points_of gathers the
    same points in one pass."""
    rng = np.random.default_rng(3)
    markers = []
    for k in range(48):
        m = Marker(ns="n" * (k % 5 + 1), id=k, type=4, action=k % 4, text="0." + "5" * (k % 7))
        m.header.frame_id = "map"[: k % 4]
        m.header.stamp.sec, m.header.stamp.nanosec = k, 11 * k
        m.points = [Point(x=float(v), y=float(2 * v), z=0.0) for v in rng.normal(size=k % 10)]
        if k % 12 == 5:
            m.mesh_file.filename = "x"
        elif k % 12 == 7:
            m.texture.header.stamp.sec = 3  # not a count: the short read ignores it
        elif k % 12 == 9:
            m.colors = [ColorRGBA(g=1.0)]
        markers.append(m)
    raw = serialize_message(MarkerArray(markers=markers))
    walked = []  # the field-by-field walk reads 4 sequences a marker (colors, texture data, uv, mesh data)
    skip = decoders._skip_sequence
    monkeypatch.setattr(decoders, "_skip_sequence", lambda *a: walked.append(a[1]) or skip(*a))
    got = decode_marker_array(raw)
    assert len(walked) == 4 * 8  # only the 8 with a mesh file name or a colour (a texture stamp is no count)
    ref = deserialize_message(raw, MarkerArray).markers
    assert len(got) == len(ref) == 48
    for g, m in zip(got, ref):
        assert (g.ns, g.id, g.action, g.text, g.frame_id) == (m.ns, m.id, m.action, m.text, m.header.frame_id)
        assert g.stamp_ns == m.header.stamp.sec * NS + m.header.stamp.nanosec
        np.testing.assert_array_equal(g.points, np.array([(p.x, p.y, p.z) for p in m.points]).reshape(-1, 3))
    records = marker_records(raw)
    assert marker_records(bytearray(raw)) == marker_records(memoryview(raw)) == records  # what a callback may hold
    four = [r for r in records if r.n_points == 4]
    np.testing.assert_array_equal(points_of(raw, four), np.stack([g.points for g in got if len(g.points) == 4]))
    with pytest.raises(ValueError, match="one point count"):
        points_of(raw, records)


def test_raw_predictions_decode_like_the_deserialized_message() -> None:
    rng = np.random.default_rng(1)
    ids = [IDS[k % len(IDS)] + str(k) for k in range(13)]
    xy = rng.normal(size=(13, 6, 31, 2)) * 50 + 4000
    probs = -np.sort(-rng.dirichlet(np.ones(6), size=13), axis=1)
    raw = encode_prediction_markers(ids, xy, probs, 1_700_000_000 * NS + 3, "map")
    fast, slow = decode_predictions(raw), decode_predictions(deserialize_message(raw, MarkerArray))
    assert fast.track_ids == slow.track_ids == ids
    assert fast.stamp_ns == slow.stamp_ns == 1_700_000_000 * NS + 3 and fast.frame_id == slow.frame_id == "map"
    np.testing.assert_array_equal(fast.xy, slow.xy)
    np.testing.assert_array_equal(fast.probs, slow.probs)
    np.testing.assert_allclose(fast.xy, xy, atol=0)
    empty = encode_prediction_markers([], np.zeros((0, 0, 0, 2)), np.zeros((0, 0)), 5, "map")
    assert decode_predictions(empty).track_ids == []
    with pytest.raises(PredictionFormatError):
        decode_predictions(raw[:100])


def test_cv_kinds_round_trip_through_the_client() -> None:
    """The node's encoder -> decode_predictions, raw and deserialized: per-agent kinds,
    probabilities parsed from "1.000000 cv" / "0.000000 cv" texts."""
    rng = np.random.default_rng(2)
    ids = [IDS[k % len(IDS)] + str(k) for k in range(9)]
    kinds = ["model"] * 5 + ["cv"] * 4
    xy = rng.normal(size=(9, 6, 31, 2)) * 30 + 100
    probs = -np.sort(-rng.dirichlet(np.ones(6), size=9), axis=1)
    probs[5:] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    raw = encode_prediction_markers(ids, xy, probs, 7 * NS, "map", kinds=kinds)
    fast, slow = decode_predictions(raw), decode_predictions(deserialize_message(raw, MarkerArray))
    assert fast.kinds == slow.kinds == kinds
    assert fast.track_ids == slow.track_ids == ids
    np.testing.assert_array_equal(fast.probs, slow.probs)
    np.testing.assert_allclose(fast.probs, probs, atol=1e-6)
    np.testing.assert_array_equal(fast.xy, xy)
    model_only = decode_predictions(encode_prediction_markers(ids, xy, probs, 7 * NS, "map"))
    assert model_only.kinds == ["model"] * 9  # today's messages: every agent a model forecast


def test_client_rejects_unknown_or_mixed_kinds() -> None:
    def message(texts: list[str]) -> MarkerArray:
        arr = MarkerArray(markers=[Marker(action=Marker.DELETEALL)])
        for h, text in enumerate(texts):
            m = Marker(ns="car", id=h, type=Marker.LINE_STRIP, action=Marker.ADD, text=text)
            m.points = [Point(x=1.0, y=2.0), Point(x=3.0, y=4.0)]
            arr.markers.append(m)
        return arr

    assert decode_predictions(message(["1.000000 cv", "0.000000 cv"])).kinds == ["cv"]
    with pytest.raises(PredictionFormatError, match="not a probability"):
        decode_predictions(message(["0.5 lane", "0.5 lane"]))
    with pytest.raises(PredictionFormatError, match="rank 0 is a model forecast but rank 1 a cv one"):
        decode_predictions(message(["0.5", "0.5 cv"]))
