"""Each agent forecast by the model trained for its history: short-history routing.

The shipped model trained on tracks observed at every one of the ``t_in`` past steps. A
track the node picked up during the last 2 s has fewer, and on such tracks a model
trained on them too (``eqdrive-train --min-past-steps 2``, shipped as
``models/eqdrive_av1_short.pt``) is much better: out of fold on 7,331 such tracks of the
Argoverse 1 scenes, minFDE 1.832 -> 1.368 m and MR 0.224 -> 0.147 (model card). On
tracks with a full history it is worse in MR (+6.7 % on the AGENT), so each agent goes to
one of the two by its number of observed steps: the batch is split, never doubled.
"""

from __future__ import annotations

import filecmp
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.errors import CheckpointError, UsageError
from eqdrive_ros.inference import Forecast, Forecaster, merge_forecasts, scene_config_for
from eqdrive_ros.resources import default_model_path, default_short_history_model_path

LOG = logging.getLogger(__name__)

OFF = 0  # short_history_below_steps: every agent by the main model
NODE_HINT = "give a short-history model trained with the main model's config, or set short_history_below_steps: 0"


def observed_steps(batch: SceneBatch) -> np.ndarray:
    """[B] int: observed past steps of each row's focal agent (slot 0)."""
    return batch.agent_mask[:, 0, :].sum(axis=1)


def check_compatible(main: Forecaster, short: Forecaster, hint: str = NODE_HINT) -> None:
    """Both models must read the same scenes and answer the same modes and horizon
    (UsageError naming what differs, then ``hint``)."""
    a, b = main.model.cfg, short.model.cfg
    differs = [name for name, x, y in (("scene inputs", scene_config_for(a), scene_config_for(b)),
                                       ("num_modes", a.num_modes, b.num_modes), ("t_out", a.t_out, b.t_out))
               if x != y]
    if differs:
        raise UsageError(f"the short-history model does not fit the main model ({', '.join(differs)} differ); {hint}")


class RoutedForecaster:
    """Agents with fewer than ``below_steps`` observed steps are forecast by ``short``,
    the others by ``main``; the answer keeps the batch's row order. Quacks like a
    Forecaster for the node (``model`` and ``backend_name`` are the main model's)."""

    def __init__(self, main: Forecaster, short: Forecaster, below_steps: int, short_path: Path | None = None,
                 hint: str = NODE_HINT, parallel: bool = False) -> None:
        t_in = main.model.cfg.t_in
        if not 1 <= below_steps <= t_in:
            raise UsageError(f"short_history_below_steps must be in 1..{t_in} (the model's history) or 0 = off; "
                             f"got {below_steps}")
        check_compatible(main, short, hint)
        self.main = main
        self.short = short
        self.below_steps = below_steps
        self.short_path = short_path  # where ``short`` came from (for logs)
        self.last_short = 0  # rows the short-history model answered in the last predict
        self.short_total = 0
        # parallel: the rows run on max(main.split, 2) threads at once (ONNX Runtime releases
        # the GIL), the short-history rows and as many main rows as balance the load on this
        # thread, the other main rows in equal parts on the helpers: never more calls at once
        # than the main model's split alone would make (more would only contend for the cores)
        self.parallel = parallel
        self.workers = max(main.split, 2)
        self._executor: ThreadPoolExecutor | None = None

    def _pool(self) -> ThreadPoolExecutor:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=self.workers - 1, thread_name_prefix="routed-forecast")
        return self._executor

    def close(self) -> None:
        """Stop the helper threads (parallel mode, the models' splits); predict starts them again."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        self.main.close()
        self.short.close()

    def reset_counts(self) -> None:
        """Forget what the warm-up routed: the counts describe live cycles."""
        self.last_short = 0
        self.short_total = 0

    @property
    def model(self):  # the main model: its config sizes the node's scenes and outputs
        return self.main.model

    @property
    def backend_name(self) -> str:
        return self.main.backend_name

    @property
    def parallel_rows(self) -> int:  # a batch of main rows only runs as the main model's split
        return self.main.parallel_rows

    def predict(self, batch: SceneBatch) -> Forecast:
        is_short = observed_steps(batch) < self.below_steps  # [B]
        count = int(is_short.sum())
        self.last_short = count
        self.short_total += count
        if count == 0:
            return self.main.predict(batch)
        if count == len(batch):
            return self.short.predict(batch)
        rows_short, rows_main = np.flatnonzero(is_short), np.flatnonzero(~is_short)
        if not self.parallel:
            parts = [self.main.predict(batch.select(rows_main)), self.short.predict(batch.select(rows_short))]
            return merge_forecasts(batch, [rows_main, rows_short], parts)
        share = -(-len(batch) // self.workers)  # rows per thread (the two models cost about alike per row)
        lead = max(share - count, 0)  # main rows that follow the short rows on this thread
        rest = [r for r in np.array_split(rows_main[lead:], self.workers - 1) if len(r)]
        pending = [self._pool().submit(self.main.predict_one_call, batch.select(r)) for r in rest]
        rows, parts = [rows_short], [self.short.predict_one_call(batch.select(rows_short))]
        if lead:
            rows.append(rows_main[:lead])
            parts.append(self.main.predict_one_call(batch.select(rows_main[:lead])))
        return merge_forecasts(batch, rows + rest, parts + [p.result() for p in pending])


def forecaster_from_params(values: dict[str, Any], model: Path | None = None) -> tuple[Forecaster | RoutedForecaster, Path]:
    """The forecaster the predictor's parameters ask for (node and offline replay): the
    main model (``model``, else ``model_path``, else the shipped one) and, unless
    ``short_history_below_steps`` is 0, the short-history model beside it
    (``short_history_model_path``; empty = the shipped one, used only beside the shipped
    main model). Returns it and the main model's path. CheckpointError / UsageError."""
    main_path = model or (Path(values["model_path"]) if values["model_path"] else default_model_path())
    threads = max(int(values["torch_threads"]), 1)
    split = int(values["model_split"])
    main = Forecaster.from_checkpoint(main_path, backend=values["backend"], threads=threads, split=split)
    below = int(values["short_history_below_steps"])
    if below == OFF:
        return main, main_path
    if values["short_history_model_path"]:
        short_path = Path(values["short_history_model_path"])
    elif not _same_content(main_path, default_model_path()):
        LOG.warning("short-history routing off: model_path is not the shipped model and short_history_model_path "
                    "is empty (the shipped short-history model pairs with the shipped model only)")
        return main, main_path
    elif not default_short_history_model_path().is_file():
        LOG.warning("short-history routing off: the shipped %s is missing (an install without it); every agent is "
                    "forecast by %s", default_short_history_model_path(), main_path)
        return main, main_path
    else:
        short_path = default_short_history_model_path()
    try:
        short = Forecaster.from_checkpoint(short_path, backend=values["backend"], threads=threads)
    except CheckpointError as exc:
        raise CheckpointError(f"cannot load the short-history model ({exc}); fix short_history_model_path, or set "
                              "short_history_below_steps: 0 to forecast every agent with model_path") from None
    return RoutedForecaster(main, short, below, short_path, parallel=bool(values["short_history_parallel"])), main_path


def _same_content(a: Path, b: Path) -> bool:
    """The same checkpoint: one file, or a copy of it (an installed and a source-tree copy)."""
    try:
        return a.resolve() == b.resolve() or filecmp.cmp(a, b, shallow=False)
    except OSError:
        return False
