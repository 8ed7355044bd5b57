"""Goal decoder: the focal agent's H futures from endpoint proposals, in frame F.

An alternative to :mod:`lane_decoder` (``EqDriveConfig.goal_decoder``), in the spirit of
TNT / DenseTNT: instead of regressing H trajectories and hoping that one lands near the
true endpoint, score a dense set of endpoint proposals, pick H of them that cover the
probability mass, then complete a trajectory to each. Frame F rotates and translates
with the scene, so everything here is equivariant by construction (as lane_decoder.py).

Shapes: B scenes, L candidates of K points, P lane proposals per candidate, G grid
proposals, N = L * P + G proposals, H modes, T = T_out steps, E = goal_hidden.

1. proposals [B, N, 2] in F (model units): every ``goal_lane_stride``-th point of every
   candidate from the agent's projection on (P per candidate), plus a fixed grid in F
   (``goal_grid_*``: endpoints off every candidate -- lane changes into lanes that start
   later, parking, lanes missing from the map); at inference ``goal_max_candidates``
   limits the lane proposals to the first candidates (the node's cost at junctions);
2. per proposal a feature [xy; tangent; arc length; xy - constant-velocity endpoint;
   is-lane], its candidate's pairing with the focal state (lane_pairing.py, a learned
   vector for grid proposals), with ``goal_lane_tokens`` its candidate's lane token, and
   the scene context [G in F; h; m; pooled pairs] go
   through one MLP (the first layer split by input, so the context is embedded once per
   scene) -> a score and an offset [B, N, 3]: refined proposal = proposal + offset;
3. selection (no gradient): with ``goal_select_midpoints`` (inference) the lane proposals
   first gain the midpoints between neighbours (:func:`lane_midpoints`: 1 m apart instead
   of 2 m, no extra scoring); among the ``goal_select_pool`` most likely proposals, H times
   the one whose ``goal_cover_m`` disc holds the most remaining probability (greedy
   coverage: the miss rate rewards covering, not the mode); at inference then
   ``goal_select_refine`` rounds that move each choice in turn to where the expected cost
   of the nearest choice, (1 - r) distance / goal_cover_m + r [miss], is least, with
   r = ``goal_select_r`` from minFDE-optimal (0) to MR-optimal (1), as DenseTNT; a
   choice's probability is the mass it covers; with ``goal_select_centroid`` (inference)
   each chosen goal then moves towards the centroid of that mass (:func:`centroid_step`);
   with ``goal_fast_cv_m`` (inference) the agents at least that fast over the horizon
   select with their own midpoints, temperature and disc (``goal_fast_*``, :func:`fast_rows`);
4. completion [H, B, T, 2]: a quadratic Bezier from the agent (its constant velocity as
   the start tangent) to the refined goal, plus a residual MLP of [context; goal; velocity].
   In training the true endpoint is completed too (teacher forcing, TNT) and the proposal
   scores learn a Gaussian-smoothed target around it (model/loss.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .config import EqDriveConfig
from .lane_pairing import LanePairing

GOAL_FEATURES = 8  # per proposal: xy, tangent, arc length, xy - CV endpoint, is-lane
NEIGHBOUR_FEATURES = 2  # with goal_neighbour_features: nearest neighbour now, nearest neighbour CV endpoint


def neighbour_features(props: Tensor, nb: Tensor, nb_valid: Tensor, range_units: float) -> Tensor:
    """props [R, P, 2] proposals, nb [R, S, 2, 2] the neighbours' (position now, constant-
    velocity endpoint) in the same frame, nb_valid [R, S] bool -> [R, P, 2]: per proposal
    the distance to the nearest valid neighbour position now and to the nearest valid
    neighbour endpoint, clamped at ``range_units`` and divided by it (1 = no neighbour
    within range, also with none at all). Distances: invariant under frame changes."""
    d = (props[:, :, None, None] - nb[:, None]).norm(dim=-1)  # [R, P, S, 2]
    d = d.masked_fill(~nb_valid[:, None, :, None], range_units)
    near = d.amin(2) if d.shape[2] else props.new_full(props.shape[:2] + (2,), range_units)  # [R, P, 2]
    return near.clamp(max=range_units) / range_units


@dataclass
class GoalOutput:
    """What the loss needs from the goal decoder (frame F, model units)."""

    logits: Tensor  # [B, N] proposal scores (-inf where invalid)
    anchor: Tensor  # [B, N, 2] proposals
    pos: Tensor  # [B, N, 2] refined proposals (anchor + offset)
    valid: Tensor  # [B, N] bool
    teacher: Tensor | None = None  # [B, T, 2] completion at the true endpoint (training)
    target: Tensor | None = None  # [B, T, 2] the true future (training)
    ctx: Tensor | None = None  # [B, E] scene context of the completion (goal_ensemble.py)
    vel: Tensor | None = None  # [B, 2] focal constant velocity in F, per step


def grid_proposals(cfg: EqDriveConfig) -> Tensor:
    """The fixed proposal grid in F, model units: [G, 2]."""
    xs = torch.arange(cfg.goal_grid_x_min_m, cfg.goal_grid_x_max_m + 1e-6, cfg.goal_grid_step_m)
    half = cfg.goal_grid_half_width_m
    ys = torch.arange(-half, half + 1e-6, cfg.goal_grid_step_m)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1) / cfg.scale


def selection_cost(dist: Tensor, radius: float | Tensor, r: float) -> Tensor:
    """The cost of answering with a goal at distance ``dist`` (pos units) from the truth
    (``radius`` a number or a tensor broadcasting against ``dist``):
    (1 - r) * dist / radius + r * [dist > radius] -- expected minFDE (r = 0) to the miss
    rate (r = 1), in units of the miss radius so that r alone sets the trade-off."""
    miss = (dist > radius).to(dist.dtype)
    return dist * ((1.0 - r) / radius) + miss * r if r < 1.0 else miss


def lane_midpoints(logits: Tensor, pos: Tensor, anchor: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The lane heatmap at twice its resolution along each candidate (inference only,
    ``goal_select_midpoints``): logits [B, L, P], refined pos and anchor [B, L, P, 2], valid
    [B, L, P] -> the same with the L (P - 1) midpoints appended, flat: [B, L (2P - 1)] and
    [B, L (2P - 1), 2]. A midpoint lies halfway between two neighbouring proposals (their
    refined positions averaged) with the mean of their probabilities, valid where both are;
    then every lane logit drops by log 2, so the lanes hold about the mass they were
    trained to hold against the grid (only the selection sees finer positions)."""
    B = logits.shape[0]
    mid_valid = valid[..., 1:] & valid[..., :-1]  # [B, L, P - 1]
    a = torch.where(mid_valid, logits[..., :-1], 0.0)  # finite where used (no -inf - -inf)
    b = torch.where(mid_valid, logits[..., 1:], 0.0)
    top = torch.maximum(a, b)
    mean = top + torch.log(0.5 * (torch.exp(a - top) + torch.exp(b - top)))  # log((e^a + e^b) / 2)
    mid_logits = torch.where(mid_valid, mean, float("-inf"))
    half = math.log(2.0)

    def join(x: Tensor, mid: Tensor) -> Tensor:
        return torch.cat([x.reshape((B, -1) + x.shape[3:]), mid.reshape((B, -1) + mid.shape[3:])], dim=1)

    return (join(logits, mid_logits) - half,
            join(pos, 0.5 * (pos[..., :-1, :] + pos[..., 1:, :])),
            join(anchor, 0.5 * (anchor[..., :-1, :] + anchor[..., 1:, :])),
            join(valid, mid_valid))


