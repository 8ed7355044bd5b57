"""Take every message already queued on a subscription in one callback.

rclpy's executors wake up once per message: each wake-up rebuilds the wait set, which
costs more than taking a small message. A callback that, after its own message, takes
what else is queued handles a burst (one Odometry per agent, one Path per agent and
mode) in one wake-up. The node does this for its tracks; planners can do the same::

    from eqdrive_ros.ros.drain import drain

    def on_path(raw: bytes) -> None:
        for msg in (raw, *drain(sub)):
            ...
    sub = node.create_subscription(Path, "/eqdrive_predictor/output/paths", on_path, qos, raw=True)

Uses only the subscription object's public attributes and its rclpy handle (the very
call rclpy's executor makes); imports nothing from ROS itself.
"""

from __future__ import annotations

from typing import Any, Iterator

DRAIN_MAX = 4096  # messages taken per wake-up at most (the executor gets a turn after that)


def drain(subscription: Any, limit: int = DRAIN_MAX) -> Iterator[Any]:
    """The messages queued on an rclpy ``subscription`` now (raw bytes for a raw
    subscription), at most ``limit``."""
    handle = subscription.handle
    for _ in range(limit):
        with handle:
            taken = handle.take_message(subscription.msg_type, subscription.raw)
        if taken is None:
            return
        yield taken[0]
