"""A sharded, memory-mapped feature cache for datasets that do not fit in memory.

The in-memory cache (one ``.npz``) holds every sample in RAM: fine for the shared 4,000
scenes, ~16 GB for the full Argoverse 1 training split. Here worker processes turn fixed
chunks of scenes into **shards**, each a folder of ``.npy`` arrays written under a
temporary name and renamed when complete (atomic: a killed build keeps its finished
shards and the next run builds only the missing ones). Opening the cache maps the arrays
(``np.load(mmap_mode="r")``): a batch reads only its rows, so the trainer's resident
memory stays small at any dataset size and the OS page cache does the rest.

Layout::

    <cache_dir>/shards-<key>-<n>/      key: the inputs, as the .npz cache (samples.cache_key); n scenes per shard
        shard-00000/agents.npy ...     one file per SceneBatch array, rows = samples
        shard-00000/meta.json          scene ids, sources, cities, skipped files of the shard
        manifest.json                  written last: the cache is complete

The samples are the same as the in-memory path's, row for row (tested).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from eqdrive_ros.core.scene_builder import SceneBatch, SceneConfig
from eqdrive_ros.data.directory import SkippedFile
from eqdrive_ros.training import samples as in_memory

LOG = logging.getLogger(__name__)

SHARD_FORMAT = 1
SHARD_SCENES = 1000  # scenes per shard (~9 samples of ~9 KB each per scene: ~80 MB)
MANIFEST = "manifest.json"
META = "meta.json"
IN_RAM = ("origin",)  # small per-sample arrays kept in memory; the rest are mapped


class RowStack:
    """Rows of several memory-mapped arrays as one array, lazily.

    Indexing with a slice or an integer array gives another RowStack (no data read);
    ``np.asarray`` (or indexing with a tuple, e.g. ``a[:, 0]``) reads the rows it covers.
    So ``SceneBatch.select`` stays lazy and ``model_inputs`` reads one batch at a time.
    """

    def __init__(self, parts: Sequence[np.ndarray], index: np.ndarray | None = None):
        self.parts = list(parts)
        sizes = np.array([len(p) for p in self.parts], dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(sizes)])  # [P + 1]
        self.index = index  # [N] global rows, or None = all rows in order
        self.dtype = self.parts[0].dtype
        self.shape = (len(self),) + self.parts[0].shape[1:]
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return int(self.starts[-1]) if self.index is None else len(self.index)

    def _rows(self) -> np.ndarray:
        return np.arange(self.starts[-1]) if self.index is None else self.index

    def __getitem__(self, key: Any) -> "RowStack | np.ndarray":
        if isinstance(key, tuple):
            return np.asarray(self)[key]
        if isinstance(key, (int, np.integer)):
            return self.read(np.array([self._rows()[key]]))[0]
        return RowStack(self.parts, self._rows()[key])

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self.read(self._rows())
        return out if dtype is None else out.astype(dtype)

    def read(self, rows: np.ndarray) -> np.ndarray:
        """The global ``rows`` (any order) as one array."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty((len(rows),) + self.parts[0].shape[1:], dtype=self.dtype)
        part = np.searchsorted(self.starts, rows, side="right") - 1  # [N]
        for p in np.unique(part):
            at = np.flatnonzero(part == p)
            out[at] = self.parts[p][rows[at] - self.starts[p]]
        return out


def shard_dir(cache_dir: Path, key: str, shard_scenes: int) -> Path:
    return Path(cache_dir) / f"shards-{key}-{shard_scenes}"


