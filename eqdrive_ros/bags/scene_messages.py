"""One dataset scene -> the timed, serialized messages of a bag (ROS-free).

Steps are stamped on the nominal 0.1 s grid (``start + k·step``), not the dataset's raw
timestamps, so that the node's resampling reproduces the dataset's steps exactly and a
replayed scene scores the same as ``eqdrive-eval`` on the file. Per step: the tracks
observed at that step (nav_msgs/Odometry, child_frame_id = track id), then /clock. At
the first step: the scene info (latched) and the centerlines (latched MarkerArray:
DELETEALL, then one LINE_STRIP per lane, ns "lanes", id = index, text = lane id).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from eqdrive_ros.bags.topics import CENTERLINES, CLOCK, INPUT_TOPICS, SCENE_INFO, TRACKS, SceneInfo
from eqdrive_ros.data.records import Centerline, Scene
from eqdrive_ros.ros.encoders import encode_clock, encode_line_strips, encode_odometry_track, encode_string

LANE_NAMESPACE = "lanes"
TOPIC_ORDER = {topic: i for i, topic in enumerate(INPUT_TOPICS)}


@dataclass(frozen=True)
class MessageConfig:
    step_ns: int = 100_000_000  # the dataset's 10 Hz grid
    frame_id: str = "map"
    min_heading_speed_mps: float = 0.5  # slower than this keeps the previous heading


@dataclass(frozen=True)
class TimedMessage:
    stamp_ns: int
    topic: str
    raw: bytes


def track_kinematics(xy: np.ndarray, valid: np.ndarray, step_s: float, min_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Finite-difference velocity of one track: ([T] heading rad, [T] speed m/s).

    Backward difference to the previous step where both are observed (what a causal
    tracker knows); the first step of a run uses the forward difference. Headings of
    near-stationary steps carry the last moving heading (the first moving one before).
    """
    n = len(valid)
    vel = np.zeros((n, 2))
    both = valid[1:] & valid[:-1]  # [T-1] consecutive observed pairs
    diff = np.where(both[:, None], (xy[1:] - xy[:-1]) / step_s, 0.0)  # [T-1, 2]
    vel[1:][both] = diff[both]
    starts = valid & ~np.concatenate([[False], valid[:-1]])  # first step of each observed run
    fwd = np.flatnonzero(starts[:-1] & both)
    vel[fwd] = diff[fwd]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    moving = speed >= min_speed
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    idx = np.where(moving, np.arange(n), -1)
    np.maximum.accumulate(idx, out=idx)
    first = int(np.argmax(moving)) if moving.any() else -1
    yaw = np.where(idx >= 0, yaw[np.maximum(idx, 0)], yaw[first] if first >= 0 else 0.0)
    return yaw, speed


def scene_messages(scene: Scene, lanes: Sequence[Centerline], start_ns: int, track_prefix: str = "",
                   cfg: MessageConfig | None = None) -> tuple[SceneInfo, list[TimedMessage]]:
    """All messages of one scene, sorted by (stamp, topic order)."""
    cfg = cfg or MessageConfig()
    steps = scene.num_steps
    stamps = start_ns + cfg.step_ns * np.arange(steps, dtype=np.int64)  # [T]
    info = SceneInfo(
        scene_id=scene.scene_id, city=scene.city, focal_track_id=track_prefix + scene.track_ids[scene.focal_index],
        observation_end_ns=int(stamps[scene.num_observed - 1]), start_ns=int(stamps[0]), end_ns=int(stamps[-1]),
        step_ns=cfg.step_ns, future_steps=steps - scene.num_observed,
        source=str(scene.source) if scene.source else "", dataset="argoverse2" if scene.lanes is not None else "argoverse1",
    )
    out = [TimedMessage(info.start_ns, SCENE_INFO, encode_string(info.to_json()))]
    out.append(TimedMessage(info.start_ns, CENTERLINES, encode_line_strips(
        [(LANE_NAMESPACE, i) for i in range(len(lanes))], [c.xy for c in lanes], info.start_ns, cfg.frame_id,
        texts=[c.lane_id for c in lanes])))
    step_s = cfg.step_ns / 1e9
    for i, tid in enumerate(scene.track_ids):
        valid = scene.valid[i]
        if not valid.any():
            continue
        yaw, speed = track_kinematics(scene.xy[i], valid, step_s, cfg.min_heading_speed_mps)
        raws = encode_odometry_track(stamps[valid], cfg.frame_id, track_prefix + tid, scene.xy[i][valid],
                                     yaw[valid], speed[valid])
        out.extend(TimedMessage(int(t), TRACKS, r) for t, r in zip(stamps[valid], raws))
    out.extend(TimedMessage(int(t), CLOCK, encode_clock(int(t))) for t in stamps)
    out.sort(key=lambda m: (m.stamp_ns, TOPIC_ORDER[m.topic]))  # stable: tracks keep scene order
    return info, out
