"""Model samples built from dataset scenes, with an on-disk feature cache.

Every scene is read once, cut into an :class:`AgentWindow` at its last observed step and
turned into one sample per full-length track (AGENT, AV and long OTHERS: all of them
train; the AGENT's sample is flagged for AGENT-only evaluation) by the same
:class:`SceneBuilder` the node uses. Scenes are processed in parallel worker processes;
the result is stored as one ``.npz`` keyed by the inputs, so a second run loads in
seconds.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
from tqdm import tqdm

from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.scene_builder import SceneBatch, SceneBuilder, SceneConfig, window_from_scene
from eqdrive_ros.data.directory import SkippedFile, list_scene_sources, read_scene
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.map_store import MapStore
from eqdrive_ros.data.records import Scene
from eqdrive_ros.training.split import validation_scenes

LOG = logging.getLogger(__name__)

CACHE_FORMAT = 4  # bump when the stored arrays or the builder's semantics change
SCENES_PER_TASK = 32
CACHE_FORMATS = ("auto", "npz", "shards")
SHARDED_ABOVE_SCENES = 20_000  # "auto": bigger datasets get the memory-mapped sharded cache


@dataclass
class Samples:
    """Samples of many scenes. ``batch`` rows are samples; scene arrays index scenes."""

    batch: SceneBatch  # [S] samples
    scene_of: np.ndarray  # [S] int64 index into scene_ids
    is_focal: np.ndarray  # [S] bool: the scene's focal agent (AGENT in AV1)
    scene_ids: list[str]  # [N_scenes]
    sources: list[str]  # [N_scenes] file or folder each scene came from
    skipped: list[SkippedFile]
    cities: list[str]  # [N_scenes] city of each scene (place split)

    def __len__(self) -> int:
        return len(self.batch)

    def focal_origins(self) -> np.ndarray:
        """[N_scenes, 2] float64: each scene's focal agent at t0 in the city frame."""
        out = np.full((len(self.scene_ids), 2), np.nan)
        rows = np.flatnonzero(self.is_focal)
        out[self.scene_of[rows]] = self.batch.origin[rows]
        return out

    def validation_scenes(self, split: str, val_fraction: float) -> np.ndarray:
        """[N_scenes] bool: the scenes held out by ``split`` ("place" or "scene")."""
        return validation_scenes(split, self.scene_ids, self.cities, self.focal_origins(), val_fraction)

    def subset(self, rows: np.ndarray) -> "Samples":
        """Keep sample rows ``rows`` (scene tables are shared, not renumbered)."""
        return Samples(
            self.batch.select(rows), self.scene_of[rows], self.is_focal[rows],
            self.scene_ids, self.sources, self.skipped, self.cities,
        )


class LaneMaps:
    """Lane maps for scenes: the scene's own lanes (AV2) or the city's map (AV1: HD map
    lane centerlines or the navmap, whichever ``map_dir`` holds; see :class:`MapStore`)."""

    def __init__(self, map_dir: Path | None):
        self._store = MapStore(map_dir) if map_dir is not None else None
        self._cities: dict[str, LaneMap] = {}

    def for_scene(self, scene: Scene) -> LaneMap | None:
        if scene.lanes is not None:
            return LaneMap(scene.lanes)
        if self._store is None:
            return None
        if scene.city not in self._cities:
            self._cities[scene.city] = LaneMap(self._store.centerlines(scene.city))
        return self._cities[scene.city]


def scene_samples(scene: Scene, builder: SceneBuilder, lane_map: LaneMap | None) -> tuple[SceneBatch, np.ndarray] | None:
    """Samples of one scene: every track with a full future and at least
    ``train_min_past_steps`` past steps as focal, then the same for each time-shifted
    window of ``train_t0_shifts`` (never flagged focal: validation scores the scene's own
    t0). None without a future."""
    cfg = builder.cfg
    window = window_from_scene(scene, cfg)
    if window.future is None:
        return None
    focal = window.full_length(cfg.train_min_past_steps)
    if scene.focal_index not in focal:  # the focal agent always trains and evaluates
        focal = np.sort(np.append(focal, scene.focal_index))
    batches, flags = [builder.build(window, focal, lane_map)], [focal == scene.focal_index]
    for shift in cfg.train_t0_shifts:
        shifted = window_from_scene(scene, cfg, shift)
        in_scene = min(cfg.t_in, scene.num_observed - shift)  # past steps the scene has for this window
        rows = shifted.full_length(min(cfg.train_min_past_steps, in_scene))
        if shifted.future is None or len(rows) == 0:
            continue
        batches.append(builder.build(shifted, rows, lane_map))
        flags.append(np.zeros(len(rows), dtype=bool))
    if len(batches) == 1:
        return batches[0], flags[0]
    return SceneBatch.concat(batches), np.concatenate(flags)


@dataclass
class _ChunkResult:
    batches: list[SceneBatch]
    is_focal: list[np.ndarray]
    scene_ids: list[str]
    sources: list[str]
    skipped: list[tuple[str, str]]
    cities: list[str]


