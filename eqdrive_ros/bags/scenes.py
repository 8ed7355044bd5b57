"""Scene bags back into dataset scenes, so ``eqdrive-eval --data BAG`` scores exactly what
a bag holds (a bag alone is enough: tracks, futures, lanes and the scene infos).

For each scene info of the bag: the step grid ``start_ns .. end_ns`` every ``step_ns``;
every track with an observation on that grid inside the scene's window (scenes of a
``--concat`` bag are separated in time); the focal track; the latched centerline strips
published at the scene's start (``text`` = lane id). Positions are the Odometry positions
as written (float64), so the samples equal those built from the source files.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import MalformedMessage, SceneBag, deserialize
from eqdrive_ros.bags.topics import CENTERLINES, SceneInfo
from eqdrive_ros.data.records import Centerline, Scene

LINE_STRIP = 4
ADD = 0
DELETEALL = 3

LOG = logging.getLogger(__name__)


def is_bag(path: Path) -> bool:
    """A rosbag2 folder (what ``eqdrive-bag convert`` writes), or one cut off before it was
    closed: MCAP files and no metadata.yaml (read by bags/recovery.py)."""
    path = Path(path)
    return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))


def _lane_sets(bag: SceneBag) -> list[tuple[int, list[Centerline]]]:
    """Every centerline MarkerArray as (stamp, lanes): DELETEALL clears, ADD adds or replaces."""
    out: list[tuple[int, list[Centerline]]] = []
    current: dict[tuple[str, int], Centerline] = {}
    for _, stamp, raw in bag.messages([CENTERLINES]):
        try:
            msg = deserialize(raw, "visualization_msgs/msg/MarkerArray")
        except MalformedMessage:
            continue
        for m in msg.markers:
            if m.action == DELETEALL:
                current = {}
            elif m.action == ADD and m.type == LINE_STRIP:
                xy = np.array([(p.x, p.y) for p in m.points], dtype=np.float64).reshape(-1, 2)
                current[(m.ns, m.id)] = Centerline(m.text or f"{m.ns}/{m.id}", xy)
        out.append((stamp, list(current.values())))
    return out


def read_bag_scenes(path: Path) -> list[Scene]:
    """The scenes of an eqdrive scene bag, in the order of their scene infos.

    Raises:
        BagError: not a scene bag, or a scene info whose focal track is missing.
    """
    with SceneBag(Path(path)) as bag:
        infos = bag.scene_infos()
        tracks = bag.tracks()
        lane_sets = _lane_sets(bag)
        last_ns = bag.end_ns if bag.recovered else None
    if last_ns is not None:  # a cut-off bag: only the scenes it holds to their last step (the last
        whole = [info for info in infos if info.end_ns < last_ns]  # stamp itself may be cut part way)
        if len(whole) < len(infos):
            LOG.warning("%s: %d of %d scenes end after the cut and are left out", path, len(infos) - len(whole),
                        len(infos))
        infos = whole
    return [_scene(Path(path), info, tracks, lane_sets) for info in infos]


def _scene(path: Path, info: SceneInfo, tracks: dict, lane_sets: list[tuple[int, list[Centerline]]]) -> Scene:
    grid = np.arange(info.start_ns, info.end_ns + 1, info.step_ns, dtype=np.int64)  # [T]
    ids, xys, valids = [], [], []
    for tid, track in tracks.items():
        inside = (track.stamps_ns >= info.start_ns) & (track.stamps_ns <= info.end_ns)
        if not inside.any():
            continue
        xy, found = track.at(grid)
        ids.append(tid)
        xys.append(xy)
        valids.append(found)
    if info.focal_track_id not in ids:
        raise BagError(path, f"scene {info.scene_id}: focal track {info.focal_track_id!r} has no observation")
    lanes = [lanes for stamp, lanes in lane_sets if stamp <= info.start_ns]
    focal = ids.index(info.focal_track_id)
    return Scene(
        scene_id=info.scene_id, city=info.city, timestamps=grid / 1e9, track_ids=ids,
        object_types=["AGENT" if i == focal else "OTHERS" for i in range(len(ids))],
        xy=np.stack(xys), valid=np.stack(valids), num_observed=int((info.observation_end_ns - info.start_ns)
                                                                   // info.step_ns) + 1,
        focal_index=focal, lanes=lanes[-1] if lanes else [], source=path, extra={"bag_source": info.source},
    )
