"""Distillation: teacher models' proposal heatmaps as a second target for the scores.

A heatmap ensemble (``eqdrive-eval --cv-ensemble``) misses less often than any of its
members, but every member costs the node a forward. Distillation keeps one forward: the
student's proposal scores learn, beside the Gaussian target around the true endpoint,
the teachers' averaged heatmap over the same proposals (model/loss.py, ``soft_target``),
weighted by ``TrainConfig.distill_weight``.

Teachers come as checkpoints or as cross-validation runs. Under ``--folds`` a run teaches
fold by fold: fold k's student learns from the run's fold-k model, which never saw fold
k's places either, so the student's out-of-fold score stays out of fold. The heatmaps are
computed once per training set, in eval mode with the training-time proposals (no
inference pruning: ``goal_reach_m`` and ``goal_max_candidates`` off), so that proposal j
of the teacher is proposal j of the student.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from eqdrive_ros.errors import UsageError
from eqdrive_ros.inference import apply_inference_settings, model_inputs
from eqdrive_ros.model.checkpoint import load_checkpoint
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.training.cross_validation import CV_FILE, FINAL, fold_dir
from eqdrive_ros.training.samples import Samples

LOG = logging.getLogger(__name__)

# what must agree between teacher and student for their proposals to be the same list
PROPOSAL_LAYOUT = ("num_lanes", "lane_points", "lane_origin_index", "lane_spacing_m", "goal_lane_stride",
                   "goal_grid_x_min_m", "goal_grid_x_max_m", "goal_grid_half_width_m", "goal_grid_step_m", "scale")
TRAINING_PROPOSALS = {"goal_reach_m": 0.0, "goal_max_candidates": 0}  # every proposal the student scores


def resolve_teachers(sources: Sequence[str | Path], fold: int | None) -> list[Path]:
    """The teacher checkpoints of a training run: each source is a checkpoint, or a
    cross-validation run whose fold-``fold`` model teaches (``fold`` None: a single run,
    which a cross-validation run cannot teach)."""
    out = []
    for source in sources:
        path = Path(source)
        if (path / CV_FILE).is_file():
            if fold is None:
                raise UsageError(f"{path} is a cross-validation run: it teaches fold by fold (--folds); "
                                 "for a single run name a checkpoint (.pt)")
            path = fold_dir(path, fold) / FINAL
            if not path.is_file():
                raise UsageError(f"teacher {path} does not exist: fold {fold} of {source} has not finished training")
        elif not path.is_file():
            raise UsageError(f"teacher {source} is neither a checkpoint nor a cross-validation run")
        out.append(path)
    return out


def _layout(cfg: EqDriveConfig) -> dict[str, object]:
    return {k: getattr(cfg, k) for k in PROPOSAL_LAYOUT}


@torch.inference_mode()
def teacher_heatmaps(teachers: Sequence[Path], samples: Samples, student: EqDriveConfig,
                     batch_size: int = 512, device: torch.device | str = "cpu") -> np.ndarray:
    """[S, N] float32: the teachers' proposal probabilities for every sample, averaged over
    the teachers (0 on invalid proposals; each row sums to 1)."""
    if not teachers:
        raise UsageError("distillation needs at least one teacher")
    total: np.ndarray | None = None
    for path in teachers:
        model, _ = load_checkpoint(path, map_location=device)
        if model.goal_decoder is None:
            raise UsageError(f"teacher {path} has no goal decoder: only proposal heatmaps can be distilled")
        if _layout(model.cfg) != _layout(student):
            diff = {k: (v, getattr(student, k)) for k, v in _layout(model.cfg).items() if v != getattr(student, k)}
            raise UsageError(f"teacher {path} proposes other goals than the student (teacher, student): {diff}")
        apply_inference_settings(model, TRAINING_PROPOSALS)
        model.eval()
        rows = []
        for start in range(0, len(samples), batch_size):
            x = model_inputs(samples.batch, slice(start, start + batch_size)).to(device)
            goal = model(x.agents, x.agent_mask, x.lanes, x.lane_mask).goal
            rows.append(torch.softmax(goal.logits.float(), dim=-1).cpu().numpy())  # -inf (invalid) -> 0
        heat = np.concatenate(rows)
        total = heat if total is None else total + heat
        LOG.info("teacher %s: heatmaps of %d samples (%d proposals each)", path, heat.shape[0], heat.shape[1])
    assert total is not None
    return total / len(teachers)
