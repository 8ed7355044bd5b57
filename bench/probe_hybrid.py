"""Probe: the MLP with lanes' 6 endpoints as extra proposals of the goal selection.

Out of fold on a cross-validation run: fold k's EqDrive scores its proposals (heatmap p
over N proposals, frame F); fold k's MLP with lanes predicts 6 endpoints with
probabilities q. The selection (greedy coverage + refinement + centroid, the model's own
settings) then chooses the 6 goals from the pool [(1 - w) p, w q] and EqDrive completes
them. w = 0 is EqDrive alone. Inference only; scored paired against w = 0 and against
the MLP with lanes.

    PYTHONPATH=. .venv/bin/python bench/probe_hybrid.py --cv runs/cv_goal --w 0,0.1,0.2,0.3 \\
        --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map \\
        --set <the shipped selection, make cv's SELECTION> [--folds 0,1,3]

Measured (models/README.md, "The MLP with lanes' endpoints in the goal selection"): chosen
on folds 0, 1, 3 (w 0.3, r 0.25: minFDE -4.2 +- 1.6 %, MR +3.8 +- 4.1 % against w 0), it
did not hold on folds 2, 4 (minFDE +0.1 +- 1.7 %, MR +17.6 +- 6.0 %): not shipped.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from eqdrive_ros.baselines.mlp import predict_mlp
from eqdrive_ros.evaluation.evaluator import out_of_fold
from eqdrive_ros.evaluation.statistics import mean_se, paired_difference
from eqdrive_ros.inference import model_inputs, rank_modes, scene_config_for
from eqdrive_ros.metrics import forecast_errors
from eqdrive_ros.model.goal_decoder import choose_goals, heatmap, place_goals
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.training.cross_validation import load_fold_models, scene_folds
from eqdrive_ros.training.samples import cached_samples

CHUNK = 512


def to_frame(xy: Tensor, origin: Tensor, heading: Tensor, scale: float) -> Tensor:
    """Centred metres [B, ..., 2] -> frame F of each row (origin [B, 2], unit x axis
    heading [B, 2]), model units."""
    shape = (-1,) + (1,) * (xy.dim() - 2)
    c, s = (v.reshape(shape) for v in heading.unbind(-1))
    ex, ey = (xy - origin.reshape(shape + (2,))).unbind(-1)
    return torch.stack([c * ex + s * ey, -s * ex + c * ey], -1) / scale


def completed_centred(model, goal, goals: Tensor, origin: Tensor, heading: Tensor) -> Tensor:  # type: ignore[no-untyped-def]
    """The model's completions to goals [B, H, 2] (frame F) -> [B, H, T, 2] centred metres."""
    f = model.goal_decoder.complete_to(goal.ctx, goals.transpose(0, 1).to(goal.ctx.dtype), goal.vel)  # [H, B, T, 2]
    c, s = (v[:, None] for v in heading.unbind(-1))  # [B, 1]
    fx, fy = f.unbind(-1)  # [H, B, T]
    xy = torch.stack([c * fx - s * fy, s * fx + c * fy], -1)
    return origin[:, None, None] + xy.transpose(0, 1) * model.cfg.scale


@torch.inference_mode()
def hybrid(model, mlp, batch, w: float) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """([B, H, T, 2] centred metres, [B, H]) of EqDrive with the MLP's endpoints pooled at weight w."""
    cfg = model.cfg
    trajs, probs = [], []
    for start in range(0, len(batch), CHUNK):
        part = batch.select(np.arange(start, min(start + CHUNK, len(batch))))
        x = model_inputs(part)
        out = model(x.agents, x.agent_mask, x.lanes, x.lane_mask)
        g = out.goal
        prob = heatmap(g.logits, g.vel, cfg, False)  # [B, N]
        pos = g.pos
        origin = x.agents[:, 0, -1]  # [B, 2] centred metres: frame F's origin
        if w > 0:
            mt, mq = predict_mlp(mlp, part)  # [B, 6, T, 2] centred metres, [B, 6]
            atoms = to_frame(torch.from_numpy(mt[:, :, -1]).float(), origin, out.heading, cfg.scale)  # [B, 6, 2]
            prob = torch.cat([(1 - w) * prob, w * torch.from_numpy(mq).float()], 1)
            pos = torch.cat([pos, atoms], 1)
        idx, mass = choose_goals(prob, pos, cfg, False, vel=g.vel)
        goals = place_goals(prob, pos, idx, cfg, False, vel=g.vel)  # [B, H, 2]
        traj = completed_centred(model, g, goals, origin, out.heading)  # [B, H, T, 2]
        p = mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)
        trajs.append(traj.double().numpy())
        probs.append(p.double().numpy())
    return rank_modes(np.concatenate(trajs), np.concatenate(probs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cv", type=Path, required=True, help="cross-validation run with the MLP with lanes per fold")
    ap.add_argument("--data", type=Path, required=True, help="the run's scenes (Argoverse 1 forecasting)")
    ap.add_argument("--map", type=Path, help="the HD map the run trained with")
    ap.add_argument("--w", default="0,0.1,0.2,0.3", help="weights of the MLP's endpoints (comma list; 0 = EqDrive)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an inference setting of the fold models (repeatable)")
    ap.add_argument("--folds", default="", help="score only these folds' scenes (comma list; default: all)")
    args = ap.parse_args(argv)
    only = [int(v) for v in args.folds.split(",") if v.strip()] or None
    folds = load_fold_models(args.cv, parse_settings(args.set), only=only)
    first = next(m for m in folds.model if m is not None)
    samples = cached_samples([args.data], args.map, scene_config_for(first.model.cfg), None, progress=False)
    rows = np.flatnonzero(samples.is_focal)
    fold_of_row = scene_folds(args.cv, samples)[samples.scene_of[rows]]
    if only is not None:
        keep = np.isin(fold_of_row, only)
        rows, fold_of_row = rows[keep], fold_of_row[keep]
    batch = samples.subset(rows).batch
    gt = batch.future[:, 0]
    ref = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, m=m: predict_mlp(m, b) if m else None)
                                                     for m in folds.mlp_lanes])(batch), gt)
    print(f"{len(rows)} scenes; MLP with lanes minFDE {mean_se(ref['minFDE']).fmt()} MR {mean_se(ref['MR']).fmt()}")
    base = None
    for w in [float(v) for v in args.w.split(",")]:
        t0 = time.perf_counter()
        fn = out_of_fold(fold_of_row, [(lambda b, f=f, m=m: hybrid(f.model, m, b, w) if f else None)
                                       for f, m in zip(folds.model, folds.mlp_lanes)])
        err = forecast_errors(*fn(batch), gt)
        base = err if base is None else base
        line = f"w {w:.2f}: minFDE {err['minFDE'].mean():.4f} MR {err['MR'].mean():.4f} brier {err['brier_minFDE'].mean():.4f}"
        for name, other in (("vs w0", base), ("vs MLP+lanes", ref)):
            for k in ("minFDE", "MR"):
                d = paired_difference(err[k], other[k])
                line += f" | {name} Δ{k} {100 * d.relative:+.1f} ± {100 * d.relative_se:.1f} %"
        print(line + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