def fast_rows(cfg: EqDriveConfig, vel: Tensor, training: bool) -> Tensor | None:
    """vel [B, 2] the focal constant velocity (model units per step) -> [B] bool: the agents
    that select with the fast settings (``goal_fast_cv_m``: their constant-velocity
    distance over the horizon is at least that), or None when the setting is off or in
    training (inference only)."""
    if training or cfg.goal_fast_cv_m <= 0:
        return None
    return vel.norm(dim=-1) * (cfg.t_out * cfg.scale) >= cfg.goal_fast_cv_m


def heatmap(logits: Tensor, vel: Tensor, cfg: EqDriveConfig, training: bool) -> Tensor:
    """What the selection sees: logits [B, N], vel [B, 2] -> softmax(logits / T) [B, N],
    T = ``goal_select_temperature``, for the fast agents (:func:`fast_rows`)
    ``goal_fast_temperature`` when that is set."""
    fast = fast_rows(cfg, vel, training)
    if fast is None or cfg.goal_fast_temperature <= 0:
        return torch.softmax(logits / cfg.goal_select_temperature, dim=-1)
    temp = torch.where(fast, cfg.goal_fast_temperature, cfg.goal_select_temperature).to(logits.dtype)  # [B]
    return torch.softmax(logits / temp.unsqueeze(-1), dim=-1)


