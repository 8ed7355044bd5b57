"""Probe: a learned second stage that moves the 6 selected goals, given the proposal pool.

Why: on the re-run's fold models (out of fold, all 3,997 scenes) the 64 likeliest refined
proposals hold a point within 2 m of the true endpoint in 95 % of scenes (nearest one
0.74 m away on average), while the 6 goals the selection picks from them miss 14.6 % of
scenes (minFDE 1.57 m): the loss is in choosing 6 points from the pool, not in the pool.

What: for every sample, the fold model that never trained on its scene gives its pool (64
positions and probabilities in frame F) and its 6 goals (the shipped selection). A small
head sees, for each goal h, every pool proposal m relative to it ([dx, dy, |d|, log p_m])
and the goal's own covered mass, pools them by attention and outputs an offset (bounded by
``--max-move-m``) and a mode logit. It is trained winner-takes-all (the goal nearest the
truth moves onto it: Huber; the logits learn which goal is nearest: cross-entropy), per
fold k on the out-of-fold outputs of the samples of the other folds' scenes (stacking:
the heads never see a truth of fold k), then scored on fold k's AGENT samples: the moved
goals completed by the fold model, paired against the shipped selection. Inference only
for the forecaster; no retraining of EqDrive.

    PYTHONPATH=. .venv/bin/python bench/probe_goal_set.py --cv runs/cv_goal \\
        --data ../shared/data/argoverse1/forecasting --map ../shared/data/argoverse1/hd_map \\
        --set <the shipped selection> [--folds-score 2,4]

Measured (models/README.md, "Scorer or selection?"): on folds 0, 1, 3 with the defaults
(~30,000 training samples per head, 6 epochs, ~3 min per head here) minFDE -0.1 +- 0.1 %,
MR +0.8 +- 0.8 % against the shipped selection: nothing learned, not confirmed further.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from eqdrive_ros.baselines.mlp import predict_mlp
from eqdrive_ros.evaluation.evaluator import out_of_fold
from eqdrive_ros.evaluation.statistics import mean_se, paired_difference
from eqdrive_ros.inference import model_inputs, rank_modes, scene_config_for
from eqdrive_ros.metrics import forecast_errors
from eqdrive_ros.model.goal_decoder import choose_goals, heatmap, likeliest, place_goals
from eqdrive_ros.overrides import parse_settings
from eqdrive_ros.training.cross_validation import load_fold_models, scene_folds
from eqdrive_ros.training.samples import cached_samples
from probe_hybrid import completed_centred, to_frame

CHUNK = 512
POOL = 64


@dataclass
class PoolFeatures:
    pool_pos: Tensor  # [S, M, 2] frame F, model units
    pool_logp: Tensor  # [S, M] log probability (-30 where empty)
    goals: Tensor  # [S, H, 2]
    goal_logm: Tensor  # [S, H] log covered mass
    speed: Tensor  # [S] |vel| model units per step
    truth: Tensor  # [S, 2] true endpoint in F (model units)


@torch.inference_mode()
def forward_parts(model, part):  # type: ignore[no-untyped-def]
    """The fold model's pool, goals and what completion needs, for one chunk."""
    cfg = model.cfg
    x = model_inputs(part)
    out = model(x.agents, x.agent_mask, x.lanes, x.lane_mask)
    g = out.goal
    prob = heatmap(g.logits, g.vel, cfg, False)  # [B, N]
    idx, mass = choose_goals(prob, g.pos, cfg, False, vel=g.vel)
    goals = place_goals(prob, g.pos, idx, cfg, False, vel=g.vel)  # [B, H, 2]
    p, _, pos = likeliest(prob, g.pos, POOL)  # [B, M], [B, M, 2]
    return g, goals, mass, p, pos, x.agents[:, 0, -1], out.heading


