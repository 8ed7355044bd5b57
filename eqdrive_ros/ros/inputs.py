"""Input messages -> PredictorCore calls, shared by the live node and the offline replay.

Works on any deserialized message with the standard field names (rclpy, rosbags,
mcap_ros2): nothing here imports ROS, so the offline bag replay runs the very code the
node runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from eqdrive_ros.core.predictor_core import PredictorCore

MARKER_LINE_STRIP = 4
MARKER_ADD = 0
MARKER_DELETE = 2
MARKER_DELETEALL = 3


def apply_centerlines(core: PredictorCore, msg: Any) -> list[str]:
    """Apply a visualization_msgs/MarkerArray of lane LINE_STRIPs in order (ADD, DELETE,
    DELETEALL); returns one line per problem (the caller logs them, throttled)."""
    problems = []
    for m in msg.markers:
        if m.action == MARKER_DELETEALL:
            core.clear_lanes()
        elif m.action == MARKER_DELETE:
            core.delete_lane(m.ns, m.id)
        elif m.action == MARKER_ADD and m.type == MARKER_LINE_STRIP:
            pts = np.array([(q.x, q.y) for q in m.points], dtype=np.float64).reshape(-1, 2)
            if not core.set_lane(m.ns, m.id, pts, m.header.frame_id):
                problems.append(f"dropping centerline markers (counts by reason: {dict(core.dropped)})")
        else:
            core.drop("unsupported_marker")
            problems.append(f"ignoring marker {m.ns}/{m.id}: only LINE_STRIP ADD, DELETE and DELETEALL are used")
    return problems
