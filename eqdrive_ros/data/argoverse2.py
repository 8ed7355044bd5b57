"""Argoverse 2 motion-forecasting scenario reader (parquet tracks + JSON lane map).

A scenario folder holds ``scenario_<id>.parquet`` (one row per track per timestep,
10 Hz, steps 0..49 observed, 50..109 future; test-split scenarios stop at 49) and
``log_map_archive_<id>.json`` (lane segments with centerlines).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from eqdrive_ros.data.errors import DataError
from eqdrive_ros.data.files import read_json
from eqdrive_ros.data.records import Centerline, Scene

AV2_NUM_OBSERVED = 50  # 5 s at 10 Hz
AV2_STEP_SECONDS = 0.1
NANOSECONDS_PER_SECOND = 1e9
AV2_CITIES: tuple[str, ...] = ("austin", "dearborn", "miami", "palo-alto", "pittsburgh", "washington-dc")
SCENARIO_GLOB = "scenario_*.parquet"
SCENARIO_PREFIX = "scenario_"
MAP_PREFIX = "log_map_archive_"
MIN_CENTERLINE_POINTS = 2
_MAX_SHOWN = 3  # how many distinct values an error message lists

COL_TRACK_ID = "track_id"
COL_OBJECT_TYPE = "object_type"
COL_OBJECT_CATEGORY = "object_category"
COL_TIMESTEP = "timestep"
COL_X = "position_x"
COL_Y = "position_y"
COL_HEADING = "heading"
COL_VX = "velocity_x"
COL_VY = "velocity_y"
COL_SCENARIO_ID = "scenario_id"
COL_START = "start_timestamp"
COL_FOCAL = "focal_track_id"
COL_CITY = "city"
AV2_COLUMNS: tuple[str, ...] = (  # the columns read (others, e.g. observed, are ignored)
    COL_TRACK_ID,
    COL_OBJECT_TYPE,
    COL_OBJECT_CATEGORY,
    COL_TIMESTEP,
    COL_X,
    COL_Y,
    COL_HEADING,
    COL_VX,
    COL_VY,
    COL_SCENARIO_ID,
    COL_START,
    COL_FOCAL,
    COL_CITY,
)
_FLOAT_COLUMNS = (COL_X, COL_Y, COL_HEADING, COL_VX, COL_VY)


def is_av2_folder(path: Path) -> bool:
    """True if ``path`` is a folder holding a ``scenario_*.parquet`` file."""
    path = Path(path)
    return path.is_dir() and any(path.glob(SCENARIO_GLOB))


def read_av2_scenario(folder: Path) -> Scene:
    """Read one Argoverse 2 scenario folder into a dense :class:`Scene`.

    ``folder`` is the scenario folder (or its ``scenario_<id>.parquet`` file). Returns
    ``N`` tracks in order of first appearance, ``T = max timestep + 1`` (110, or 50 for
    a test-split scenario, which then has ``has_future == False``):
    ``xy`` [N, T, 2] float64 (NaN where absent), ``valid`` [N, T] bool,
    ``timestamps`` [T] = start_timestamp / 1e9 + 0.1 t, ``num_observed`` 50, the focal
    track from ``focal_track_id``, ``lanes`` from the map JSON, and in ``extra``:
    ``"heading"`` [N, T] float64 rad, ``"velocity"`` [N, T, 2] float64 m/s (both NaN where
    absent), ``"object_category"`` list[int] [N] (0 fragment .. 3 focal) and
    ``"start_timestamp_ns"`` float.

    Raises:
        DataError: missing/ambiguous files, missing columns, non-finite positions,
            bad or duplicate timesteps, fewer than 50 steps, unknown city, focal track
            absent, or a malformed map.
    """
    parquet_path = _scenario_file(Path(folder))
    table = _read_table(parquet_path)
    n_rows = table.num_rows
    if n_rows == 0:
        raise DataError(parquet_path, "no rows")
    col = {name: table.column(name) for name in AV2_COLUMNS}

    scenario_id = _single_value(parquet_path, col[COL_SCENARIO_ID], COL_SCENARIO_ID)
    city = _single_value(parquet_path, col[COL_CITY], COL_CITY)
    if city not in AV2_CITIES:
        raise DataError(parquet_path, f"unknown city {city!r} (expected one of {', '.join(AV2_CITIES)})")
    focal_id = _single_value(parquet_path, col[COL_FOCAL], COL_FOCAL)
    start_ns = float(_single_value(parquet_path, col[COL_START], COL_START))
    if not np.isfinite(start_ns):
        raise DataError(parquet_path, f"non-finite {COL_START}")

    step = _int_column(parquet_path, col[COL_TIMESTEP], COL_TIMESTEP)  # [R]
    if step.min() < 0:
        raise DataError(parquet_path, f"row {int(np.argmin(step))}: negative timestep {int(step.min())}")
    num_steps = int(step.max()) + 1
    if num_steps < AV2_NUM_OBSERVED:
        raise DataError(parquet_path, f"only {num_steps} timesteps, expected at least {AV2_NUM_OBSERVED}")

    values = {name: _float_column(parquet_path, col[name], name) for name in _FLOAT_COLUMNS}  # each [R]
    for name in (COL_X, COL_Y):
        finite = np.isfinite(values[name])
        if not finite.all():
            raise DataError(parquet_path, f"row {int(np.argmin(finite))}: non-finite {name}")

    track_column = _string_column(parquet_path, col[COL_TRACK_ID], COL_TRACK_ID)  # [R]
    names, first, inverse = np.unique(track_column, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # [N] by first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    track = rank[inverse]  # [R]
    first_rows = first[order]  # [N]
    track_ids = [str(name) for name in names[order]]
    num_tracks = len(track_ids)

    key = track * num_steps + step  # [R]
    counts = np.bincount(key, minlength=num_tracks * num_steps)
    if counts.max() > 1:
        row = int(np.flatnonzero(counts[key] > 1)[0])
        raise DataError(
            parquet_path, f"row {row}: duplicate row for track {track_ids[track[row]]} at timestep {step[row]}"
        )
    if focal_id not in track_ids:
        raise DataError(parquet_path, f"focal track {focal_id!r} has no rows")

    object_types = _string_column(parquet_path, col[COL_OBJECT_TYPE], COL_OBJECT_TYPE)[first_rows]  # [N]
    categories = _int_column(parquet_path, col[COL_OBJECT_CATEGORY], COL_OBJECT_CATEGORY)[first_rows]  # [N]

    def dense(*arrays: np.ndarray) -> np.ndarray:
        out = np.full((num_tracks, num_steps, len(arrays)), np.nan, dtype=np.float64)  # [N, T, k]
        for k, array in enumerate(arrays):
            out[track, step, k] = array
        return out

    valid = np.zeros((num_tracks, num_steps), dtype=bool)  # [N, T]
    valid[track, step] = True
    timestamps = start_ns / NANOSECONDS_PER_SECOND + AV2_STEP_SECONDS * np.arange(num_steps)  # [T]

    map_path = parquet_path.with_name(f"{MAP_PREFIX}{_file_id(parquet_path)}.json")
    return Scene(
        scene_id=scenario_id,
        city=city,
        timestamps=timestamps,
        track_ids=track_ids,
        object_types=[str(kind) for kind in object_types],
        xy=dense(values[COL_X], values[COL_Y]),
        valid=valid,
        num_observed=AV2_NUM_OBSERVED,
        focal_index=track_ids.index(focal_id),
        lanes=read_av2_map(map_path),
        source=parquet_path.parent,
        extra={
            "heading": dense(values[COL_HEADING])[..., 0],  # [N, T]
            "velocity": dense(values[COL_VX], values[COL_VY]),  # [N, T, 2]
            "object_category": [int(c) for c in categories],  # [N]
            "start_timestamp_ns": start_ns,
        },
    )


def read_av2_map(path: Path) -> list[Centerline]:
    """Lane centerlines of an AV2 ``log_map_archive_<id>.json``, in file order.

    Each ``lane_segments[*]`` becomes one :class:`Centerline` with ``lane_id`` the
    segment id as a string, ``xy`` [n, 2] float64 from its ``centerline`` x, y (z is
    dropped) and ``successors`` its ``successors`` ids as strings (None if not listed).

    Raises:
        DataError: missing file, invalid JSON, no ``lane_segments``, a centerline with
            fewer than 2 points or non-numeric / non-finite coordinates, or
            ``successors`` that is not a list of ids.
    """
    path = Path(path)
    document = read_json(path, "map file")
    segments = document.get("lane_segments") if isinstance(document, Mapping) else None
    if not isinstance(segments, Mapping):
        raise DataError(path, "no 'lane_segments' object")
    lanes = []
    for key, segment in segments.items():
        lane_id = str(segment.get("id", key)) if isinstance(segment, Mapping) else str(key)
        points = segment.get("centerline") if isinstance(segment, Mapping) else None
        if not isinstance(points, list) or len(points) < MIN_CENTERLINE_POINTS:
            raise DataError(path, f"lane {lane_id}: centerline needs at least {MIN_CENTERLINE_POINTS} points")
        try:
            xy = np.array([(p["x"], p["y"]) for p in points], dtype=np.float64)  # [n, 2]
        except (KeyError, TypeError, ValueError):
            raise DataError(path, f"lane {lane_id}: centerline points need numeric 'x' and 'y'") from None
        if not np.isfinite(xy).all():
            raise DataError(path, f"lane {lane_id}: non-finite centerline coordinates")
        lanes.append(Centerline(lane_id=lane_id, xy=xy, successors=_successors(path, lane_id, segment)))
    return lanes


def _successors(path: Path, lane_id: str, segment: Mapping) -> tuple[str, ...] | None:
    """A segment's ``successors`` ids as strings; None when the key is absent or null."""
    successors = segment.get("successors")
    if successors is None:
        return None
    if not isinstance(successors, list) or not all(
        isinstance(s, (int, str)) and not isinstance(s, bool) for s in successors
    ):
        raise DataError(path, f"lane {lane_id}: 'successors' must be a list of lane ids")
    return tuple(str(s) for s in successors)