def extract(model, batch) -> PoolFeatures:  # type: ignore[no-untyped-def]
    cols: dict[str, list[Tensor]] = {k: [] for k in PoolFeatures.__dataclass_fields__}
    scale = model.cfg.scale
    for start in range(0, len(batch), CHUNK):
        part = batch.select(np.arange(start, min(start + CHUNK, len(batch))))
        g, goals, mass, p, pos, origin, heading = forward_parts(model, part)
        truth = to_frame(torch.from_numpy(part.future[:, 0, -1]).float(), origin, heading, scale)
        cols["pool_pos"].append(pos.float())
        cols["pool_logp"].append(torch.log(p.float().clamp_min(1e-13)))
        cols["goals"].append(goals.float())
        cols["goal_logm"].append(torch.log(mass.float().clamp_min(1e-6)))
        cols["speed"].append(g.vel.float().norm(dim=-1))
        cols["truth"].append(truth.float())
    return PoolFeatures(**{k: torch.cat(v) for k, v in cols.items()})


class GoalSetHead(nn.Module):
    """goal h x pool proposal m pair features -> attention pooling -> offset, logit per goal."""

    def __init__(self, width: int, max_move: float) -> None:
        super().__init__()
        self.pair = nn.Sequential(nn.Linear(5, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.attn = nn.Linear(width, 1)
        self.out = nn.Sequential(nn.Linear(width + 3, width), nn.ReLU(), nn.Linear(width, 3))
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)
        self.max_move = max_move

    def forward(self, f: PoolFeatures, rows: Tensor | slice) -> tuple[Tensor, Tensor]:
        """-> moved goals [B, H, 2], logits [B, H]."""
        goals, pos, logp = f.goals[rows], f.pool_pos[rows], f.pool_logp[rows]
        d = pos[:, None] - goals[:, :, None]  # [B, H, M, 2]
        dist = d.norm(dim=-1, keepdim=True)
        others = (goals[:, :, None] - goals[:, None]).norm(dim=-1)  # [B, H, H]
        nearest_other = (others + torch.eye(goals.shape[1]) * 1e3).min(-1).values  # [B, H]
        feat = torch.cat([d, dist, logp[:, None, :, None].expand(dist.shape),
                          nearest_other[..., None, None].expand(dist.shape)], -1)  # [B, H, M, 5]
        e = self.pair(feat)  # [B, H, M, W]
        a = torch.softmax(self.attn(e).squeeze(-1), dim=-1)  # [B, H, M]
        ctx = (a[..., None] * e).sum(-2)  # [B, H, W]
        extra = torch.stack([f.goal_logm[rows], f.speed[rows, None].expand(goals.shape[:2]), nearest_other], -1)
        o = self.out(torch.cat([ctx, extra], -1))  # [B, H, 3]
        move = torch.tanh(o[..., :2]) * self.max_move
        return goals + move, f.goal_logm[rows] + o[..., 2]


def train_head(f: PoolFeatures, epochs: int, width: int, max_move: float, seed: int) -> GoalSetHead:
    torch.manual_seed(seed)
    head = GoalSetHead(width, max_move)
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3, weight_decay=0.01)
    n = len(f.truth)
    steps = epochs * ((n + 255) // 256)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        for rows in torch.randperm(n, generator=gen).split(256):
            moved, logits = head(f, rows)
            dist = (moved - f.truth[rows, None]).norm(dim=-1)  # [B, H]
            best = dist.argmin(-1)
            wta = nn.functional.huber_loss(dist.gather(1, best[:, None]).squeeze(1), torch.zeros(len(rows)),
                                           delta=0.2)
            ce = nn.functional.cross_entropy(logits, best)
            loss = wta + 0.1 * ce
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return head.eval()


@torch.inference_mode()
def predict(model, head: GoalSetHead | None, batch) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """([B, H, T, 2] centred metres, [B, H]) with the head's goals (None: the shipped selection)."""
    trajs, probs = [], []
    for start in range(0, len(batch), CHUNK):
        part = batch.select(np.arange(start, min(start + CHUNK, len(batch))))
        g, goals, mass, p, pos, origin, heading = forward_parts(model, part)
        if head is None:
            q = mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)
        else:
            f = PoolFeatures(pos.float(), torch.log(p.float().clamp_min(1e-13)), goals.float(),
                             torch.log(mass.float().clamp_min(1e-6)), g.vel.float().norm(dim=-1),
                             torch.zeros(len(part), 2))
            goals, logits = head(f, slice(None))
            q = torch.softmax(logits, -1)
        trajs.append(completed_centred(model, g, goals, origin, heading).double().numpy())
        probs.append(q.double().numpy())
    return rank_modes(np.concatenate(trajs), np.concatenate(probs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cv", type=Path, required=True, help="cross-validation run (fold models + MLP with lanes)")
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--map", type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="inference setting (repeatable)")
    ap.add_argument("--folds-score", default="", help="score only these folds (comma list; default all)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--max-move-m", type=float, default=4.0)
    ap.add_argument("--train-rows", type=int, default=40000, help="training samples per head at most")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    folds = load_fold_models(args.cv, parse_settings(args.set))
    first = folds.model[0]
    scale = first.model.cfg.scale
    samples = cached_samples([args.data], args.map, scene_config_for(first.model.cfg), None, progress=False)
    fold_of = scene_folds(args.cv, samples)[samples.scene_of]  # [S] every sample's fold
    rng = np.random.default_rng(args.seed)
    # out-of-fold features of training candidates: per fold, a random share of its samples
    per_fold = args.train_rows // (folds.folds - 1)
    t0 = time.perf_counter()
    feats: dict[int, tuple[np.ndarray, PoolFeatures]] = {}
    for k, f in enumerate(folds.model):
        rows = np.flatnonzero(fold_of == k)
        rows = np.sort(rng.choice(rows, size=min(per_fold, len(rows)), replace=False))
        feats[k] = (rows, extract(f.model, samples.batch.select(rows)))
    print(f"features of {sum(len(r) for r, _ in feats.values())} samples in {time.perf_counter() - t0:.0f} s",
          flush=True)
    score = [int(v) for v in args.folds_score.split(",") if v.strip()] or list(range(folds.folds))
    agent_rows = np.flatnonzero(samples.is_focal)
    fold_of_row = fold_of[agent_rows]
    keep = np.isin(fold_of_row, score)
    agent_rows, fold_of_row = agent_rows[keep], fold_of_row[keep]
    batch = samples.batch.select(agent_rows)
    gt = batch.future[:, 0]
    heads: list[GoalSetHead | None] = [None] * folds.folds
    for k in score:
        parts = [feats[j][1] for j in range(folds.folds) if j != k]
        train = PoolFeatures(**{n: torch.cat([getattr(p, n) for p in parts]) for n in PoolFeatures.__dataclass_fields__})
        t1 = time.perf_counter()
        heads[k] = train_head(train, args.epochs, args.width, args.max_move_m / scale, args.seed)
        print(f"fold {k}: head trained on {len(train.truth)} samples of the other folds in "
              f"{time.perf_counter() - t1:.0f} s", flush=True)
    ref = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, m=m: predict_mlp(m, b) if m else None)
                                                     for m in folds.mlp_lanes])(batch), gt)
    base = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, f=f: predict(f.model, None, b))
                                                      for f in folds.model])(batch), gt)
    new = forecast_errors(*out_of_fold(fold_of_row, [(lambda b, f=f, h=h: predict(f.model, h, b))
                                                     for f, h in zip(folds.model, heads)])(batch), gt)
    print(f"{len(agent_rows)} scenes of folds {score}")
    for name, err in (("MLP with lanes", ref), ("shipped selection", base), ("goal-set head", new)):
        line = f"{name:18s} minFDE {mean_se(err['minFDE']).fmt()} MR {mean_se(err['MR']).fmt()} " \
               f"brier {err['brier_minFDE'].mean():.3f}"
        if err is new:
            for k in ("minFDE", "MR", "brier_minFDE"):
                line += f" | vs shipped Δ{k} {paired_difference(err[k], base[k]).fmt()}"
        if err is not ref:
            for k in ("minFDE", "MR"):
                line += f" | vs MLP+lanes Δ{k} {paired_difference(err[k], ref[k]).fmt()}"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
