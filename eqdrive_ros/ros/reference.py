"""The node's outputs built the slow way: rclpy message objects + ``serialize_message``.

What the vectorised encoders (:mod:`eqdrive_ros.ros.encoders`) replace. The tests use
it as the reference the encoders must match, and ``bench/bench_node.py`` uses it as the
baseline they are timed against.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path as PathMsg
from rclpy.serialization import serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from eqdrive_ros.core.forecast_kinds import MODEL
from eqdrive_ros.ros.encoders import MarkerStyle, marker_text, path_yaws

NS_PER_S = 1_000_000_000


def reference_paths(xy: np.ndarray, stamp_ns: int, step_ns: int, frame: str) -> list[bytes]:
    """nav_msgs/Path per row of ``xy`` [P, n, 2], as :func:`encode_paths` defines them."""
    yaw = path_yaws(xy)
    out = []
    for p in range(xy.shape[0]):
        msg = PathMsg()
        msg.header.frame_id = frame
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, NS_PER_S)
        for k in range(xy.shape[1]):
            ps = PoseStamped()
            ps.header.frame_id = frame
            ps.header.stamp.sec, ps.header.stamp.nanosec = divmod(stamp_ns + k * step_ns, NS_PER_S)
            ps.pose.position.x, ps.pose.position.y = float(xy[p, k, 0]), float(xy[p, k, 1])
            ps.pose.orientation.z = float(np.sin(yaw[p, k] / 2))
            ps.pose.orientation.w = float(np.cos(yaw[p, k] / 2))
            msg.poses.append(ps)
        out.append(serialize_message(msg))
    return out


def reference_markers(ids: list[str], xy: np.ndarray, probs: np.ndarray, stamp_ns: int, frame: str,
                      style: MarkerStyle | None = None, kinds: list[str] | None = None) -> bytes:
    """The prediction MarkerArray, as :func:`encode_prediction_markers` defines it
    (``kinds``: "model" or "cv" per agent; None = all model)."""
    style = style or MarkerStyle()
    kinds = kinds if kinds is not None else [MODEL] * len(ids)
    arr = MarkerArray()
    clear = Marker(action=Marker.DELETEALL, type=Marker.LINE_STRIP)  # stamped and framed like the rest
    clear.header.frame_id = frame
    clear.header.stamp.sec, clear.header.stamp.nanosec = divmod(stamp_ns, NS_PER_S)
    arr.markers.append(clear)
    for a, tid in enumerate(ids):
        for h in range(probs.shape[1]):
            m = Marker(ns=tid, id=h, type=Marker.LINE_STRIP, action=Marker.ADD)
            m.header.frame_id = frame
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, NS_PER_S)
            m.pose.orientation.w = 1.0
            m.scale.x = style.line_width_m
            m.color.r, m.color.g, m.color.b = style.rgb
            p = float(probs[a, h])
            m.color.a = style.min_alpha + (1 - style.min_alpha) * (min(max(p, 0.0), 1.0) if p == p else 0.0)
            m.points = [Point(x=float(x), y=float(y)) for x, y in xy[a, h]]
            m.text = marker_text(p, kinds[a])
            arr.markers.append(m)
    return serialize_message(arr)