def _scenario_file(path: Path) -> Path:
    """The one ``scenario_*.parquet`` of a scenario folder (or the file itself)."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise DataError(path, "scenario folder not found")
    files = sorted(path.glob(SCENARIO_GLOB))
    if not files:
        raise DataError(path, f"no {SCENARIO_GLOB} in folder")
    if len(files) > 1:
        raise DataError(path, f"{len(files)} {SCENARIO_GLOB} files in one folder, expected one")
    return files[0]


def _file_id(parquet_path: Path) -> str:
    """``<id>`` of ``scenario_<id>.parquet``."""
    return parquet_path.stem[len(SCENARIO_PREFIX) :] if parquet_path.stem.startswith(SCENARIO_PREFIX) else parquet_path.stem


def _read_table(path: Path) -> pa.Table:
    """The scenario table with every required column; DataError otherwise."""
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException) as error:
        raise DataError(path, f"not a readable parquet file: {error}") from None
    missing = [name for name in AV2_COLUMNS if name not in schema.names]
    if missing:
        raise DataError(path, f"missing columns {', '.join(missing)}")
    try:
        return pq.read_table(path, columns=list(AV2_COLUMNS))
    except (OSError, pa.ArrowException) as error:
        raise DataError(path, f"cannot read parquet data: {error}") from None


def _single_value(path: Path, column: pa.ChunkedArray, name: str) -> object:
    """The one value a per-scenario column holds in every row."""
    if column.null_count:
        raise DataError(path, f"null {name}")
    distinct = column.unique().to_pylist()
    if len(distinct) != 1:
        shown = ", ".join(repr(v) for v in distinct[:_MAX_SHOWN]) + (", ..." if len(distinct) > _MAX_SHOWN else "")
        raise DataError(path, f"{len(distinct)} different {name} values ({shown}), expected one")
    return distinct[0]


def _float_column(path: Path, column: pa.ChunkedArray, name: str) -> np.ndarray:
    """A numeric column as float64 [R] (nulls become NaN)."""
    if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise DataError(path, f"column {name} has type {column.type}, expected a number")
    return column.cast(pa.float64()).to_numpy(zero_copy_only=False).astype(np.float64, copy=True)


def _int_column(path: Path, column: pa.ChunkedArray, name: str) -> np.ndarray:
    """An integer column as int64 [R]; floats must be whole numbers; no nulls."""
    if column.null_count:
        raise DataError(path, f"null {name} values")
    if pa.types.is_integer(column.type):
        return column.to_numpy().astype(np.int64)
    values = _float_column(path, column, name)
    if not (np.isfinite(values).all() and (values == np.round(values)).all()):
        raise DataError(path, f"column {name} holds non-integer values")
    return values.astype(np.int64)


def _string_column(path: Path, column: pa.ChunkedArray, name: str) -> np.ndarray:
    """A string column as a numpy unicode array [R]."""
    if column.null_count:
        raise DataError(path, f"null {name} values")
    if not (pa.types.is_string(column.type) or pa.types.is_large_string(column.type)):
        try:
            column = column.cast(pa.string())
        except pa.ArrowException as error:
            raise DataError(path, f"column {name} is not text: {error}") from None
    return np.array(column.to_pylist())
