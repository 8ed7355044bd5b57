"""Decode ``~/output/predictions`` into arrays, for planners and tools.

Example (in a planner node)::

    from visualization_msgs.msg import MarkerArray
    from eqdrive_ros.client import decode_predictions

    def on_predictions(raw: bytes) -> None:
        pred = decode_predictions(raw)
        # pred.track_ids [A], pred.xy [A, H, 31, 2] (map frame, poses[0] = now),
        # pred.probs [A, H] (rank 0 = most likely), pred.stamp_ns (prediction time t0),
        # pred.kinds [A]: "model"; for an agent the node had no room for in the cycle
        # "prev" (its model forecast of a recent cycle, re-based to now) or "cv" (a
        # constant-velocity forecast in every mode, probability 1 on rank 0)
        for i, tid in enumerate(pred.track_ids):
            best = pred.xy[i, 0]          # the most likely 3 s future of agent tid

    node.create_subscription(MarkerArray, "/eqdrive_predictor/output/predictions", on_predictions, 10,
                             raw=True)

``raw=True`` hands the callback the CDR bytes, which are decoded here straight into
arrays (128 agents: ~3.5–5 ms instead of ~93 ms for rclpy building ~24k Point objects). A deserialized
MarkerArray works too (rclpy, mcap_ros2, rosbags: anything with the standard field
names) — no ROS import needed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from eqdrive_ros.core.forecast_kinds import KINDS, MODEL
from eqdrive_ros.ros.decoders import DecodeError, MarkerFields, marker_records, points_of

MARKER_ADD = 0
MARKER_DELETEALL = 3
MARKER_LINE_STRIP = 4


class PredictionFormatError(ValueError):
    """The MarkerArray is not a complete eqdrive prediction result."""


@dataclass
class Predictions:
    stamp_ns: int  # prediction time t0 (0 for an empty result)
    frame_id: str
    track_ids: list[str]  # [A]
    xy: np.ndarray  # [A, H, P, 2] float64
    probs: np.ndarray  # [A, H]
    # [A] "model" (the network, this cycle), "prev" (an agent the node had no room for in
    # the cycle: its model forecast of a recent cycle, re-based to t0) or "cv" (the cheap
    # constant-velocity forecast of such an agent: all modes alike, probability 1 on rank 0)
    kinds: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.track_ids)


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _fields(m: Any) -> MarkerFields:
    """A deserialized Marker (any library) as the raw decoder's record."""
    pts = np.array([(p.x, p.y, p.z) for p in m.points], dtype=np.float64).reshape(-1, 3)
    return MarkerFields(stamp_ns(m.header.stamp), m.header.frame_id, m.ns, int(m.id), int(m.type), int(m.action),
                        pts, m.text)


def parse_marker_text(text: str) -> tuple[float, str]:
    """A prediction marker's text -> (probability, kind): "0.123400" is a model forecast,
    "0.123400 prev" a re-based recent one, "1.000000 cv" a constant-velocity one (see
    ``eqdrive_ros.ros.encoders.marker_text``)."""
    value, _, suffix = text.strip().partition(" ")
    kind = suffix.strip() or MODEL
    if kind not in KINDS:
        raise ValueError(f"unknown forecast kind {suffix.strip()!r}")
    return float(value), kind


def decode_predictions(msg: Any) -> Predictions:
    """MarkerArray (DELETEALL + one LINE_STRIP per agent and rank) -> arrays.

    ``msg`` is a deserialized MarkerArray, or its serialized CDR bytes, as a raw
    subscription (``create_subscription(..., raw=True)``) delivers them: the fast path
    (no Python object per point)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        raw = bytes(msg)
        try:
            markers = marker_records(raw)
        except DecodeError as exc:
            raise PredictionFormatError(f"not a serialized MarkerArray: {exc}") from None
        gather = lambda rows: points_of(raw, rows)  # noqa: E731  every Point of the result in one numpy pass
    else:
        markers = [_fields(m) for m in msg.markers]
        gather = lambda rows: np.stack([m.points for m in rows])  # noqa: E731
    if not markers or markers[0].action != MARKER_DELETEALL:
        raise PredictionFormatError("a prediction MarkerArray starts with a DELETEALL marker")
    strips = [m for m in markers[1:] if m.action == MARKER_ADD and m.type == MARKER_LINE_STRIP]
    frame = markers[0].frame_id
    if not strips:
        return Predictions(0, frame, [], np.zeros((0, 0, 0, 2)), np.zeros((0, 0)))
    ids: list[str] = []
    by_agent: dict[str, dict[int, Any]] = {}
    for m in strips:
        if m.ns not in by_agent:
            ids.append(m.ns)
            by_agent[m.ns] = {}
        by_agent[m.ns][m.id] = m
    modes = len(by_agent[ids[0]])
    points = strips[0].n_points
    probs = np.zeros((len(ids), modes))
    kinds: list[str] = []
    ordered = []  # [A * H] the markers by agent, then rank
    for a, tid in enumerate(ids):
        ranks = by_agent[tid]
        if sorted(ranks) != list(range(modes)):
            raise PredictionFormatError(f"agent {tid!r} has ranks {sorted(ranks)}, expected 0..{modes - 1}")
        for h in range(modes):
            m = ranks[h]
            if m.n_points != points:
                raise PredictionFormatError(f"agent {tid!r} rank {h}: {m.n_points} points, expected {points}")
            ordered.append(m)
            try:
                probs[a, h], kind = parse_marker_text(m.text)
            except ValueError:
                raise PredictionFormatError(f"agent {tid!r} rank {h}: text {m.text!r} is not a probability "
                                            "(optionally followed by ' cv')") from None
            if h == 0:
                kinds.append(kind)
            elif kind != kinds[a]:
                raise PredictionFormatError(f"agent {tid!r}: rank 0 is a {kinds[a]} forecast but rank {h} a {kind} one")
    xy = gather(ordered).reshape(len(ids), modes, points, 3)[..., :2].copy()  # [A, H, P, 2]
    return Predictions(strips[0].stamp_ns, frame, ids, xy, probs, kinds)
