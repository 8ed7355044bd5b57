"""Vectorised CDR encoders for the node's outputs: nav_msgs/Path and MarkerArray.

Building rclpy message objects costs ~1 ms per 31-pose Path in Python; at 64 agents ×
6 modes that alone breaks 10 Hz. Every Path of a cycle has the same byte layout (same
frame, same number of poses, same stamps), so one template message is encoded once per
cycle and the pose values of all paths are written into a [P, size] byte array in one
numpy assignment. The MarkerArray is one message per cycle; each marker's variable
parts (ns = track id) are packed with struct, its 31 points with numpy.

Tests check every byte decodes, with rclpy's own deserializer, to the intended message.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

from eqdrive_ros.core.forecast_kinds import KINDS, MODEL
from eqdrive_ros.ros.cdr import HEADER_SIZE, CdrWriter

NS_PER_S = 1_000_000_000
MARKER_LINE_STRIP = 4
MARKER_ADD = 0
MARKER_DELETEALL = 3
MIN_SEGMENT_M = 1e-3  # shorter path segments carry the previous heading


@dataclass(frozen=True)
class MarkerStyle:
    line_width_m: float = 0.25
    rgb: tuple[float, float, float] = (1.0, 0.55, 0.0)
    min_alpha: float = 0.15  # alpha = min + (1 - min) * probability
    lifetime_ns: int = 0  # 0 = until replaced (every cycle starts with DELETEALL)


def path_yaws(xy: np.ndarray) -> np.ndarray:
    """Heading along each path: [P, n, 2] -> [P, n] radians.

    Pose k faces towards pose k+1 (the last one keeps the last segment's heading);
    segments shorter than MIN_SEGMENT_M carry the nearest valid heading.
    """
    d = np.diff(xy, axis=1)  # [P, n-1, 2]
    ok = (d * d).sum(-1) > MIN_SEGMENT_M**2  # [P, n-1]
    yaw = np.arctan2(d[..., 1], d[..., 0])
    idx = np.where(ok, np.arange(ok.shape[1]), -1)
    np.maximum.accumulate(idx, axis=1, out=idx)  # forward fill
    first = np.where(ok.any(1), ok.argmax(1), 0)  # back fill the leading gap
    idx = np.where(idx < 0, first[:, None], idx)
    yaw = np.take_along_axis(np.where(ok, yaw, 0.0), idx, axis=1)
    return np.concatenate([yaw, yaw[:, -1:]], axis=1)  # [P, n]


def _pose_values(xy: np.ndarray) -> np.ndarray:
    """[P, n, 2] -> [P, n, 7] float64: position (x, y, 0), quaternion (0, 0, sin, cos)."""
    yaw = path_yaws(xy)
    vals = np.zeros(xy.shape[:2] + (7,), dtype="<f8")
    vals[..., 0:2] = xy
    vals[..., 5] = np.sin(yaw / 2)
    vals[..., 6] = np.cos(yaw / 2)
    return vals


def encode_paths(xy: np.ndarray, stamp_ns: int, step_ns: int, frame_id: str) -> list[bytes]:
    """P nav_msgs/Path messages, serialized. xy: [P, n, 2] float64 map-frame poses.

    header.stamp = stamp_ns, poses[k].header.stamp = stamp_ns + k·step_ns.
    """
    xy = np.asarray(xy, dtype=np.float64)
    n_paths, n_poses = xy.shape[:2]
    w = CdrWriter()
    w.header(stamp_ns, frame_id)
    w.u32(n_poses)
    offsets = np.empty(n_poses, dtype=np.int64)
    for k in range(n_poses):
        w.header(stamp_ns + k * step_ns, frame_id)
        w.align(8)
        offsets[k] = len(w.buf)
        w.f64s(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    template = np.frombuffer(w.bytes(), dtype=np.uint8)
    if n_paths == 0:
        return []
    buf = np.tile(template, (n_paths, 1))  # [P, size]
    values = _pose_values(xy).view(np.uint8).reshape(n_paths, n_poses, 56)  # each pose's 7 doubles
    stride = np.diff(offsets)
    if n_poses > 1 and (stride == stride[0]).all():  # evenly spaced poses: one strided write
        view = np.lib.stride_tricks.as_strided(buf[:, offsets[0]:], shape=(n_paths, n_poses, 56),
                                               strides=(buf.strides[0], int(stride[0]), 1))
        view[...] = values
    else:
        buf[:, offsets[:, None] + np.arange(56)] = values
    return [row.tobytes() for row in buf]



def _marker_head(w: CdrWriter, stamp_ns: int, frame_id: str, ns: str, marker_id: int, action: int) -> None:
    """Marker fields before the pose: header, ns, id, type, action (4-byte aligned only)."""
    w.header(stamp_ns, frame_id)
    w.string(ns)
    w.i32(marker_id)
    w.i32(MARKER_LINE_STRIP)
    w.i32(action)


@dataclass(frozen=True)
class _BodyLayout:
    """Where the per-marker values sit in a marker body (byte offsets from its start)."""

    alpha: int
    points: int
    text: int
    size: int  # unpadded length


def _marker_body(w: CdrWriter, points: np.ndarray | None, rgba: tuple[float, float, float, float],
                 width: float, lifetime_ns: int, text: str) -> _BodyLayout:
    """Marker fields from the pose on. Starts 8-byte aligned, so its bytes do not depend
    on where in the message it is written: one template serves every marker of a cycle."""
    start = w.offset
    w.f64s(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # pose: identity
    w.f64s(width, 0.0, 0.0)  # scale
    w.f32s(*rgba)  # color
    alpha_at = w.offset - 4
    w.time(lifetime_ns)  # lifetime (Duration)
    w.boolean(False)  # frame_locked
    if points is None:
        w.u32(0)
        points_at = w.offset
    else:
        w.u32(len(points))
        pts = np.zeros((len(points), 3), dtype="<f8")
        pts[:, :2] = points
        w.align(8)
        points_at = w.offset
        w.f64_array(pts)
    w.u32(0)  # colors
    w.string("")  # texture_resource
    w.header(0, "")  # texture.header
    w.string("")  # texture.format
    w.u32(0)  # texture.data
    w.u32(0)  # uv_coordinates
    w.string(text)
    text_at = w.offset - len(text.encode("utf-8")) - 1
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.u32(0)  # mesh_file.data
    w.boolean(False)  # mesh_use_embedded_materials
    return _BodyLayout(alpha_at - start, points_at - start, text_at - start, w.offset - start)


def probability_text(p: float) -> str:
    return f"{p:.6f}"


def marker_text(p: float, kind: str = MODEL) -> str:
    """A prediction marker's text: the probability, then the kind for an agent the cycle
    had no room for -- `` prev`` (its recent model forecast, re-based) or `` cv`` (constant
    velocity); a model forecast of this cycle is the probability alone."""
    if kind == MODEL:
        return probability_text(p)
    if kind in KINDS:
        return f"{probability_text(p)} {kind}"
    raise ValueError(f"unknown forecast kind {kind!r}: expected one of {', '.join(KINDS)}")


def marker_alpha(probs: np.ndarray, style: MarkerStyle) -> np.ndarray:
    """Colour alpha from probability: min_alpha + (1 - min_alpha)·p, p clipped to [0, 1]
    (a non-finite p draws at min_alpha)."""
    p = np.clip(np.nan_to_num(np.asarray(probs, dtype=np.float64), nan=0.0), 0.0, 1.0)
    return style.min_alpha + (1.0 - style.min_alpha) * p


def _agent_kinds(kinds: Sequence[str] | None, n_agents: int) -> list[str]:
    if kinds is None:
        return [MODEL] * n_agents
    kinds = list(kinds)
    if len(kinds) != n_agents:
        raise ValueError(f"{len(kinds)} forecast kinds for {n_agents} agents")
    return kinds


def encode_prediction_markers(
    track_ids: list[str], xy: np.ndarray, probs: np.ndarray, stamp_ns: int, frame_id: str,
    style: MarkerStyle | None = None, kinds: Sequence[str] | None = None,
) -> bytes:
    """One visualization_msgs/MarkerArray: DELETEALL, then a LINE_STRIP per (agent, mode).

    xy: [A, H, n, 2] map frame (poses[0] = current pose); probs: [A, H], modes ranked.
    ns = track id, id = rank, text = probability (:func:`marker_text`: `` cv`` appended
    for the agents whose ``kinds`` entry is ``"cv"``; None = all model forecasts), alpha
    grows with probability.

    The bodies of all markers (pose onwards: colour, points, text) with the same text
    length share one layout and are written in one numpy pass per layout; per marker only
    the short head (header, ns, id) is joined.
    """
    style = style or MarkerStyle()
    xy = np.asarray(xy, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    n_agents, n_modes = probs.shape
    n_markers = n_agents * n_modes
    agent_kinds = _agent_kinds(kinds, n_agents)
    w = CdrWriter()
    w.u32(1 + n_markers)
    _marker_head(w, stamp_ns, frame_id, "", 0, MARKER_DELETEALL)
    _marker_body(w, None, (0.0, 0.0, 0.0, 0.0), 0.0, 0, "")
    if n_markers == 0:
        return w.bytes()
    flat = probs.reshape(-1)
    texts = [marker_text(float(flat[m]), agent_kinds[m // n_modes]).encode("utf-8") for m in range(n_markers)]
    n_points = xy.shape[2]
    alpha = marker_alpha(flat, style).astype("<f4")
    pts = np.zeros((n_markers, n_points, 3), dtype="<f8")
    pts[..., :2] = xy.reshape(n_markers, n_points, 2)
    lengths = np.fromiter((len(t) for t in texts), dtype=np.int64, count=n_markers)
    # per marker: (bytes of its layout's bodies, start of its body there, padded size)
    body_of: list[tuple[bytes, int, int]] = [(b"", 0, 0)] * n_markers
    last_unpadded = 0
    for text_len in np.unique(lengths):
        rows = np.flatnonzero(lengths == text_len)
        tw = CdrWriter()  # one body with placeholders, at an 8-aligned offset (0)
        at = _marker_body(tw, np.zeros((n_points, 2)), (*style.rgb, 0.0), style.line_width_m,
                          style.lifetime_ns, "x" * int(text_len))
        size = at.size + (-at.size) % 4  # the next marker's head is 4-aligned
        template = np.zeros(size, dtype=np.uint8)
        template[: at.size] = np.frombuffer(tw.bytes(), dtype=np.uint8)[HEADER_SIZE:]
        bodies = np.tile(template, (len(rows), 1))  # [M_layout, size]
        bodies[:, at.alpha : at.alpha + 4] = alpha[rows].view(np.uint8).reshape(len(rows), 4)
        bodies[:, at.points : at.points + 24 * n_points] = pts[rows].view(np.uint8).reshape(len(rows), -1)
        bodies[:, at.text : at.text + int(text_len)] = np.frombuffer(
            b"".join(texts[m] for m in rows), dtype=np.uint8).reshape(len(rows), -1)
        body_bytes = bodies.tobytes()
        for i, m in enumerate(rows):
            body_of[m] = (body_bytes, i * size, size)
        if rows[-1] == n_markers - 1:
            last_unpadded = at.size

    head = CdrWriter()  # header bytes shared by all markers, written at a 4-aligned offset
    head.header(stamp_ns, frame_id)
    head.align(4)
    header_bytes = head.bytes()[HEADER_SIZE:]
    mode_bytes = [struct.pack("<iii", h, MARKER_LINE_STRIP, MARKER_ADD) for h in range(n_modes)]
    out = [w.bytes(), b"\x00" * ((-w.offset) % 4)]
    offset = w.offset + (-w.offset) % 4  # relative to the alignment origin
    m = 0
    for tid in track_ids:
        data = tid.encode("utf-8")
        ns_bytes = struct.pack("<I", len(data) + 1) + data + b"\x00" * (1 + (-(len(data) + 1)) % 4)
        for h in range(n_modes):
            body_bytes, start, size = body_of[m]
            offset += len(header_bytes) + len(ns_bytes) + 12
            pad = b"\x00" * ((-offset) % 8)
            offset += len(pad) + size
            out += (header_bytes, ns_bytes, mode_bytes[h], pad, body_bytes[start : start + size])
            m += 1
    joined = b"".join(out)
    return joined[: len(joined) - (body_of[-1][2] - last_unpadded)]  # the message ends at the last byte


class CycleResultLike(Protocol):
    """What :func:`encode_result` reads (PredictorCore's CycleResult)."""

    stamp_ns: int
    track_ids: list[str]
    xy: np.ndarray  # [A, H, n, 2] map frame, poses[0] = current
    probs: np.ndarray  # [A, H]
    kinds: list[str]  # [A] "model" or "cv"


def encode_result(result: CycleResultLike | None, now_ns: int, step_ns: int, frame_id: str,
                  with_paths: bool = True) -> tuple[list[bytes], bytes]:
    """One cycle's outputs, serialized: (Paths, MarkerArray). ``result`` None = nothing to
    predict: no Paths and a DELETEALL-only MarkerArray stamped ``now``. The node and the
    offline bag replay both publish/record exactly this."""
    if result is None:
        return [], encode_prediction_markers([], np.zeros((0, 0, 0, 2)), np.zeros((0, 0)), now_ns, frame_id)
    n_poses = result.xy.shape[2]
    paths = encode_paths(result.xy.reshape(-1, n_poses, 2), result.stamp_ns, step_ns, frame_id) if with_paths else []
    return paths, encode_prediction_markers(result.track_ids, result.xy, result.probs, result.stamp_ns, frame_id,
                                           kinds=result.kinds)


def encode_odometry_track(stamps_ns: np.ndarray, frame_id: str, child_frame_id: str, xy: np.ndarray,
                          yaw: np.ndarray, speed: np.ndarray) -> list[bytes]:
    """nav_msgs/Odometry messages of one track, serialized: one per stamp [n].

    pose = (x, y, 0) with the heading ``yaw`` [n]; twist in the child (body) frame as
    REP 105 has it: linear.x = ``speed`` [n]; covariances zero. Every message of a track
    has the same layout, so one template is filled with numpy.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    w = CdrWriter()
    w.header(0, frame_id)
    w.string(child_frame_id)
    w.align(8)
    values_at = len(w.buf)
    w.f64s(*([0.0] * (7 + 36 + 6 + 36)))  # pose, pose covariance, twist, twist covariance
    template = np.frombuffer(w.bytes(), dtype=np.uint8)
    n = len(stamps_ns)
    if n == 0:
        return []
    buf = np.tile(template, (n, 1))  # [n, size]
    sec, nsec = np.divmod(stamps_ns, NS_PER_S)
    stamp = np.empty((n, 2), dtype="<u4")
    stamp[:, 0] = sec.astype("<i4").view("<u4")
    stamp[:, 1] = nsec
    buf[:, HEADER_SIZE : HEADER_SIZE + 8] = stamp.view(np.uint8).reshape(n, 8)
    vals = np.zeros((n, 7 + 36 + 6), dtype="<f8")  # up to the twist's linear/angular part
    vals[:, 0:2] = xy
    vals[:, 5] = np.sin(np.asarray(yaw) / 2)
    vals[:, 6] = np.cos(np.asarray(yaw) / 2)
    vals[:, 43] = speed  # twist.twist.linear.x
    buf[:, values_at : values_at + vals.shape[1] * 8] = vals.view(np.uint8).reshape(n, -1)
    return [row.tobytes() for row in buf]


def encode_clock(stamp_ns: int) -> bytes:
    """rosgraph_msgs/Clock."""
    w = CdrWriter()
    w.time(stamp_ns)
    return w.bytes()


def encode_string(text: str) -> bytes:
    """std_msgs/String."""
    w = CdrWriter()
    w.string(text)
    return w.bytes()


def encode_line_strips(keys: list[tuple[str, int]], polylines: list[np.ndarray], stamp_ns: int, frame_id: str,
                       texts: list[str] | None = None, width_m: float = 0.2,
                       rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)) -> bytes:
    """A visualization_msgs/MarkerArray that replaces a set of polylines: DELETEALL, then
    one LINE_STRIP ADD per (ns, id) key with its [n_i, 2] points (the centerline format
    the node reads). ``texts`` (optional) is carried per marker, e.g. the source lane id."""
    w = CdrWriter()
    w.u32(1 + len(keys))
    _marker_head(w, stamp_ns, frame_id, "", 0, MARKER_DELETEALL)
    _marker_body(w, None, (0.0, 0.0, 0.0, 0.0), 0.0, 0, "")
    for i, ((ns, marker_id), xy) in enumerate(zip(keys, polylines)):
        _marker_head(w, stamp_ns, frame_id, ns, marker_id, MARKER_ADD)
        _marker_body(w, np.asarray(xy, dtype=np.float64), rgba, width_m, 0, texts[i] if texts else "")
    return w.bytes()
