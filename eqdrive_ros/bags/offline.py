"""Offline replay: a bag through the node's logic in-process, at exact sim-time ticks.

No DDS and no wall clock: the messages of the bag are fed in time order into the same
PredictorCore (and the same message adapters) the node uses, a cycle runs at every tick
``t`` of the 0.1 s grid after all messages stamped <= t, and its outputs (encoded by the
node's encoders) are recorded into an MCAP. Deterministic and as fast as the CPU allows.

An ego topic (``/eqdrive_predictor/input/ego``, nav_msgs/Odometry), if the bag has one,
goes to ``PredictorCore.on_ego`` as in the node (scene bags have none).

``ticks="scored"`` runs only the cycles that are scored (each scene's observation end).
The buffers see the same messages either way, so those cycles give the same result as
with ``ticks="all"``; use it to score thousands of scenes.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterator, Literal

from tqdm import tqdm

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import MalformedMessage, SceneBag, deserialize
from eqdrive_ros.bags.topics import CENTERLINES, CLOCK, EGO, PATHS, PREDICTIONS, SCENE_INFO, TRACKS, SceneInfo
from eqdrive_ros.bags.writer import BagWriter
from eqdrive_ros.core.predictor_core import PredictorCore
from eqdrive_ros.ros.decoders import DecodeError, decode_odometry
from eqdrive_ros.ros.encoders import encode_result
from eqdrive_ros.ros.inputs import apply_centerlines

LOG = logging.getLogger(__name__)
Ticks = Literal["all", "scored"]


@dataclass
class ReplayStats:
    messages: int = 0
    cycles: int = 0
    predicted_agents: int = 0  # by the model, summed over cycles
    cheap_agents: int = 0  # constant-velocity forecasts (agents over the cap), summed over cycles
    reused_agents: int = 0  # recent model forecasts re-based (agents over the cap), summed over cycles
    scenes: int = 0
    dropped: dict[str, int] = field(default_factory=dict)


def _tick_times(bag: SceneBag, ticks: Ticks, period_ns: int, infos: list[SceneInfo]) -> Iterator[int]:
    if ticks == "scored":
        yield from sorted({info.observation_end_ns for info in infos})
        return
    t, end = bag.start_ns, bag.end_ns
    while t <= end:
        yield t
        t += period_ns


def replay_offline(bag: SceneBag, core: PredictorCore, record: BagWriter | None, ticks: Ticks = "all",
                   record_paths: bool = False, progress: bool = True, rate_hz: float = 10.0) -> ReplayStats:
    """Play ``bag`` into ``core``; write each cycle's outputs to ``record`` (if given).
    ``rate_hz`` is the node's cycle rate (ticks every 1/rate_hz s with ``ticks="all"``)."""
    bag.require(TRACKS, CLOCK)
    step_ns = int(round(core.cfg.step_s * 1e9))  # the path poses' spacing
    period_ns = int(round(1e9 / rate_hz))
    try:
        infos = bag.scene_infos() if ticks == "scored" or SCENE_INFO in bag.topics else []
    except BagError:
        if ticks == "scored":
            raise
        infos = []  # every-tick replay does not need the scene info
    stats = ReplayStats(scenes=len(infos))
    times = list(_tick_times(bag, ticks, period_ns, infos))
    bar = tqdm(total=len(times), desc="replay", unit="tick", disable=not progress)
    frame = core.cfg.frame_id
    pending = iter(times)
    next_tick = next(pending, None)

    def run_cycle(now: int) -> None:
        result = core.tick(now)
        paths, markers = encode_result(result, now, step_ns, frame, with_paths=record_paths)
        if record is not None:
            record.write(PREDICTIONS, now, markers)
            for p in paths:
                record.write(PATHS, now, p)
        stats.cycles += 1
        if result is not None:
            stats.predicted_agents += result.model_agents
            stats.cheap_agents += result.cheap_agents
            stats.reused_agents += result.reused_agents
        bar.update()

    for topic, stamp, raw in bag.messages([TRACKS, CENTERLINES, EGO]):
        while next_tick is not None and stamp > next_tick:
            run_cycle(next_tick)
            next_tick = next(pending, None)
        stats.messages += 1
        if topic in (TRACKS, EGO):
            try:
                odo = decode_odometry(raw)
            except DecodeError:
                core.drop("malformed")
                continue
            if topic == TRACKS:
                core.on_track(odo.child_frame_id, odo.stamp_ns, odo.x, odo.y, odo.frame_id)
            else:
                core.on_ego(odo.stamp_ns, odo.x, odo.y, odo.frame_id)
        else:
            try:
                msg = deserialize(raw, "visualization_msgs/msg/MarkerArray")
            except MalformedMessage as exc:
                core.drop("malformed")
                LOG.warning("skipping a malformed centerline message at %d: %s", stamp, exc)
                continue
            for problem in apply_centerlines(core, msg):
                LOG.warning("%s", problem)
    while next_tick is not None:
        run_cycle(next_tick)
        next_tick = next(pending, None)
    bar.close()
    stats.dropped = dict(core.dropped)
    if stats.cycles == 0:
        raise BagError(bag.path, "no cycle ran: the bag is empty")
    return stats