def _write_shard(folder: Path, result: "in_memory._ChunkResult") -> int:
    """Write one shard atomically (a temporary folder renamed at the end); its samples."""
    tmp = folder.with_name(folder.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    count = 0
    if result.batches:
        batch = SceneBatch.concat(result.batches)
        count = len(batch)
        for f in fields(SceneBatch):
            value = getattr(batch, f.name)
            if f.name == "focal_ids":
                value = np.asarray(value, dtype=str)
            if value is not None:
                np.save(tmp / f"{f.name}.npy", value)
        np.save(tmp / "is_focal.npy", np.concatenate(result.is_focal))
        np.save(tmp / "scene_rows.npy", np.array([len(b) for b in result.batches], dtype=np.int64))
    meta = {"samples": count, "scene_ids": result.scene_ids, "sources": result.sources, "cities": result.cities,
            "skipped": result.skipped}
    (tmp / META).write_text(json.dumps(meta))
    os.replace(tmp, folder)
    return count


def _build_shard(task: tuple[str, list[str], str | None, dict]) -> tuple[str, int]:
    folder, paths, map_dir, cfg = task
    result = in_memory._ChunkBuilder(map_dir, cfg)(paths)
    return folder, _write_shard(Path(folder), result)


def build_shards(sources: Sequence[Path], map_dir: Path | None, cfg: SceneConfig, cache_dir: Path,
                 workers: int | None = None, shard_scenes: int = SHARD_SCENES, progress: bool = True) -> Path:
    """Build (or finish) the sharded cache of ``sources``; returns its folder."""
    key = in_memory.cache_key(sources, map_dir, cfg)
    root = shard_dir(cache_dir, key, shard_scenes)
    if (root / MANIFEST).exists():
        return root
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob("shard-*.tmp-*"):  # a build killed mid-shard
        shutil.rmtree(stale, ignore_errors=True)
    paths = [str(p) for p in sources]
    chunks = [paths[i : i + shard_scenes] for i in range(0, len(paths), shard_scenes)]
    names = [f"shard-{i:05d}" for i in range(len(chunks))]
    todo = [(str(root / n), c, str(map_dir) if map_dir else None, asdict(cfg))
            for n, c in zip(names, chunks) if not (root / n / META).exists()]
    if len(todo) < len(chunks):
        LOG.info("sharded cache %s: %d of %d shards already built", root, len(chunks) - len(todo), len(chunks))
    bar = tqdm(total=sum(len(t[1]) for t in todo), desc="building shards", unit="scene", disable=not progress)
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    if workers == 1:
        for task in todo:
            _build_shard(task)
            bar.update(len(task[1]))
    else:
        with ProcessPoolExecutor(workers) as pool:
            sizes = {t[0]: len(t[1]) for t in todo}
            for folder, _ in pool.map(_build_shard, todo):
                bar.update(sizes[folder])
    bar.close()
    manifest = {"format": SHARD_FORMAT, "key": key, "shards": names, "scenes": len(paths)}
    tmp = root / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest))
    os.replace(tmp, root / MANIFEST)
    return root


def open_shards(root: Path) -> "in_memory.Samples":
    """The samples of a complete sharded cache, memory-mapped."""
    root = Path(root)
    manifest = json.loads((root / MANIFEST).read_text())
    columns: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(SceneBatch)}
    is_focal, scene_of, scene_ids, sources, cities, skipped = [], [], [], [], [], []
    for name in manifest["shards"]:
        folder = root / name
        meta = json.loads((folder / META).read_text())
        skipped += [SkippedFile(Path(p), why) for p, why in meta["skipped"]]
        if meta["samples"]:
            for f in fields(SceneBatch):
                path = folder / f"{f.name}.npy"
                if path.exists():
                    columns[f.name].append(np.load(path, mmap_mode=None if f.name in IN_RAM + ("focal_ids",) else "r"))
            is_focal.append(np.load(folder / "is_focal.npy"))
            rows = np.load(folder / "scene_rows.npy")
            scene_of.append(np.repeat(np.arange(len(rows)) + len(scene_ids), rows))
        scene_ids += meta["scene_ids"]
        sources += meta["sources"]
        cities += meta["cities"]
    batch: dict[str, Any] = {}
    for f in fields(SceneBatch):
        parts = columns[f.name]
        if f.name == "focal_ids":
            batch[f.name] = [str(i) for p in parts for i in p.tolist()]
        elif not parts:
            batch[f.name] = None
        elif f.name in IN_RAM:
            batch[f.name] = np.concatenate(parts)
        else:
            batch[f.name] = RowStack(parts)
    return in_memory.Samples(SceneBatch(**batch), np.concatenate(scene_of), np.concatenate(is_focal),
                             scene_ids, sources, skipped, cities)


def shard_of_rows(samples: "in_memory.Samples") -> np.ndarray | None:
    """[S] the shard each sample row lives in, or None for in-memory samples."""
    agents = samples.batch.agents
    if not isinstance(agents, RowStack):
        return None
    return np.searchsorted(agents.starts, agents._rows(), side="right") - 1


def in_memory_copy(samples: "in_memory.Samples") -> "in_memory.Samples":
    """The same samples with every array read into memory (for code that does array math)."""
    batch = {f.name: (np.asarray(v) if isinstance(v := getattr(samples.batch, f.name), RowStack) else v)
             for f in fields(SceneBatch)}
    return in_memory.Samples(SceneBatch(**batch), samples.scene_of, samples.is_focal, samples.scene_ids,
                             samples.sources, samples.skipped, samples.cities)
