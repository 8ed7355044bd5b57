"""Argoverse 1.1 motion-forecasting CSV reader (``<id>.csv`` or ``<id>.csv.gz``).

Long format, one row per (track, timestamp), header
``TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`` (any column order, extra columns are
ignored). A scene has exactly 50 distinct timestamps at nominally 10 Hz: the first 20
are the observation, the last 30 the future. The timestamps are not evenly spaced in
every scene, so rows are indexed by timestep (rank of their timestamp) and the raw
stamps are kept in ``Scene.timestamps``.

Parsing uses the C ``csv`` module and vectorised numpy conversions (about 4 ms for a
typical scene) so that thousands of scenes can be cached quickly.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.files import read_bytes
from eqdrive_ros.data.records import Scene

COL_TIMESTAMP = "TIMESTAMP"
COL_TRACK_ID = "TRACK_ID"
COL_OBJECT_TYPE = "OBJECT_TYPE"
COL_X = "X"
COL_Y = "Y"
COL_CITY = "CITY_NAME"
AV1_COLUMNS: tuple[str, ...] = (COL_TIMESTAMP, COL_TRACK_ID, COL_OBJECT_TYPE, COL_X, COL_Y, COL_CITY)

AV1_NUM_STEPS = 50  # 2 s observation + 3 s future at 10 Hz
AV1_NUM_OBSERVED = 20
AV1_CITIES: tuple[str, ...] = ("MIA", "PIT")
AV1_FOCAL_TYPE = "AGENT"
AV1_SUFFIXES: tuple[str, ...] = (".csv.gz", ".csv")  # longest first: strip ".csv.gz" whole

_MAX_SHOWN = 5  # how many offending names/values an error message lists


def av1_scene_id(path: Path) -> str:
    """Scene id of an AV1 file: its name without ``.csv`` / ``.csv.gz``."""
    name = Path(path).name
    for suffix in AV1_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def is_av1_file(path: Path) -> bool:
    """True if ``path`` has an AV1 scene file name (``*.csv`` or ``*.csv.gz``)."""
    return Path(path).name.lower().endswith(AV1_SUFFIXES)


def read_av1_csv(path: Path) -> Scene:
    """Read one Argoverse 1.1 forecasting scene into a dense :class:`Scene`.

    Returns a scene with ``N`` tracks in order of first appearance in the file:
    ``xy`` [N, 50, 2] float64 (NaN where not observed), ``valid`` [N, 50] bool,
    ``timestamps`` [50] float64 raw seconds, ``num_observed`` 20 and ``focal_index``
    the one ``AGENT`` track. gzip input is detected by its magic bytes, so both
    ``.csv`` and ``.csv.gz`` work.

    Raises:
        DataError: the file is missing, empty, not CSV/gzip/UTF-8, lacks a column,
            has an unparsable or non-finite number, a duplicate (track, timestamp) row,
            other than 50 timestamps, not exactly one AGENT, or a city other than
            exactly one of MIA / PIT.
    """
    path = Path(path)
    rows = _read_rows(path)
    header = [name.strip() for name in rows[0]]
    column = _column_positions(path, header)

    records = rows[1:]
    if all(records):
        lines = list(range(2, len(records) + 2))  # [R] 1-based file line of each row
    else:  # blank lines inside the file: skip them, keep true line numbers
        lines = [line for line, row in enumerate(records, start=2) if row]
        records = [row for row in records if row]
    if not records:
        raise DataError(path, "no data rows (header only)")
    width = len(header)
    if set(map(len, records)) != {width}:
        bad = next(i for i, row in enumerate(records) if len(row) != width)
        raise DataError(path, f"line {lines[bad]}: {len(records[bad])} fields, expected {width}")
    columns = list(zip(*records))

    stamps = _float_column(path, columns, column[COL_TIMESTAMP], COL_TIMESTAMP, lines)  # [R]
    x = _float_column(path, columns, column[COL_X], COL_X, lines)  # [R]
    y = _float_column(path, columns, column[COL_Y], COL_Y, lines)  # [R]
    city = _single_city(path, columns[column[COL_CITY]])

    timestamps, step = np.unique(stamps, return_inverse=True)  # [T], [R]
    num_steps = timestamps.size  # 50 (train/val), or 20 (test split: the observation only)
    if num_steps not in (AV1_NUM_OBSERVED, AV1_NUM_STEPS):
        few = "only " if num_steps < AV1_NUM_STEPS else ""
        raise DataError(path, f"{few}{num_steps} timesteps, expected {AV1_NUM_STEPS} "
                        f"(or {AV1_NUM_OBSERVED} for a test-split scene)")

    track, first_rows, track_ids = _index_tracks(columns[column[COL_TRACK_ID]])
    num_tracks = len(track_ids)

    _check_duplicates(path, track, step, track_ids, timestamps, lines)
    object_types = _track_types(path, columns[column[COL_OBJECT_TYPE]], track, first_rows, track_ids, lines)
    agents = [i for i, kind in enumerate(object_types) if kind == AV1_FOCAL_TYPE]
    if len(agents) != 1:
        found = "no" if not agents else f"{len(agents)}"
        raise DataError(path, f"{found} {AV1_FOCAL_TYPE} tracks, expected exactly one")

    xy = np.full((num_tracks, num_steps, 2), np.nan, dtype=np.float64)  # [N, T, 2]
    xy[track, step, 0] = x
    xy[track, step, 1] = y
    valid = np.zeros((num_tracks, num_steps), dtype=bool)  # [N, T]
    valid[track, step] = True

    return Scene(
        scene_id=av1_scene_id(path),
        city=city,
        timestamps=timestamps,
        track_ids=track_ids,
        object_types=object_types,
        xy=xy,
        valid=valid,
        num_observed=AV1_NUM_OBSERVED,
        focal_index=agents[0],
        lanes=None,
        source=path,
    )


def _read_rows(path: Path) -> list[list[str]]:
    """All CSV rows of a plain or gzipped file, header first; DataError if empty."""
    raw = read_bytes(path, "file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise DataError(path, f"not UTF-8 text (byte {error.start})") from None
    if not text.strip():
        raise DataError(path, "empty file")
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as error:
        raise DataError(path, f"malformed CSV: {error}") from None
    while rows and not rows[0]:  # leading blank lines
        rows.pop(0)
    return rows


def _column_positions(path: Path, header: list[str]) -> dict[str, int]:
    """Position of every required column in ``header``."""
    missing = [name for name in AV1_COLUMNS if name not in header]
    if missing:
        raise DataError(path, f"missing columns {', '.join(missing)} (header: {','.join(header)})")
    doubled = sorted({name for name in AV1_COLUMNS if header.count(name) > 1})
    if doubled:
        raise DataError(path, f"repeated columns {', '.join(doubled)}")
    return {name: header.index(name) for name in AV1_COLUMNS}


def _float_column(
    path: Path, columns: list[tuple[str, ...]], position: int, name: str, lines: list[int]
) -> np.ndarray:
    """Column ``name`` as finite float64 [R]; DataError names the first bad row."""
    text = columns[position]
    try:
        values = np.array(text, dtype=np.float64)
    except ValueError:
        for i, item in enumerate(text):
            try:
                float(item)
            except ValueError:
                raise DataError(path, f"line {lines[i]}: cannot parse {name} {item!r} as a number") from None
        raise  # pragma: no cover - numpy and float() disagree
    finite = np.isfinite(values)
    if not finite.all():
        i = int(np.argmin(finite))
        count = int((~finite).sum())
        more = f" ({count} non-finite values in all)" if count > 1 else ""
        raise DataError(path, f"line {lines[i]}: non-finite {name} {text[i]!r}{more}")
    return values


def _index_tracks(track_column: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Track index of every row [R], first row of every track [N] and the ids [N].

    Tracks are numbered in order of first appearance in the file.
    """
    names, first, inverse = np.unique(np.array(track_column), return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # [N] sorted-name index by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[inverse], first[order], [str(name) for name in names[order]]


def _single_city(path: Path, cities: tuple[str, ...]) -> str:
    """The file's one city, which must be a known AV1 city."""
    names = sorted({city.strip() for city in set(cities)})
    expected = " or ".join(AV1_CITIES)
    if len(names) > 1:
        raise DataError(path, f"several cities {', '.join(names[:_MAX_SHOWN])} (expected one per file)")
    if names[0] not in AV1_CITIES:
        raise DataError(path, f"unknown city {names[0]!r} (expected {expected})")
    return names[0]


def _check_duplicates(
    path: Path,
    track: np.ndarray,  # [R]
    step: np.ndarray,  # [R]
    track_ids: list[str],
    timestamps: np.ndarray,  # [T]
    lines: list[int],
) -> None:
    """DataError if any (track, timestamp) pair occurs twice."""
    key = track * AV1_NUM_STEPS + step  # [R]
    counts = np.bincount(key, minlength=len(track_ids) * AV1_NUM_STEPS)
    if counts.max() > 1:
        rows = np.flatnonzero(counts[key] > 1)
        first, second = int(rows[0]), int(rows[np.flatnonzero(key[rows] == key[rows[0]])[1]])
        raise DataError(
            path,
            f"lines {lines[first]} and {lines[second]}: duplicate row for track {track_ids[track[first]]} "
            f"at TIMESTAMP {float(timestamps[step[first]])!r}",
        )


def _track_types(
    path: Path,
    types: tuple[str, ...],
    track: np.ndarray,  # [R]
    first: np.ndarray,  # [N] first row of each track
    track_ids: list[str],
    lines: list[int],
) -> list[str]:
    """OBJECT_TYPE of each track [N]; DataError if a track changes type."""
    kinds = np.char.strip(np.array(types))  # [R]
    per_track = kinds[first]  # [N]
    changed = np.flatnonzero(per_track[track] != kinds)
    if changed.size:
        i = int(changed[0])
        raise DataError(
            path,
            f"line {lines[i]}: track {track_ids[track[i]]} is {str(kinds[i])!r} here but "
            f"{str(per_track[track[i]])!r} on line {lines[int(first[track[i]])]}",
        )
    return [str(kind) for kind in per_track]
