"""An ensemble of goal-decoder models that averages their proposal heatmaps.

Pooling finished modes (ensemble.py) throws away what a goal decoder knows: where the
probability lies between its H choices. Here every member scores its proposals
(goal_decoder.py, frame F -- the same frame for every member: F depends on the scene
only); the pooled proposals [B, M * N] carry probability p / M, the goals are chosen from
them by the members' own selection rule (greedy coverage + refinement, one config: the
first member's; pools M times as large), and every member completes each chosen goal; the completions are
averaged. Neighbour slots keep the first member's prediction. Latency: M forwards.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .eqdrive import EqDrive, EqDriveOutput
from .goal_decoder import choose_goals, heatmap, place_goals


class GoalEnsemble(nn.Module):
    def __init__(self, members: Sequence[EqDrive]) -> None:
        super().__init__()
        if not members:
            raise ValueError("an ensemble needs at least one member")
        for i, m in enumerate(members):
            if m.goal_decoder is None:
                raise ValueError(f"ensemble member {i} has no goal decoder: heatmap averaging needs goal models "
                                 "(pool finished modes instead: eqdrive-eval --ensemble-select merge)")
        sizes = {(m.cfg.num_modes, m.cfg.t_out, m.cfg.scale) for m in members}
        if len(sizes) != 1:
            raise ValueError("ensemble members must share num_modes, t_out and scale")
        self.members = nn.ModuleList(members)
        self.cfg = members[0].cfg

    def forward(self, agents: Tensor, agent_mask: Tensor, lanes: Tensor, lane_mask: Tensor) -> EqDriveOutput:
        """As :meth:`EqDrive.forward` (inference): EqDriveOutput with the focal slot chosen
        from the averaged heatmap."""
        cfg = self.cfg
        outs = [m(agents, agent_mask, lanes, lane_mask) for m in self.members]
        goals = [o.goal for o in outs]
        M = len(outs)
        prob = torch.cat([heatmap(g.logits, g.vel, cfg, self.training) / M for g in goals], 1)  # [B, M N]
        pos = torch.cat([g.pos for g in goals], dim=1)  # [B, M N, 2] frame F, model units
        vel = goals[0].vel  # [B, 2] the same for every member (it depends on the scene only)
        idx, mass = choose_goals(prob, pos, cfg, self.training, members=M, vel=vel)  # M times the proposals
        chosen = place_goals(prob, pos, idx, cfg, self.training, members=M, vel=vel).transpose(0, 1)  # [H, B, 2]
        focal_f = torch.stack([m.goal_decoder.complete_to(g.ctx, chosen, g.vel)
                               for m, g in zip(self.members, goals)]).mean(0)  # [H, B, T, 2]
        c, s = outs[0].heading.unbind(-1)  # [B] each
        fx, fy = focal_f.unbind(-1)  # [H, B, T]
        xy = torch.stack([c[:, None] * fx - s[:, None] * fy, s[:, None] * fx + c[:, None] * fy], dim=-1)  # [H, B, T, 2]
        origin = agents[:, 0, -1]  # [B, 2] the focal agent's last position (frame F's origin)
        focal = origin[:, None, None] + xy.transpose(0, 1) * cfg.scale  # [B, H, T, 2] metres
        traj = outs[0].traj.clone()
        traj[:, 0] = focal.to(traj.dtype)
        logits = torch.log(mass.clamp_min(cfg.goal_min_mass))
        return EqDriveOutput(traj=traj, logits=logits, probs=torch.softmax(logits, dim=-1))
