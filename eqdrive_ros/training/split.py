"""Train / validation splits of dataset scenes: by PLACE (default) or by scene id.

Neighbouring Argoverse scene ids often come from one drive (~13 % of the shared scenes
overlap another in time and place), so a split by scene id puts the same streets and
vehicles on both sides and flatters anything that memorises places. The place split
hashes the focal agent's ``cell_m`` grid cell at t0 (the last observed step): every
scene whose focal agent ends in one cell falls on the same side, so validation scores
streets the model has not trained on.

Cross-validation (``place_folds``) deals whole cells to K folds, so every scene is
validated exactly once, by a model that never saw its cell.
"""

from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np

SPLITS = ("place", "scene")
DEFAULT_CELL_M = 500.0
_SCENE_SALT = "eqdrive-split-v1"
_PLACE_SALT = "eqdrive-place-split-v1"


def _unit_hash(text: str) -> float:
    digest = hashlib.sha1(text.encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def is_validation_scene(scene_id: str, val_fraction: float, salt: str = _SCENE_SALT) -> bool:
    """Deterministic split by scene id (stable across machines, runs and file order)."""
    return _unit_hash(f"{salt}:{scene_id}") < val_fraction


def place_cell(city: str, xy: np.ndarray, cell_m: float = DEFAULT_CELL_M) -> str:
    """The grid cell of a city-frame position [2] (float64) as a stable key."""
    ix, iy = (int(np.floor(float(v) / cell_m)) for v in np.asarray(xy, dtype=np.float64).reshape(2))
    return f"{city}:{ix}:{iy}"


def is_validation_place(city: str, xy: np.ndarray, val_fraction: float, cell_m: float = DEFAULT_CELL_M) -> bool:
    """Deterministic split by place: the hash of ``xy``'s ``cell_m`` grid cell in ``city``."""
    return _unit_hash(f"{_PLACE_SALT}:{cell_m:g}:{place_cell(city, xy, cell_m)}") < val_fraction


def validation_scenes(split: str, scene_ids: Sequence[str], cities: Sequence[str], focal_xy: np.ndarray,
                      val_fraction: float, cell_m: float = DEFAULT_CELL_M) -> np.ndarray:
    """[N] bool: which scenes validate. ``focal_xy`` [N, 2] is each scene's focal agent at t0
    in the city frame (float64); ``cities`` [N] the scenes' cities."""
    if split == "scene":
        return np.array([is_validation_scene(s, val_fraction) for s in scene_ids], dtype=bool)
    if split == "place":
        return np.array([is_validation_place(c, p, val_fraction, cell_m) for c, p in zip(cities, focal_xy)],
                        dtype=bool)
    raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")



def place_folds(cities: Sequence[str], focal_xy: np.ndarray, folds: int,
                cell_m: float = DEFAULT_CELL_M) -> tuple[np.ndarray, dict[str, int]]:
    """Cross-validation folds by place, balanced by scenes: (``[N]`` int64 fold of each
    scene, {cell: fold}). ``focal_xy`` [N, 2] float64 is each scene's focal agent at t0 in
    the city frame. Whole ``cell_m`` cells go to folds, largest first, each to the fold
    with the fewest scenes so far (ties: the lower fold), so no cell is split and the
    folds come out as even as the cells allow (the shared AV1 scenes fall into 26 cells
    of 500 m, the largest with a fifth of them; hashing cells to folds left one fold
    with 47 % of the scenes). Deterministic for a given set of scenes."""
    if folds < 2:
        raise ValueError(f"cross-validation needs at least 2 folds, got {folds}")
    keys = [place_cell(c, p, cell_m) for c, p in zip(cities, focal_xy)]
    counts: dict[str, int] = {}
    for key in keys:
        counts[key] = counts.get(key, 0) + 1
    load = [0] * folds
    cell_fold: dict[str, int] = {}
    for key in sorted(counts, key=lambda c: (-counts[c], _unit_hash(f"{_PLACE_SALT}:{cell_m:g}:{c}"))):
        k = min(range(folds), key=lambda f: (load[f], f))
        cell_fold[key] = k
        load[k] += counts[key]
    return np.array([cell_fold[key] for key in keys], dtype=np.int64), cell_fold


def folds_of_cells(cities: Sequence[str], focal_xy: np.ndarray, cell_fold: dict[str, int],
                   cell_m: float = DEFAULT_CELL_M) -> np.ndarray:
    """[N] int64: each scene's fold under a stored {cell: fold} assignment, -1 for a scene
    whose cell no fold holds (no model of the run left it out)."""
    return np.array([cell_fold.get(place_cell(c, p, cell_m), -1) for c, p in zip(cities, focal_xy)], dtype=np.int64)
