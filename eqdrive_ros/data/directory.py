"""Finding and reading every scene under a directory (AV1 CSVs and AV2 folders)."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

from eqdrive_ros.data.argoverse1 import is_av1_file, read_av1_csv
from eqdrive_ros.data.argoverse2 import is_av2_folder, read_av2_scenario
from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.records import Scene

logger = logging.getLogger(__name__)

SCENE_KINDS_HELP = "*.csv / *.csv.gz Argoverse 1 files or Argoverse 2 folders with scenario_*.parquet"


@dataclass
class SkippedFile:
    """A scene source that could not be read, and why."""

    path: Path
    reason: str


def list_scene_sources(root: Path, limit: int | None = None) -> list[Path]:
    """Every scene source under ``root``, sorted by relative path (deterministic).

    A source is an AV1 file (``*.csv``, ``*.csv.gz``) or an AV2 scenario folder (a
    folder holding ``scenario_*.parquet``; not searched further). Hidden files and
    folders are ignored. ``root`` may itself be one source. ``limit`` keeps the first
    ``limit`` sources.

    Raises:
        DataError: ``root`` does not exist or holds no scene source.
        ValueError: ``limit`` is not positive.
    """
    if limit is not None and limit < 1:
        raise ValueError(f"limit must be a positive number of scenes or None, got {limit!r}")
    root = Path(root)
    if not root.exists():
        raise DataError(root, "scene directory not found")
    if root.is_file() or is_av2_folder(root):
        if root.is_dir() or is_av1_file(root):
            return [root]
        raise DataError(root, f"not a scene file (expected {SCENE_KINDS_HELP})")

    sources: list[Path] = []
    for folder, subfolders, files in os.walk(root):
        here = Path(folder)
        subfolders[:] = [name for name in subfolders if not name.startswith(".")]
        scenario_folders = [name for name in subfolders if is_av2_folder(here / name)]
        sources.extend(here / name for name in scenario_folders)
        subfolders[:] = [name for name in subfolders if name not in scenario_folders]
        sources.extend(here / name for name in files if not name.startswith(".") and is_av1_file(here / name))
    if not sources:
        raise DataError(root, f"no scenes found (expected {SCENE_KINDS_HELP})")
    sources.sort(key=lambda path: path.relative_to(root).parts)
    return sources if limit is None else sources[:limit]


def read_scene(path: Path) -> Scene:
    """Read one scene source: an AV1 ``.csv``/``.csv.gz`` file or an AV2 folder.

    Raises:
        DataError: unrecognised kind of path, or the reader's own DataError.
    """
    path = Path(path)
    if path.is_dir() or path.name.endswith(".parquet"):
        return read_av2_scenario(path)
    if is_av1_file(path):
        return read_av1_csv(path)
    if not path.exists():
        raise DataError(path, "file not found")
    raise DataError(path, f"not a scene file (expected {SCENE_KINDS_HELP})")


def read_scenes(root: Path, limit: int | None = None) -> tuple[list[Scene], list[SkippedFile]]:
    """Read every scene under ``root`` (see :func:`list_scene_sources`).

    Sources that raise :class:`DataError` are skipped, each logged as a warning and
    returned with its reason; everything else is returned in source order.

    Raises:
        DataError: ``root`` does not exist or holds no scene source.
    """
    scenes: list[Scene] = []
    skipped: list[SkippedFile] = []
    for source in list_scene_sources(root, limit=limit):
        try:
            scenes.append(read_scene(source))
        except DataError as error:
            logger.warning("skipping %s", error)
            skipped.append(SkippedFile(path=source, reason=error.problem))
    if skipped:
        logger.warning("read %d scenes from %s, skipped %d bad ones", len(scenes), root, len(skipped))
    return scenes, skipped