class _ChunkBuilder:
    """Reads and builds chunks of scenes; holds the lane maps so each loads once."""

    def __init__(self, navmap_dir: str | None, cfg_dict: dict):
        self.builder = SceneBuilder(SceneConfig(**cfg_dict))
        self.lanes = LaneMaps(Path(navmap_dir) if navmap_dir else None)

    def __call__(self, paths: list[str]) -> _ChunkResult:
        out = _ChunkResult([], [], [], [], [], [])
        for p in paths:
            try:
                scene = read_scene(Path(p))
                built = scene_samples(scene, self.builder, self.lanes.for_scene(scene))
            except (DataError, ValueError) as exc:
                out.skipped.append((p, str(exc)))
                continue
            if built is None:
                out.skipped.append((p, "no future steps (test split): cannot be used for training/scoring"))
                continue
            out.batches.append(built[0])
            out.is_focal.append(built[1])
            out.scene_ids.append(scene.scene_id)
            out.sources.append(p)
            out.cities.append(scene.city)
        return out


# One _ChunkBuilder per worker process, made by the pool's initializer (process-local:
# the lane maps of a city are loaded once per worker, not once per chunk).
_worker_builder: _ChunkBuilder | None = None


def _init_worker(navmap_dir: str | None, cfg_dict: dict) -> None:
    global _worker_builder
    _worker_builder = _ChunkBuilder(navmap_dir, cfg_dict)


def _run_chunk(paths: list[str]) -> _ChunkResult:
    assert _worker_builder is not None, "worker not initialised"
    return _worker_builder(paths)


def _chunks(items: Sequence[str], size: int) -> Iterator[list[str]]:
    for i in range(0, len(items), size):
        yield list(items[i : i + size])


def _key_fields(cfg: SceneConfig) -> dict:
    """The config as the cache key sees it: the training-sample settings only when they
    differ from the defaults (the samples then equal those of caches made before the
    settings existed, and keep their keys); past steps beyond t_in mean every step."""
    out = asdict(cfg)
    out["train_min_past_steps"] = min(cfg.train_min_past_steps, cfg.t_in)
    default = SceneConfig(t_in=cfg.t_in)
    for name in ("train_min_past_steps", "train_t0_shifts"):
        if out[name] == asdict(default)[name] or (name == "train_min_past_steps" and out[name] == cfg.t_in):
            del out[name]
    return out


def cache_key(sources: Sequence[Path], map_dir: Path | None, cfg: SceneConfig) -> str:
    """Hash of everything the samples depend on: files (path, size, mtime), map, config."""
    h = hashlib.sha1()
    h.update(json.dumps({"format": CACHE_FORMAT, "cfg": _key_fields(cfg)}, sort_keys=True).encode())
    files = list(sources)
    if map_dir is not None:
        files += MapStore(map_dir).files()
    for p in files:
        st = p.stat()
        h.update(f"{p.resolve()}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def build_samples(
    sources: Sequence[Path],
    navmap_dir: Path | None,
    cfg: SceneConfig,
    workers: int | None = None,
    progress: bool = True,
) -> Samples:
    """Read and build all scenes in parallel (``workers`` processes, default: CPU count)."""
    workers = workers or os.cpu_count() or 1
    paths = [str(p) for p in sources]
    tasks = list(_chunks(paths, SCENES_PER_TASK))
    results: list[_ChunkResult] = []
    bar = tqdm(total=len(paths), desc="building samples", unit="scene", disable=not progress)
    navmap = str(navmap_dir) if navmap_dir else None
    if workers <= 1 or len(tasks) <= 1:
        build = _ChunkBuilder(navmap, asdict(cfg))
        for t in tasks:
            results.append(build(t))
            bar.update(len(t))
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(navmap, asdict(cfg))) as pool:
            for t, result in zip(tasks, pool.map(_run_chunk, tasks)):
                results.append(result)
                bar.update(len(t))
    bar.close()
    return _assemble(results, paths)


def _assemble(results: Sequence[_ChunkResult], paths: Sequence[str]) -> Samples:
    """One :class:`Samples` from the chunks' batches, in chunk order."""
    batches, is_focal, scene_of, scene_ids, srcs, skipped, cities = [], [], [], [], [], [], []
    for r in results:
        cities += r.cities
        for b, f, sid, src in zip(r.batches, r.is_focal, r.scene_ids, r.sources):
            scene_of.append(np.full(len(b), len(scene_ids), dtype=np.int64))
            batches.append(b)
            is_focal.append(f)
            scene_ids.append(sid)
            srcs.append(src)
        skipped += [SkippedFile(Path(p), why) for p, why in r.skipped]
    for skip in skipped:
        LOG.warning("skipped %s: %s", skip.path, skip.reason)
    if not batches:
        raise DataError(Path(os.path.commonpath(paths)) if paths else Path("."), "no usable scenes")
    return Samples(
        SceneBatch.concat(batches), np.concatenate(scene_of), np.concatenate(is_focal),
        scene_ids, srcs, skipped, cities,
    )


