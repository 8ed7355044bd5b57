"""The ROS plumbing works here: two rclpy nodes exchange a nav_msgs/Path over DDS."""

from __future__ import annotations

import time

import pytest

rclpy = pytest.importorskip("rclpy")
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

TIMEOUT_S = 10.0


def _make_path(n: int) -> Path:
    msg = Path()
    msg.header.frame_id = "map"
    msg.header.stamp.sec = 1234
    msg.header.stamp.nanosec = 500_000_000
    for k in range(n):
        pose = PoseStamped()
        pose.header.frame_id = "map"
        pose.header.stamp.sec = 1234 + k
        pose.pose.position.x = 1.5 * k
        pose.pose.position.y = -0.25 * k
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def test_path_roundtrip_over_dds() -> None:
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        talker = rclpy.create_node("eqdrive_test_talker", context=context)
        listener = rclpy.create_node("eqdrive_test_listener", context=context)
        received: list[Path] = []
        listener.create_subscription(Path, "eqdrive_test/path", received.append, qos)
        pub = talker.create_publisher(Path, "eqdrive_test/path", qos)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(talker)
        executor.add_node(listener)

        sent = _make_path(31)
        deadline = time.monotonic() + TIMEOUT_S
        while not received and time.monotonic() < deadline:
            if pub.get_subscription_count() > 0:
                pub.publish(sent)
            executor.spin_once(timeout_sec=0.1)
        assert received, f"no Path received over DDS within {TIMEOUT_S} s"
        got = received[0]
        assert got.header.frame_id == "map"
        assert (got.header.stamp.sec, got.header.stamp.nanosec) == (1234, 500_000_000)
        assert len(got.poses) == 31
        assert got.poses[30].pose.position.x == pytest.approx(45.0)
        assert got.poses[30].pose.position.y == pytest.approx(-7.5)
        assert got.poses[7].header.stamp.sec == 1241
        executor.shutdown()
        talker.destroy_node()
        listener.destroy_node()
    finally:
        rclpy.shutdown(context=context)
