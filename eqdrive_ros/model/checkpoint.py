"""Checkpoints: config dict + state_dict + user extras (metrics, epoch, ...).

Format (``torch.save`` of a plain dict, loadable with ``weights_only=True``)::

    {"format": "eqdrive-checkpoint", "version": 1, "config": {...},
     "state_dict": {...}, "extra": {...}}

``extra`` may hold str/int/float/bool/None, lists/tuples/dicts of those, tensors, and
numpy scalars/arrays (converted to Python numbers/lists on save).
"""

from __future__ import annotations

import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch

from eqdrive_ros.errors import CheckpointError  # defined torch-free, so CLIs can catch it cheaply

from .config import EqDriveConfig
from .eqdrive import EqDrive

FORMAT = "eqdrive-checkpoint"
CHECKPOINT_MODE = 0o644
VERSION = 1

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint"]


def _plain(value: Any, where: str) -> Any:
    """Convert ``extra`` to types that ``torch.load(weights_only=True)`` accepts."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    try:
        import numpy as np
        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"checkpoint extra {where} has unsupported type {type(value).__name__}; "
                    "use numbers, strings, lists, dicts, tensors or numpy values")


def save_checkpoint(path: str | os.PathLike, model: EqDrive, extra: dict | None = None) -> Path:
    """Write ``model`` (config + weights) and ``extra`` to ``path`` atomically."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.cfg.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "extra": _plain(dict(extra or {}), "extra"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, CHECKPOINT_MODE)  # mkstemp makes 0600; checkpoints are shared files
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> tuple[EqDrive, dict]:
    """Load a checkpoint written by :func:`save_checkpoint` -> (model in eval mode, extra).

    Raises :class:`CheckpointError` for a missing file, a corrupt or foreign file, and a
    config / state_dict mismatch, saying what is wrong and what to do.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path} (check the path / the 'model_path' parameter; "
                              "train one with the trainer or point to an existing .pt file)")
    if not path.is_file():
        raise CheckpointError(f"checkpoint path is not a file: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError,
            OSError, AttributeError, ImportError, IndexError, KeyError, TypeError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: the file is corrupt, truncated or not a "
                              f"torch checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}). "
                              "Re-export it with eqdrive_ros.model.save_checkpoint.") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a torch file but not an EqDrive checkpoint (no format={FORMAT!r} "
                              "marker); save it with eqdrive_ros.model.save_checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')!r}, this code reads "
                              f"version {VERSION}")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{path} lacks a valid {key!r} entry (corrupt checkpoint)")
    try:
        cfg = EqDriveConfig.from_dict(payload["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: its config does not match this version of EqDriveConfig: {exc}") from exc
    model = EqDrive(cfg)
    state = payload["state_dict"]
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in set(own) & set(state)
                    if not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)
    if missing or unexpected or shapes:
        def head(items: list[str]) -> str:
            return ", ".join(items[:5]) + (f" (+{len(items) - 5} more)" if len(items) > 5 else "")
        problems = []
        if missing:
            problems.append(f"missing {len(missing)} tensor(s): {head(missing)}")
        if unexpected:
            problems.append(f"unexpected {len(unexpected)} tensor(s): {head(unexpected)}")
        if shapes:
            problems.append(f"shape mismatch: {head(shapes)}")
        raise CheckpointError(f"{path}: the weights do not match the stored config ({'; '.join(problems)}). "
                              "The checkpoint was edited or written by an incompatible model version; retrain or re-export it.")
    model.load_state_dict(state, strict=True)
    model.to(map_location)
    model.eval()
    extra = payload.get("extra") or {}
    return model, dict(extra)