def bag_samples(bags: Sequence[Path], cfg: SceneConfig, limit: int | None = None) -> Samples:
    """Samples of the scenes stored in eqdrive scene bags (each scene with the lanes the bag
    carries), built in-process by the same :func:`scene_samples` (no cache: bags are small)."""
    from eqdrive_ros.bags.errors import BagError
    from eqdrive_ros.bags.scenes import read_bag_scenes

    builder = SceneBuilder(cfg)
    out = _ChunkResult([], [], [], [], [], [])
    scenes: list[Scene] = []
    for bag in bags:
        try:
            scenes += read_bag_scenes(Path(bag))
        except BagError as exc:
            raise DataError(exc.path, exc.problem) from None
    for scene in scenes[:limit]:
        built = scene_samples(scene, builder, LaneMap(scene.lanes or []))
        if built is None:
            out.skipped.append((f"{scene.source}#{scene.scene_id}", "no future steps (test split): cannot be scored"))
            continue
        out.batches.append(built[0])
        out.is_focal.append(built[1])
        out.scene_ids.append(scene.scene_id)
        out.sources.append(str(scene.extra.get("bag_source") or scene.source))
        out.cities.append(scene.city)
    return _assemble([out], [str(b) for b in bags])


def save_samples(samples: Samples, path: Path) -> None:
    arrays = {f"batch_{f.name}": getattr(samples.batch, f.name) for f in fields(SceneBatch)}
    arrays["batch_focal_ids"] = np.asarray(samples.batch.focal_ids, dtype=str)
    arrays.update(
        scene_of=samples.scene_of,
        is_focal=samples.is_focal,
        scene_ids=np.asarray(samples.scene_ids, dtype=str),
        sources=np.asarray(samples.sources, dtype=str),
        cities=np.asarray(samples.cities, dtype=str),
        skipped=np.asarray([[str(s.path), s.reason] for s in samples.skipped], dtype=str).reshape(-1, 2),
    )
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **{k: v for k, v in arrays.items() if v is not None})
    tmp.replace(path)


def load_samples(path: Path) -> Samples:
    with np.load(path) as z:
        batch = {}
        for f in fields(SceneBatch):
            key = f"batch_{f.name}"
            batch[f.name] = z[key] if key in z else None
        batch["focal_ids"] = batch["focal_ids"].tolist()
        return Samples(
            SceneBatch(**batch), z["scene_of"], z["is_focal"], z["scene_ids"].tolist(),
            z["sources"].tolist(), [SkippedFile(Path(p), r) for p, r in z["skipped"].tolist()],
            z["cities"].tolist(),
        )


def cached_samples(
    data_dirs: Sequence[Path],
    navmap_dir: Path | None,
    cfg: SceneConfig,
    cache_dir: Path | None,
    limit: int | None = None,
    workers: int | None = None,
    progress: bool = True,
    cache_format: str = "auto",
    shard_scenes: int | None = None,
) -> Samples:
    """Samples of all scenes under ``data_dirs``, from the cache when it is up to date.
    ``data_dirs`` may instead be eqdrive scene bags (:func:`bag_samples`).

    ``cache_format``: "npz" (one in-memory file), "shards" (memory-mapped shards built in
    parallel, resumable: training/shards.py), or "auto" = shards above
    SHARDED_ABOVE_SCENES scenes (needs ``cache_dir``)."""
    from eqdrive_ros.bags.scenes import is_bag

    bags = [Path(d) for d in data_dirs if is_bag(Path(d))]
    if bags:
        if len(bags) != len(data_dirs):
            raise DataError(Path(data_dirs[0]), "pass either scene bags or scene folders, not both")
        return bag_samples(bags, cfg, limit)
    sources: list[Path] = []
    for d in data_dirs:
        sources += list_scene_sources(Path(d), limit=None)
    if limit is not None:
        sources = sources[:limit]
    if not sources:
        raise DataError(Path(data_dirs[0]) if data_dirs else Path("."), "no scenes found")
    if cache_format not in CACHE_FORMATS:
        raise ValueError(f"cache_format must be one of {', '.join(CACHE_FORMATS)}, got {cache_format!r}")
    sharded = cache_format == "shards" or (cache_format == "auto" and len(sources) > SHARDED_ABOVE_SCENES)
    if sharded and cache_dir is not None:
        from eqdrive_ros.training.shards import build_shards, open_shards

        kwargs = {} if shard_scenes is None else {"shard_scenes": shard_scenes}
        root = build_shards(sources, navmap_dir, cfg, Path(cache_dir), workers=workers, progress=progress, **kwargs)
        samples = open_shards(root)
        LOG.info("sharded cache %s: %d samples of %d scenes, memory-mapped", root, len(samples),
                 len(samples.scene_ids))
        return samples
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"samples-{cache_key(sources, navmap_dir, cfg)}.npz"
        if path.exists():
            LOG.info("loading cached samples %s", path)
            return load_samples(path)
    samples = build_samples(sources, navmap_dir, cfg, workers=workers, progress=progress)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_samples(samples, path)
        LOG.info("cached %d samples of %d scenes in %s", len(samples), len(samples.scene_ids), path)
    return samples
