"""What an eqdrive scene bag holds: topics, message types, offered QoS, scene info.

The input topics are the predictor node's own (``/eqdrive_predictor/input/...``), so a
bag plays straight into a default node. The scene-info topic (std_msgs/String holding
JSON, latched) tells the scorer which agent to score at which time; the future steps of
the tracks are the ground truth, so a bag alone is enough to score predictions.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

NODE_NAMESPACE = "/eqdrive_predictor"
TRACKS = f"{NODE_NAMESPACE}/input/tracks"
CENTERLINES = f"{NODE_NAMESPACE}/input/centerlines"
EGO = f"{NODE_NAMESPACE}/input/ego"  # optional: scene bags have none (the offline replay uses it if present)
PATHS = f"{NODE_NAMESPACE}/output/paths"
PREDICTIONS = f"{NODE_NAMESPACE}/output/predictions"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"
SCENE_INFO = "/eqdrive/scene_info"

MSGTYPES = {
    CLOCK: "rosgraph_msgs/msg/Clock",
    SCENE_INFO: "std_msgs/msg/String",
    CENTERLINES: "visualization_msgs/msg/MarkerArray",
    TRACKS: "nav_msgs/msg/Odometry",
    EGO: "nav_msgs/msg/Odometry",
    PATHS: "nav_msgs/msg/Path",
    PREDICTIONS: "visualization_msgs/msg/MarkerArray",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
}
INPUT_TOPICS = (CLOCK, SCENE_INFO, CENTERLINES, TRACKS)  # also the order within one timestamp

_INFINITE = QosTime(sec=0x7FFFFFFF, nsec=0xFFFFFFFF)  # rosbag2's "infinite" durations


def offered_qos(depth: int, transient_local: bool = False) -> Qos:
    """A reliable keep-last profile, as rosbag2 stores it in metadata.yaml."""
    return Qos(
        history=QosHistory.KEEP_LAST, depth=depth, reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        deadline=_INFINITE, lifespan=_INFINITE, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE, avoid_ros_namespace_conventions=False,
    )


QOS = {
    CLOCK: offered_qos(1),
    SCENE_INFO: offered_qos(1, transient_local=True),  # latched, like a map
    CENTERLINES: offered_qos(1, transient_local=True),  # DESIGN §4: latched map
    TRACKS: offered_qos(200),  # bursts of one message per agent
    EGO: offered_qos(10),
    PATHS: offered_qos(10),
    PREDICTIONS: offered_qos(10),
    DIAGNOSTICS: offered_qos(10),
}


@dataclass(frozen=True)
class SceneInfo:
    """One scene of a bag (published once, at the scene's first step)."""

    scene_id: str
    city: str
    focal_track_id: str  # as it appears in child_frame_id of the tracks in this bag
    observation_end_ns: int  # the prediction time t0 that is scored
    start_ns: int
    end_ns: int  # last step
    step_ns: int
    future_steps: int  # steps after observation_end_ns in the bag (0 for test-split scenes)
    source: str  # the file it was converted from
    dataset: str  # "argoverse1" or "argoverse2"

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "SceneInfo":
        data = json.loads(text)
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})