def midpoints_only_in(rows: Tensor, logits: Tensor, valid: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Undo :func:`lane_midpoints` outside ``rows`` [B] bool: logits [B, n + m] and valid
    (its output: n lane proposals, then m midpoints) -> the same where the other rows have
    their midpoints invalid (-inf) and their lane logits back at full mass (+ log 2)."""
    keep = rows.unsqueeze(-1)  # [B, 1]
    lane = torch.where(keep, logits[:, :n], logits[:, :n] + math.log(2.0))
    mid = logits[:, n:].masked_fill(~keep, float("-inf"))
    return torch.cat([lane, mid], dim=1), torch.cat([valid[:, :n], valid[:, n:] & keep], dim=1)


def stable_descending_order(x: Tensor) -> Tensor:
    """x [B, n] -> the indices [B, n] that sort each row descending, ties in index order
    (as ``sort(descending=True, stable=True)``), from an [B, n, n] rank count: exact, and
    an operator every ONNX opset has (no stable sort there). For small n (the H modes)."""
    n = x.shape[1]
    idx = torch.arange(n, device=x.device)
    xi, xj = x.unsqueeze(2), x.unsqueeze(1)  # [B, n (i), 1], [B, 1, n (j)]
    ahead = (xj > xi) | ((xj == xi) & (idx.view(1, 1, n) < idx.view(1, n, 1)))  # j goes before i
    rank = ahead.sum(-1)  # [B, n] each row's position, a permutation
    return torch.empty_like(rank).scatter_(1, rank, idx.expand_as(rank))


def likeliest(prob: Tensor, pos: Tensor, pool: int) -> tuple[Tensor, Tensor, Tensor]:
    """The ``pool`` most likely proposals: prob [B, N], pos [B, N, 2] -> their probabilities
    [B, M] (descending), indices [B, M] and positions [B, M, 2], M = min(pool, N)."""
    p, top = prob.topk(min(pool, prob.shape[1]), dim=-1)
    return p, top, pos.gather(1, top.unsqueeze(-1).expand(top.shape + (2,)))


def select_goals(prob: Tensor, pos: Tensor, num: int, pool: int, radius: float | Tensor,
                 refine: int = 0, r: float = 1.0, moves: int = 32, blur: float = 0.0) -> tuple[Tensor, Tensor]:
    """Choose ``num`` goals: prob [B, N] (sums to 1), pos [B, N, 2] -> indices [B, num]
    into N and the probability mass each choice covers [B, num] (descending).

    Objective: the expected :func:`selection_cost` of the goal nearest to an endpoint
    drawn from ``prob`` (``r`` from minFDE-optimal 0 to MR-optimal 1), over the ``pool``
    most likely proposals. Greedy coverage starts it: repeatedly the proposal whose
    ``radius`` disc holds the most remaining mass. ``refine`` rounds of coordinate descent
    then move each choice in turn to the one of the ``moves`` likeliest proposals that
    lowers the expected cost most (never raising it). A choice's probability is the mass
    it covers (each proposal counted once, by the first choice covering it). ``blur`` > 0
    (same units as ``pos``): the pool's masses are first spread over their pool neighbours
    by a Gaussian of that width (p <- K p, the pool's total kept), so the objective sees a
    smoothed heatmap. ``radius``: one for every row, or [B, 1, 1] per row. Vectorised over
    B, without gradient."""
    with torch.no_grad():
        B = prob.shape[0]
        p, top, pts = likeliest(prob, pos, pool)  # [B, M] descending, [B, M], [B, M, 2]
        m = p.shape[1]
        px, py = pts.unbind(-1)  # [B, M] each
        d2 = (px.unsqueeze(2) - px.unsqueeze(1)).square_()  # [B, M, M]
        dy = py.unsqueeze(2) - py.unsqueeze(1)
        d2.addcmul_(dy, dy)
        if blur > 0:
            kernel = torch.exp(d2 * (-0.5 / (blur * blur)))  # [B, M, M] symmetric, 1 on the diagonal
            smooth = torch.matmul(kernel, p.unsqueeze(-1)).squeeze(-1)  # [B, M]
            p = smooth * (p.sum(-1, keepdim=True) / smooth.sum(-1, keepdim=True))
        close = d2 <= radius * radius  # [B, M, M] bool
        near = close.to(p.dtype)
        rows = torch.arange(B, device=prob.device)
        tie = p * 1e-6  # ties (nothing left to cover) go to the most likely proposal not taken
        left = p.clone()
        taken = torch.zeros(B, m, dtype=torch.bool, device=prob.device)
        picks = []
        for _ in range(min(num, m)):
            cover = (near * left.unsqueeze(1)).sum(-1)  # [B, M] (a batched mat-vec: slow in torch)
            j = (cover.masked_fill(taken, -1.0) + tie).argmax(-1)  # [B]
            picks.append(j)
            taken[rows, j] = True
            left = left * (1.0 - near[rows, j])
        J = torch.stack(picks, dim=-1)  # [B, H'] indices into the pool
        if refine > 0:
            mc = min(moves, m)
            cost = selection_cost(d2.sqrt_(), radius, r) if r < 1.0 else 1.0 - near  # [B, M, M], symmetric
            # cost of goal c for an endpoint at m, weighted by the endpoint's probability: the
            # expected cost of a goal set is then sum_m min over its goals (p >= 0 commutes with min)
            weighted = cost.mul_(p.unsqueeze(1))  # [B, M (c), M (m)]
            for _ in range(refine):
                for k in range(J.shape[1]):
                    others = torch.cat([J[:, :k], J[:, k + 1:]], dim=1)  # [B, H' - 1]
                    cur_row = weighted.gather(1, J[:, k, None, None].expand(-1, 1, m))  # [B, 1, M]
                    if others.shape[1]:
                        o_rows = weighted.gather(1, others.unsqueeze(-1).expand(-1, -1, m))  # [B, H' - 1, M]
                        best_other = o_rows.amin(1, keepdim=True)  # [B, 1, M]
                        new = torch.minimum(weighted[:, :mc], best_other)  # [B, Mc, M]
                        cur_cost = torch.minimum(cur_row, best_other)
                    else:
                        new, cur_cost = weighted[:, :mc], cur_row
                    gain = -new.sum(-1)  # [B, Mc] minus the expected cost with candidate c instead
                    cur = -cur_cost.sum(-1)[:, 0]  # [B]
                    busy = torch.zeros_like(taken).scatter_(1, others, True)[:, :mc]
                    gain = (gain + tie[:, :mc]).masked_fill_(busy, -float("inf"))  # ties: the likelier proposal
                    best = gain.argmax(-1)  # [B]
                    # the current position stays unless a candidate is strictly better (never worse)
                    better = gain.gather(1, best.unsqueeze(1)).squeeze(1) > cur + tie.gather(1, J[:, k:k + 1]).squeeze(1) + 1e-9
                    J[:, k] = torch.where(better, best, J[:, k])
        # each proposal's mass goes to the first choice covering it; choices by mass, descending
        left = p.clone()
        masses = []
        for k in range(J.shape[1]):
            reach = near[rows, J[:, k]]  # [B, M]
            masses.append((left * reach).sum(-1))
            left = left * (1.0 - reach)
        mass = torch.stack(masses, dim=-1)
        order = stable_descending_order(mass)  # [B, H']
        mass = mass.gather(1, order)
        idx = top.gather(1, J.gather(1, order))
        if idx.shape[1] < num:  # fewer proposals than modes: repeat the last
            pad = num - idx.shape[1]
            idx = torch.cat([idx, idx[:, -1:].expand(B, pad)], dim=1)
            mass = torch.cat([mass, mass.new_zeros(B, pad)], dim=1)
        return idx, mass


# centroid_step: distances (squared) this close count as a tie, far above float32 rounding
TIE_RELATIVE = 1e-4
TIE_ABSOLUTE = 1e-12


def centroid_step(prob: Tensor, pos: Tensor, goals: Tensor, pool: int, radius: float | Tensor, share: float) -> Tensor:
    """Each goal moved ``share`` of the way to the centroid of the mass it covers: prob
    [B, N], pos [B, N, 2], goals [B, H, 2] -> [B, H, 2]. A goal covers the ``pool`` most
    likely proposals within ``radius`` of it that are nearer to it than to any other goal
    (one Lloyd step of the expected distance, kept inside the goal's disc, so the mass it
    answers for stays about the same); a goal covering nothing stays. A proposal as near
    to two goals (a lane midpoint between two chosen proposals is) counts half to each,
    whatever the rounding. Inference only."""
    with torch.no_grad():
        p, _, pts = likeliest(prob, pos, pool)  # [B, M], [B, M, 2]
        (px, py), (gx, gy) = pts.unbind(-1), goals.unbind(-1)  # [B, M], [B, H]
        d2 = (px.unsqueeze(1) - gx.unsqueeze(2)).square_().add_((py.unsqueeze(1) - gy.unsqueeze(2)).square_())  # [B, H, M]
        nearest = d2.amin(1, keepdim=True)  # [B, 1, M]
        own = (d2 <= nearest * (1.0 + TIE_RELATIVE) + TIE_ABSOLUTE).to(p.dtype)  # [B, H, M] 1 for the nearest goal(s)
        share_of = own / own.sum(1, keepdim=True)  # [B, H, M] a tie splits the proposal
        w = share_of * (d2 <= radius * radius).to(p.dtype) * p.unsqueeze(1)  # [B, H, M]
        total = w.sum(-1, keepdim=True)  # [B, H, 1]
        centroid = torch.matmul(w, pts) / total.clamp_min(1e-12)  # [B, H, 2]
        return torch.where(total > 0, goals + share * (centroid - goals), goals)


def cover_radius(cfg: EqDriveConfig, vel: Tensor | None, training: bool) -> float | Tensor:
    """The selection's disc radius in model units: ``goal_cover_m``, or per agent [B, 1, 1]
    with ``goal_fast_cover_m`` for the fast agents (:func:`fast_rows`; vel [B, 2])."""
    radius = cfg.goal_cover_m / cfg.scale
    fast = fast_rows(cfg, vel, training) if vel is not None else None
    if fast is None or cfg.goal_fast_cover_m <= 0:
        return radius
    return torch.where(fast, cfg.goal_fast_cover_m / cfg.scale, radius).to(vel.dtype).view(-1, 1, 1)


def choose_goals(prob: Tensor, pos: Tensor, cfg: EqDriveConfig, training: bool, members: int = 1,
                 vel: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`select_goals` with ``cfg``'s settings: plain greedy coverage in training (the
    winner-takes-all term trains the completion of what it picks), refined at inference;
    ``members`` models pooled into ``prob`` / ``pos`` (goal_ensemble.py) widen the pools;
    vel [B, 2] the focal constant velocity (the fast agents' settings)."""
    return select_goals(prob, pos, cfg.num_modes, cfg.goal_select_pool * members, cover_radius(cfg, vel, training),
                        0 if training else cfg.goal_select_refine, cfg.selection_r(), cfg.goal_select_moves * members,
                        0.0 if training else cfg.goal_select_blur_m / cfg.scale)


def place_goals(prob: Tensor, pos: Tensor, idx: Tensor, cfg: EqDriveConfig, training: bool,
                members: int = 1, vel: Tensor | None = None) -> Tensor:
    """The chosen proposals idx [B, H] of pos [B, N, 2] as goals [B, H, 2]; at inference
    with ``goal_select_centroid`` moved towards the mass each covers (:func:`centroid_step`,
    over the selection's pool, ``members`` times it for a pooled ensemble)."""
    goals = pos.gather(1, idx.unsqueeze(-1).expand(idx.shape + (2,)))  # [B, H, 2]
    if training or cfg.goal_select_centroid <= 0:
        return goals
    return centroid_step(prob, pos, goals, cfg.goal_select_pool * members, cover_radius(cfg, vel, training),
                         cfg.goal_select_centroid)


def _scatter_rows(values: Tensor, keep: Tensor, width: int) -> Tensor:
    """values [n, width] of the True entries of keep [R, P] (row-major) -> [R, P, width]:
    score -inf and offsets 0 where keep is False."""
    out = values.new_zeros(keep.shape + (width,))
    out[..., 0] = float("-inf")
    return out.index_put((keep,), values)


class GoalDecoder(nn.Module):
    def __init__(self, cfg: EqDriveConfig) -> None:
        super().__init__()
        H, D, C, T, E = cfg.num_modes, cfg.hidden, cfg.channels, cfg.t_out, cfg.goal_hidden
        self.H, self.T = H, T
        self.cfg = cfg
        index = torch.arange(cfg.lane_origin_index, cfg.lane_points, cfg.goal_lane_stride)  # [P]
        self.register_buffer("lane_index", index, persistent=False)
        self.register_buffer("lane_next", (index + 1).clamp(max=cfg.lane_points - 1), persistent=False)
        self.register_buffer("lane_prev", (index - 1).clamp(min=0), persistent=False)
        arc = (index - cfg.lane_origin_index).float() * (cfg.lane_spacing_m / cfg.scale)  # model units
        self.register_buffer("lane_arc", arc, persistent=False)  # [P]
        self.register_buffer("grid", grid_proposals(cfg), persistent=False)  # [G, 2]
        self.pairing = LanePairing(cfg)
        n_ctx = 2 * C + 3 * D  # G in F, h, m, pooled pairs
        self.context = nn.Sequential(nn.Linear(n_ctx, E), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(E, E))
        n_feat = GOAL_FEATURES + (NEIGHBOUR_FEATURES if cfg.goal_neighbour_features else 0)
        self.goal_in = nn.Linear(n_feat, E, bias=False)
        self.lane_in = nn.Linear(D, E, bias=False)
        # choice: also the candidate's lane token (map_encoder.py: it has seen the other candidates)
        self.token_in = nn.Linear(D, E, bias=False) if cfg.goal_lane_tokens else None
        self.grid_lane = nn.Parameter(torch.randn(D) * (D ** -0.5))  # "no candidate" for grid proposals
        self.score = nn.Sequential(nn.ReLU(), nn.Linear(E, E), nn.ReLU(), nn.Linear(E, 3))
        self.complete = nn.Sequential(nn.Linear(E + 4, E), nn.ReLU(), nn.Linear(E, E), nn.ReLU(), nn.Linear(E, 2 * T))
        with torch.no_grad():  # offsets (score rows 1:) and completion residuals start near zero
            self.score[-1].weight[1:].mul_(cfg.decoder_out_gain)
            self.complete[-1].weight.mul_(cfg.decoder_out_gain)
            self.score[-1].bias.zero_()
            self.complete[-1].bias.zero_()
        tau = torch.arange(1, T + 1, dtype=torch.float32) / T
        self.register_buffer("tau", tau, persistent=False)  # [T]

    def _score(self, hid: Tensor) -> Tensor:
        """``self.score`` (ReLU, Linear, ReLU, Linear) on [..., E] first-layer sums, the
        activations in place when no gradient is recorded (the node's large tensors)."""
        _, lin1, _, lin2 = self.score
        if torch.is_grad_enabled():
            return self.score(hid)
        return lin2(torch.relu_(lin1(torch.relu_(hid))))

    def _score_kept(self, feat: Tensor, row: Tensor, keep: Tensor) -> Tensor:
        """Scores of the kept proposals only: feat [R, P, F] features, row [R, E] the first
        layer's per-row sum, keep [R, P] bool -> [n_kept, 3] (row-major order of keep)."""
        flat = keep.reshape(-1).nonzero()[:, 0]  # [n]
        P = keep.shape[1]
        hid = self.goal_in(feat.reshape(-1, feat.shape[-1])[flat]).add_(row[flat // P])  # [n, E]
        return self._score(hid)

    def complete_to(self, ctx: Tensor, goal: Tensor, vel: Tensor) -> Tensor:
        """ctx [..., B, E], goal [..., B, 2], vel [B, 2] (F, per step) -> [..., B, T, 2]."""
        return self.complete_xy(ctx, goal, vel).transpose(-1, -2)

    def complete_xy(self, ctx: Tensor, goal: Tensor, vel: Tensor) -> Tensor:
        """:meth:`complete_to` coordinate-major: -> [..., B, 2, T] (x steps, then y steps;
        ONNX Runtime is slow on elementwise ops over a trailing axis of 2)."""
        T = self.T
        v = vel.expand(goal.shape)
        ctrl = v * (T / 2.0)  # Bezier control point: start tangent = velocity
        tau = self.tau.to(goal.dtype)  # [T]
        anchor = ctrl.unsqueeze(-1) * (2.0 * tau * (1.0 - tau)) + goal.unsqueeze(-1) * (tau * tau)  # [..., B, 2, T]
        res = self.complete(torch.cat([ctx.expand(goal.shape[:-1] + ctx.shape[-1:]), goal, v], dim=-1))
        return anchor + res.view(goal.shape[:-1] + (2, T))

    def forward(self, g_shared: Tensor, h_focal: Tensor, m_focal: Tensor, lanes_f: Tensor, lane_valid: Tensor,
                vel: Tensor, target: Tensor | None = None, tokens: Tensor | None = None,
                neighbours: Tensor | None = None, neighbour_valid: Tensor | None = None
                ) -> tuple[Tensor, Tensor, GoalOutput]:
        """:meth:`propose`, then :meth:`decode`; with ``target`` [B, T, 2] (the true future in
        F, training) its endpoint is completed too (teacher forcing).
        Returns trajectories [H, B, T, 2] in F, mode logits [B, H] and the GoalOutput."""
        goal = self.propose(g_shared, h_focal, m_focal, lanes_f, lane_valid, vel, tokens, neighbours, neighbour_valid)
        traj, mode_logits = self.decode(goal.logits, goal.pos, goal.ctx, vel)
        traj = traj.transpose(-1, -2)  # [H, B, T, 2]
        if target is not None:
            goal.teacher = self.complete_to(goal.ctx, target[:, -1], vel)
            goal.target = target
        return traj, mode_logits, goal

    def decode(self, logits: Tensor, pos: Tensor, ctx: Tensor, vel: Tensor) -> tuple[Tensor, Tensor]:
        """Steps 3-4: logits [B, N] and refined proposals pos [B, N, 2] (:meth:`propose`), ctx
        [B, E], vel [B, 2] -> trajectories [H, B, 2, T] in F (coordinate-major:
        :meth:`complete_xy`) and mode logits [B, H] (the log of the mass each choice covers)."""
        cfg = self.cfg
        prob = heatmap(logits, vel, cfg, self.training)  # [B, N]
        idx, mass = choose_goals(prob, pos, cfg, self.training, vel=vel)  # [B, H] each
        goals = place_goals(prob, pos, idx, cfg, self.training, vel=vel)  # [B, H, 2]
        traj = self.complete_xy(ctx, goals.transpose(0, 1), vel)  # [H, B, 2, T]
        return traj, torch.log(mass.clamp_min(cfg.goal_min_mass))

    def propose(self, g_shared: Tensor, h_focal: Tensor, m_focal: Tensor, lanes_f: Tensor, lane_valid: Tensor,
                vel: Tensor, tokens: Tensor | None = None, neighbours: Tensor | None = None,
                neighbour_valid: Tensor | None = None) -> GoalOutput:
        """Steps 1-2: g_shared [B, 2C] focal G in F; h_focal, m_focal [B, D]; lanes_f
        [B, L, K, 2] in F (invalid ones zeroed); lane_valid [B, L]; vel [B, 2] focal
        constant velocity in F (model units per step); tokens [B, 1 + L, D] the lane tokens
        (read with ``goal_lane_tokens``); neighbours [B, S, 2, 2] the other agents' (position
        now, constant-velocity endpoint) in F and neighbour_valid [B, S] (read with
        ``goal_neighbour_features``) -> the scored proposals (GoalOutput without teacher)."""
        cfg, T = self.cfg, self.T
        B = lanes_f.shape[0]
        cand, pooled = self.pairing(g_shared, h_focal, lanes_f, lane_valid)  # [B, L, D], [B, D]
        ctx = self.context(torch.cat([g_shared, h_focal, m_focal, pooled], dim=-1))  # [B, E]
        L, K = lanes_f.shape[1:3]
        P, G, E = self.lane_index.numel(), self.grid.shape[0], ctx.shape[-1]
        cv_end = vel * T  # [B, 2]
        # lane proposals: every goal_lane_stride-th point of each candidate from the projection on
        pts = lanes_f[:, :, self.lane_index]  # [B, L, P, 2]
        # only valid candidates are scored (3.3 of L = 10 on average): flat rows r of B * L;
        # at inference with goal_max_candidates only the first (best) ones propose goals
        propose = lane_valid
        if not self.training and cfg.goal_max_candidates and L > cfg.goal_max_candidates:
            propose = lane_valid & (torch.arange(L, device=lane_valid.device) < cfg.goal_max_candidates)
        r = propose.reshape(-1).nonzero()[:, 0]  # [V]
        b = r // L
        lanes_v = lanes_f.reshape(B * L, K, 2)[r]  # [V, K, 2]
        pts_v = lanes_v[:, self.lane_index]  # [V, P, 2]
        tan = lanes_v[:, self.lane_next] - lanes_v[:, self.lane_prev]
        tan = tan / tan.norm(dim=-1, keepdim=True).clamp_min(cfg.eps_direction)  # [V, P, 2] unit
        V = r.shape[0]
        feat_l = torch.cat([pts_v, tan, self.lane_arc.to(pts.dtype).view(1, P, 1).expand(V, P, 1),
                            pts_v - cv_end[b].unsqueeze(1), pts.new_ones(V, P, 1)], dim=-1)  # [V, P, 8]
        grid = self.grid.to(pts.dtype)  # [G, 2]
        feat_g = torch.cat([grid.expand(B, G, 2), pts.new_zeros(B, G, 3), grid - cv_end.unsqueeze(1),
                            pts.new_zeros(B, G, 1)], dim=-1)  # [B, G, 8]
        if cfg.goal_neighbour_features:
            if neighbours is None or neighbour_valid is None:
                raise ValueError("goal_neighbour_features needs the neighbours")
            rng = cfg.goal_neighbour_range_m / cfg.scale
            feat_l = torch.cat([feat_l, neighbour_features(pts_v, neighbours[b], neighbour_valid[b], rng)], dim=-1)
            feat_g = torch.cat([feat_g, neighbour_features(grid.expand(B, G, 2), neighbours, neighbour_valid, rng)],
                               dim=-1)  # [V, P, 10], [B, G, 10]
        lane_e = self.lane_in(cand)  # [B, L, E]
        if self.token_in is not None:
            if tokens is None:
                raise ValueError("goal_lane_tokens needs the lane tokens")
            lane_e = lane_e + self.token_in(tokens[:, 1:])
        row_l = lane_e.reshape(B * L, E)[r] + ctx[b]  # [V, E] per candidate
        row_g = self.lane_in(self.grid_lane) + ctx  # [B, E] per scene
        pos = torch.cat([pts.reshape(B, L * P, 2), grid.expand(B, G, 2)], dim=1)  # [B, N, 2]
        if not self.training and cfg.goal_reach_m > 0:
            # beyond reach in 3 s: not scored (-inf, no offset); the grid point at the agent always stays
            reach = (cfg.goal_reach_m / cfg.scale + cfg.goal_reach_speed_factor * cv_end.norm(dim=-1))  # [B]
            keep_l = pts_v.square().sum(-1) <= reach[b, None].square()  # [V, P]
            keep_g = grid.square().sum(-1) <= reach[:, None].square()  # [B, G]
            out_l = _scatter_rows(self._score_kept(feat_l, row_l, keep_l), keep_l, 3)  # [V, P, 3]
            out_g = _scatter_rows(self._score_kept(feat_g, row_g, keep_g), keep_g, 3)  # [B, G, 3]
            reached = torch.cat([pts.new_zeros(B * L, P, dtype=torch.bool).index_put((r,), keep_l).view(B, L * P),
                                 keep_g], dim=1)  # [B, N]
        else:
            hid_l = self.goal_in(feat_l).add_(row_l.unsqueeze(1))  # [V, P, E]
            hid_g = self.goal_in(feat_g).add_(row_g.unsqueeze(1))  # [B, G, E]
            out_l, out_g = self._score(hid_l), self._score(hid_g)  # [V, P, 3], [B, G, 3]
            reached = None
        # back to [B, N] (N = L P + G; invalid candidates: -inf scores, no offset)
        logit_l = pts.new_full((B * L, P), float("-inf")).index_put((r,), out_l[..., 0]).view(B, L * P)
        off_l = pts.new_zeros(B * L, P, 2).index_put((r,), out_l[..., 1:]).view(B, L * P, 2)
        logits = torch.cat([logit_l, out_g[..., 0]], dim=1)  # [B, N]
        refined = pos + torch.cat([off_l, out_g[..., 1:]], dim=1)
        valid = torch.cat([propose.unsqueeze(-1).expand(B, L, P).reshape(B, L * P),
                           lane_valid.new_ones(B, G)], dim=1)  # [B, N]
        if reached is not None:
            valid = valid & reached
        fast = fast_rows(cfg, vel, self.training)  # [B] bool or None
        mid_fast = cfg.goal_fast_midpoints if fast is not None else cfg.goal_select_midpoints
        if not self.training and (cfg.goal_select_midpoints or mid_fast) and P > 1:
            n = L * P
            lane = lane_midpoints(logits[:, :n].view(B, L, P), refined[:, :n].view(B, L, P, 2),
                                  pos[:, :n].view(B, L, P, 2), valid[:, :n].view(B, L, P))
            if fast is not None and mid_fast != cfg.goal_select_midpoints:  # midpoints for some rows only
                l_logits, l_valid = midpoints_only_in(fast if mid_fast else ~fast, lane[0], lane[3], n)
                lane = (l_logits, lane[1], lane[2], l_valid)
            logits, refined, pos, valid = (torch.cat([x, t[:, n:]], dim=1)
                                           for x, t in zip(lane, (logits, refined, pos, valid)))
        return GoalOutput(logits=logits, anchor=pos, pos=refined, valid=valid, ctx=ctx, vel=vel)
