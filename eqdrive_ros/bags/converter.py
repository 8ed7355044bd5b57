"""Argoverse scenes -> rosbag2 MCAP bags (the library behind ``eqdrive-bag convert``).

Argoverse 1 scenes take their centerlines from the map of their city -- HD map lane
centerlines or the road-level navmap, detected from the map folder (only the lanes near
the scene's agents, in the map's order); Argoverse 2 scenes carry their own map.
One bag per scene, or all scenes back to back in one bag (``concat``): scenes follow each
other on one clock with a gap, and their track ids are prefixed with ``<scene id>/`` so
that agents of different scenes never share a buffer.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from tqdm import tqdm

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.scene_messages import MessageConfig, scene_messages
from eqdrive_ros.bags.topics import INPUT_TOPICS
from eqdrive_ros.bags.writer import BagWriter
from eqdrive_ros.core.lane_map import LaneMap, clean_polyline
from eqdrive_ros.data.directory import SkippedFile, list_scene_sources, read_scene
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.map_store import MapStore
from eqdrive_ros.data.records import Centerline, Scene

LOG = logging.getLogger(__name__)
NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class ConvertConfig:
    lane_radius_m: float = 80.0  # AV1: lanes within this of any agent position (node searches 50 m)
    scene_gap_s: float = 1.0  # --concat: pause between scenes on the bag clock
    messages: MessageConfig = field(default_factory=MessageConfig)


@dataclass
class ConvertResult:
    bags: list[Path] = field(default_factory=list)
    scenes: int = 0
    messages: int = 0
    skipped: list[SkippedFile] = field(default_factory=list)


def clean_centerlines(centerlines: Sequence[Centerline]) -> list[Centerline]:
    """The centerlines a LaneMap keeps (>= 2 finite distinct points), cleaned, in order."""
    out = []
    for c in centerlines:
        xy = clean_polyline(c.xy)
        if xy is not None:
            out.append(Centerline(c.lane_id, xy))
    return out


class SceneLanes:
    """The centerlines to publish with a scene (``map_dir``: see :class:`MapStore`)."""

    def __init__(self, map_dir: Path | None, cfg: ConvertConfig):
        self.store = MapStore(map_dir) if map_dir is not None else None
        self.cfg = cfg
        self._cities: dict[str, tuple[list[Centerline], LaneMap]] = {}
        self.warned_no_map = False

    def for_scene(self, scene: Scene) -> list[Centerline]:
        if scene.lanes is not None:  # Argoverse 2: the scenario's own map, all of it
            return clean_centerlines(scene.lanes)
        if self.store is None:
            if not self.warned_no_map:
                LOG.warning("no --map given: Argoverse 1 scenes are converted without centerlines")
                self.warned_no_map = True
            return []
        if scene.city not in self._cities:
            lanes = clean_centerlines(self.store.centerlines(scene.city))
            self._cities[scene.city] = (lanes, LaneMap(lanes))
        lanes, lane_map = self._cities[scene.city]
        points = scene.xy[scene.valid]  # [P, 2] every observed position, past and future
        return [lanes[i] for i in lane_map.lanes_near(points, self.cfg.lane_radius_m + lane_map.max_spacing)]


def scene_start_ns(scene: Scene) -> int:
    """The scene's first timestamp, to the millisecond (float seconds carry ~0.1 µs noise)."""
    return int(round(float(scene.timestamps[0]) * 1e3)) * 1_000_000


def _sources(inputs: Sequence[Path]) -> list[Path]:
    sources: list[Path] = []
    for path in inputs:
        sources.extend(list_scene_sources(Path(path)))  # DataError names a missing/empty input
    return sources


def _bag_name(scene_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in scene_id) or "scene"


def iter_scenes(sources: Sequence[Path], skipped: list[SkippedFile]) -> Iterator[Scene]:
    """The readable scenes, each scene id once (a repeat would merge or overwrite bags)."""
    seen: dict[str, Path] = {}
    for src in sources:
        try:
            scene = read_scene(src)
        except DataError as exc:
            LOG.warning("skipping %s", exc)
            skipped.append(SkippedFile(src, exc.problem))
            continue
        if scene.scene_id in seen:
            problem = f"duplicate scene id {scene.scene_id!r} (also in {seen[scene.scene_id]})"
            LOG.warning("skipping %s: %s", src, problem)
            skipped.append(SkippedFile(src, problem))
            continue
        seen[scene.scene_id] = src
        yield scene


def convert(inputs: Sequence[Path], out: Path, navmap: Path | None = None, concat: bool = False,
            cfg: ConvertConfig | None = None, progress: bool = True) -> ConvertResult:
    """Convert every scene under ``inputs`` into bags under ``out`` (or into the single bag
    ``out`` with ``concat``). Unreadable scene files are skipped, logged and listed.
    ``navmap`` is the map folder (or file) for Argoverse 1 scenes: an HD map or a navmap,
    detected from its files (see :class:`MapStore`).

    Raises:
        DataError: an input does not exist or holds no scenes; a map problem.
        BagError: an output bag exists already; nothing could be converted.
    """
    cfg = cfg or ConvertConfig()
    sources = _sources(inputs)
    lanes = SceneLanes(navmap, cfg)
    result = ConvertResult()
    scenes = iter_scenes(tqdm(sources, desc="convert", unit="scene", disable=not progress), result.skipped)
    if concat:
        with BagWriter(out, INPUT_TOPICS) as writer:
            start: int | None = None
            for scene in scenes:
                start = scene_start_ns(scene) if start is None else start
                info, msgs = scene_messages(scene, lanes.for_scene(scene), start, f"{scene.scene_id}/", cfg.messages)
                for m in msgs:
                    writer.write(m.topic, m.stamp_ns, m.raw)
                result.scenes += 1
                result.messages += len(msgs)
                start = info.end_ns + cfg.messages.step_ns + int(cfg.scene_gap_s * NS_PER_S)
            if result.scenes == 0:
                raise BagError(out, "no scene could be read, nothing written (see the warnings above)")
        result.bags.append(out)
        return result
    if out.exists() and not out.is_dir():
        raise BagError(out, "exists and is not a folder (one bag per scene needs an output folder)")
    out.mkdir(parents=True, exist_ok=True)
    for scene in scenes:
        path = out / _bag_name(scene.scene_id)
        info, msgs = scene_messages(scene, lanes.for_scene(scene), scene_start_ns(scene), "", cfg.messages)
        with BagWriter(path, INPUT_TOPICS) as writer:
            for m in msgs:
                writer.write(m.topic, m.stamp_ns, m.raw)
        result.bags.append(path)
        result.scenes += 1
        result.messages += len(msgs)
    if result.scenes == 0:
        raise BagError(out, "no scene could be read, nothing written (see the warnings above)")
    return result


