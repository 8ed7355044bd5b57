"""The goal decoder (model/goal_decoder.py): greedy coverage selection, its loss terms,
completion to the chosen goals, and learning on a small batch (real forward passes).
Symmetry and mask tests run for both focal decoders in test_model_symmetry.py and
test_model_behaviour.py."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from eqdrive_ros.model import EqDrive, EqDriveConfig, eqdrive_loss
from eqdrive_ros.model.goal_decoder import GoalOutput, grid_proposals, neighbour_features, select_goals
from eqdrive_ros.model.loss import goal_terms

from test_model_behaviour import synthetic_batch
from test_model_symmetry import make_model, random_scene


def test_select_goals_greedy_coverage() -> None:
    prob = torch.tensor([[0.30, 0.25, 0.20, 0.15, 0.10]])
    pos = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [20.0, 0.0], [10.5, 0.0]]])
    idx, mass = select_goals(prob, pos, num=6, pool=64, radius=2.0)
    # (0, 0) and (1, 0) both cover 0.55: the likelier wins; then the pair at 10 m (0.30),
    # then 20 m (0.15); nothing is left: the likeliest remaining, then padding
    assert idx[0].tolist() == [0, 2, 3, 1, 4, 4]
    assert mass[0].tolist() == pytest.approx([0.55, 0.30, 0.15, 0.0, 0.0, 0.0])
    # the pool limits what can be chosen (and covered)
    idx, mass = select_goals(prob, pos, num=2, pool=2, radius=2.0)
    assert idx[0].tolist() == [0, 1] and mass[0].tolist() == pytest.approx([0.55, 0.0])


def test_refinement_fixes_a_greedy_choice() -> None:
    # on a line, radius 1: greedy takes x = 3 first (0.60) and then covers only 0.24 more;
    # moving the first choice to x = 2 covers everything
    x = torch.tensor([3.0, 5.0, 4.0, 1.0, 2.0, 6.0])
    prob = torch.tensor([[5.0, 4.0, 5.0, 4.0, 5.0, 2.0]]) / 25.0
    pos = torch.stack([x, torch.zeros(6)], dim=-1).unsqueeze(0)
    idx, mass = select_goals(prob, pos, num=2, pool=64, radius=1.0)
    assert idx[0].tolist() == [0, 1] and mass[0].tolist() == pytest.approx([0.60, 0.24])
    idx, mass = select_goals(prob, pos, num=2, pool=64, radius=1.0, refine=1)
    assert idx[0].tolist() == [4, 1] and mass[0].tolist() == pytest.approx([0.56, 0.44])


def _expected_cost(prob: torch.Tensor, pos: torch.Tensor, idx: torch.Tensor, r: float, radius: float) -> torch.Tensor:
    """E over the proposals of the stated cost (1 - r) d / radius + r [d > radius] of the
    nearest choice, written out independently of the decoder: [B]."""
    d = (pos.unsqueeze(2) - pos.gather(1, idx.unsqueeze(-1).expand(-1, -1, 2)).unsqueeze(1)).norm(dim=-1)
    return (prob * ((1 - r) * d / radius + r * (d > radius).double()).amin(-1)).sum(-1)


@pytest.mark.parametrize("r", [0.0, 0.5, 0.667, 1.0])
def test_refinement_lowers_the_stated_expected_cost(r: float) -> None:
    g = torch.Generator().manual_seed(3)
    prob = (torch.rand(64, 40, generator=g, dtype=torch.float64) ** 4)
    prob = prob / prob.sum(-1, keepdim=True)
    pos = torch.randn(64, 40, 2, generator=g, dtype=torch.float64) * 3.0
    greedy, _ = select_goals(prob, pos, num=6, pool=40, radius=2.0)
    refined, mass = select_goals(prob, pos, num=6, pool=40, radius=2.0, refine=2, r=r, moves=40)
    before, after = _expected_cost(prob, pos, greedy, r, 2.0), _expected_cost(prob, pos, refined, r, 2.0)
    assert (after <= before + 1e-9).all() and (after < before - 1e-3).any()
    assert (mass[:, :-1] >= mass[:, 1:]).all() and (mass.sum(-1) <= 1.0 + 1e-9).all()
    assert all(len(set(row.tolist())) == 6 for row in refined)


@pytest.mark.parametrize("r", [0.0, 0.25, 1.0])
def test_refinement_converges_to_a_point_no_single_move_improves(r: float) -> None:
    """Run to convergence, the coordinate descent leaves no goal that one move to another of
    the ``moves`` likeliest proposals would improve: checks the vectorised gains against the
    expected cost written out for every single move."""
    g = torch.Generator().manual_seed(5)
    prob = torch.rand(16, 30, generator=g, dtype=torch.float64) ** 3
    prob = prob / prob.sum(-1, keepdim=True)
    pos = torch.randn(16, 30, 2, generator=g, dtype=torch.float64) * 3.0
    moves = 20
    idx, _ = select_goals(prob, pos, num=4, pool=30, radius=2.0, refine=20, r=r, moves=moves)
    base = _expected_cost(prob, pos, idx, r, 2.0)  # [B]
    likeliest = prob.topk(moves, dim=-1).indices  # [B, moves] the moves the refinement considers
    for b in range(prob.shape[0]):
        for k in range(idx.shape[1]):
            for cand in likeliest[b].tolist():
                if cand in idx[b].tolist():
                    continue
                moved = idx[b:b + 1].clone()
                moved[0, k] = cand
                assert _expected_cost(prob[b:b + 1], pos[b:b + 1], moved, r, 2.0)[0] >= base[b] - 1e-6


def test_r_trades_expected_distance_for_coverage() -> None:
    """The two ends of the objective do what they say on the heatmap itself: r = 0 gives the
    lower expected distance, r = 1 the lower expected miss (averaged over many scenes)."""
    g = torch.Generator().manual_seed(7)
    prob = (torch.rand(256, 48, generator=g, dtype=torch.float64) ** 6)
    prob = prob / prob.sum(-1, keepdim=True)
    pos = torch.randn(256, 48, 2, generator=g, dtype=torch.float64) * 4.0
    pick = {r: select_goals(prob, pos, num=6, pool=48, radius=2.0, refine=3, r=r, moves=48)[0] for r in (0.0, 1.0)}
    dist = {r: _expected_cost(prob, pos, pick[r], 0.0, 2.0).mean() for r in pick}
    miss = {r: _expected_cost(prob, pos, pick[r], 1.0, 2.0).mean() for r in pick}
    assert dist[0.0] < dist[1.0] and miss[1.0] < miss[0.0]


def test_blur_spreads_mass_to_pool_neighbours() -> None:
    """goal_select_blur_m: a lone spike loses to a spread-out cluster whose every member is
    less likely. Without blur greedy coverage (radius 0.1: one proposal per disc) takes the
    spike; with a 1 m blur the cluster's centre holds more smoothed mass. Blur 0 is exact."""
    x = torch.tensor([0.0, 10.0, 10.8, 11.6, 9.2, 8.4], dtype=torch.float64)
    prob = torch.tensor([[0.30, 0.18, 0.14, 0.10, 0.14, 0.14]], dtype=torch.float64)
    pos = torch.stack([x, torch.zeros(6, dtype=torch.float64)], dim=-1).unsqueeze(0)
    sharp, _ = select_goals(prob, pos, num=1, pool=64, radius=0.1)
    assert sharp[0].tolist() == [0]
    assert torch.equal(select_goals(prob, pos, num=3, pool=64, radius=0.1, blur=0.0)[0],
                       select_goals(prob, pos, num=3, pool=64, radius=0.1)[0])
    smooth, mass = select_goals(prob, pos, num=1, pool=64, radius=0.1, blur=1.0)
    assert smooth[0].tolist() == [1]
    # the pool's total mass is kept; what a choice covers is smoothed mass
    _, mass6 = select_goals(prob, pos, num=6, pool=64, radius=0.1, blur=1.0)
    assert float(mass6.sum()) == pytest.approx(1.0)
    assert float(mass[0, 0]) > 0.18
    with pytest.raises(ValueError, match="goal_select_blur_m"):
        EqDriveConfig(goal_select_blur_m=-1.0)


def test_legacy_miss_cost_is_an_r() -> None:
    """Checkpoints that set goal_select_miss_cost_m M keep their objective: d + M [miss] is
    (M + R) times the r = M / (M + R) cost."""
    cfg = EqDriveConfig(goal_decoder=True, goal_cover_m=2.5, goal_select_miss_cost_m=4.0)
    assert cfg.selection_r() == pytest.approx(4.0 / 6.5)
    assert EqDriveConfig(goal_decoder=True).selection_r() == 1.0  # no miss cost: coverage
    assert cfg.replace(goal_select_r=0.2).selection_r() == 0.2
    with pytest.raises(ValueError, match="goal_select_r"):
        EqDriveConfig(goal_select_r=1.5)


def test_grid_proposals_cover_the_configured_area() -> None:
    cfg = EqDriveConfig(goal_decoder=True)
    g = grid_proposals(cfg) * cfg.scale
    assert g[:, 0].min().item() == pytest.approx(cfg.goal_grid_x_min_m)
    assert g[:, 0].max().item() == pytest.approx(cfg.goal_grid_x_max_m)
    assert g[:, 1].abs().max().item() == pytest.approx(cfg.goal_grid_half_width_m)
    assert len(g) == len(torch.unique(g, dim=0))


def test_goal_loss_terms() -> None:
    cfg = EqDriveConfig(goal_decoder=True, goal_target_sigma_m=0.01)
    s = cfg.scale
    anchor = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]]) / s  # [1, 3, 2]
    logits = torch.tensor([[0.0, 1.0, float("-inf")]])
    valid = torch.tensor([[True, True, False]])
    target = torch.zeros(1, 30, 2)
    target[0, -1] = torch.tensor([1.0, 0.0]) / s  # the endpoint is proposal 1
    pos = anchor.clone()
    pos[0, 1] += torch.tensor([0.0, 0.5]) / s  # refined 0.5 m off the endpoint
    teacher = target + torch.tensor([0.0, 0.3]) / s  # 0.3 m off at every step
    terms = goal_terms(GoalOutput(logits, anchor, pos, valid, teacher, target), torch.ones(1), cfg)
    assert terms.ce.item() == pytest.approx(-math.log(math.e / (1 + math.e)), rel=1e-5)
    assert terms.offset.item() == pytest.approx(0.5, rel=1e-4)
    assert terms.teacher.item() == pytest.approx(0.3, rel=1e-4)
    # both valid refined proposals lie within 2 m of the endpoint (1.0 and 0.5 m): all the mass hits
    assert terms.hit.item() == pytest.approx(0.0, abs=1e-6)
    # only proposal 0 hits within 1.1 m: -log p_0
    far = pos.clone()
    far[0, 1] += torch.tensor([0.0, 2.0]) / s  # proposal 1 refined 2.5 m off
    hit1 = goal_terms(GoalOutput(logits, anchor, far, valid, teacher, target), torch.ones(1),
                      EqDriveConfig(goal_decoder=True, goal_hit_radius_m=1.1)).hit
    assert hit1.item() == pytest.approx(-math.log(1 / (1 + math.e)), rel=1e-5)
    # no refined proposal hits: the scene adds nothing (no log of zero)
    scores = logits.clone().requires_grad_(True)
    none = goal_terms(GoalOutput(scores, anchor, far, valid, teacher, target), torch.ones(1),
                      EqDriveConfig(goal_decoder=True, goal_hit_radius_m=0.5)).hit
    assert none.item() == 0.0
    none.backward()  # and no NaN gradient from the empty hit set
    assert torch.isfinite(scores.grad).all() and (scores.grad == 0).all()
    # an unsupervised scene contributes nothing
    zero = goal_terms(GoalOutput(logits, anchor, pos, valid, teacher, target), torch.zeros(1), cfg)
    assert zero.ce.item() == zero.offset.item() == zero.teacher.item() == zero.hit.item() == 0.0
    with pytest.raises(ValueError, match="true future"):
        goal_terms(GoalOutput(logits, anchor, pos, valid), torch.ones(1), cfg)
    # distillation: a teacher heatmap joins the Gaussian target (renormalised over the valid
    # proposals; the offsets keep the Gaussian weights)
    out = GoalOutput(logits, anchor, pos, valid, teacher, target)
    soft = torch.tensor([[0.6, 0.2, 0.2]])  # mass on the invalid proposal is dropped: 0.75 / 0.25
    half = goal_terms(out, torch.ones(1), cfg, soft_target=soft, soft_weight=0.5)
    logp = torch.log_softmax(logits[0, :2], -1)
    mixed = torch.tensor([0.5 * 0.75, 0.5 + 0.5 * 0.25])
    assert half.ce.item() == pytest.approx(float(-(mixed * logp).sum()), rel=1e-5)
    assert half.offset.item() == pytest.approx(terms.offset.item(), rel=1e-6)
    assert goal_terms(out, torch.ones(1), cfg, soft_target=soft, soft_weight=0.0).ce.item() == pytest.approx(terms.ce.item())
    # a row without teacher mass on valid proposals falls back to the Gaussian target
    empty = goal_terms(out, torch.ones(1), cfg, soft_target=torch.tensor([[0.0, 0.0, 1.0]]), soft_weight=1.0)
    assert empty.ce.item() == pytest.approx(terms.ce.item(), rel=1e-5)


def _model_ending_at_its_goals() -> EqDrive:
    """A float64 goal-decoder model without completion residual: each mode's Bezier ends
    exactly at its refined goal."""
    model = make_model(torch.float64, goal_decoder=True)
    with torch.no_grad():
        model.goal_decoder.complete[-1].weight.zero_()
        model.goal_decoder.complete[-1].bias.zero_()
    return model


def test_modes_end_at_the_selected_goals() -> None:
    model = _model_ending_at_its_goals()
    agents, mask, lanes, lane_mask = random_scene(seed=21)
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
    goal = out.goal
    assert goal is not None and goal.teacher is None
    ends = out.traj[:, 0, :, -1] - agents[:, :1, -1]  # [B, H, 2] metres from the focal agent
    # frame F is centred on the focal agent: every mode ends at the distance of one of the
    # refined proposals, and (rotation aside) the modes are these proposals
    radius = goal.pos.norm(dim=-1) * model.cfg.scale  # [B, N]
    gap = (ends.norm(dim=-1)[..., None] - radius[:, None]).abs().amin(-1)  # [B, H]
    assert gap.max().item() < 1e-9
    B = ends.shape[0]
    probs = out.probs
    assert torch.allclose(probs.sum(-1), torch.ones(B, dtype=probs.dtype))
    assert (probs[:, :-1] >= probs[:, 1:] - 1e-12).all(), "modes come in the order of covered mass"
    # the chosen proposals' spread: distinct modes end at least a little apart
    d = (ends[:, :, None] - ends[:, None]).norm(dim=-1) + torch.eye(ends.shape[1], dtype=ends.dtype) * 1e9
    assert (d.amin((-1, -2)) > 1e-6).all()


def test_goal_decoder_needs_the_map_and_the_future_in_training() -> None:
    with pytest.raises(ValueError, match="use_map"):
        EqDriveConfig(goal_decoder=True, use_map=False)
    model = make_model(torch.float32, goal_decoder=True)
    agents, mask, lanes, lane_mask, future, fmask = synthetic_batch(n=2)
    out = model(agents, mask, lanes, lane_mask)
    with pytest.raises(ValueError, match="cfg="):
        eqdrive_loss(out, future, fmask, 0.5)
    with pytest.raises(ValueError, match="true future"):
        eqdrive_loss(out, future, fmask, 0.5, cfg=model.cfg)
    # garbage in an unsupervised focal future does not reach the loss
    bad = future.clone()
    bad[0, 0, 5] = float("nan")
    fm = fmask.clone()
    fm[0, 0, 5] = False
    model.train()
    parts = eqdrive_loss(model(agents, mask, lanes, lane_mask, focal_future=bad[:, 0]), bad, fm, 0.5, cfg=model.cfg)
    parts.total.backward()
    assert torch.isfinite(parts.total)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_the_hit_term_joins_the_loss_with_finite_gradients() -> None:
    torch.manual_seed(3)
    model = make_model(torch.float32, goal_decoder=True)
    agents, mask, lanes, lane_mask, future, fmask = synthetic_batch(n=4)
    model.train()
    out = model(agents, mask, lanes, lane_mask, focal_future=future[:, 0])
    base = eqdrive_loss(out, future, fmask, 0.5, cfg=model.cfg)
    cfg = dataclasses.replace(model.cfg, goal_hit_weight=2.0)
    with_hit = eqdrive_loss(out, future, fmask, 0.5, cfg=cfg)
    hit = goal_terms(out.goal, fmask[:, 0].all(-1).float(), cfg).hit
    assert hit.item() > 0.0  # random scores put much of their mass off the truth
    assert with_hit.cls.item() == pytest.approx(base.cls.item() + 0.5 * 2.0 * hit.item(), rel=1e-5)
    with_hit.total.backward()
    grads = [p.grad for p in model.goal_decoder.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_goal_decoder_overfits_a_small_batch() -> None:
    torch.manual_seed(0)
    cfg = EqDriveConfig(dropout=0.0, goal_decoder=True)
    model = EqDrive(cfg)
    agents, mask, lanes, lane_mask, future, fmask = synthetic_batch()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)

    def min_fde() -> float:
        model.eval()
        with torch.no_grad():
            ends = model(agents, mask, lanes, lane_mask).traj[:, 0, :, -1]
        model.train()
        return (ends - future[:, 0, None, -1]).norm(dim=-1).amin(-1).mean().item()

    before = min_fde()
    losses = []
    for _ in range(150):
        opt.zero_grad()
        out = model(agents, mask, lanes, lane_mask, focal_future=future[:, 0])
        parts = eqdrive_loss(out, future, fmask, cfg.beta, cfg=cfg)
        parts.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(parts.total.item())
    assert min(losses[-10:]) < 0.5 * losses[0], (losses[0], losses[-10:])
    after = min_fde()
    assert after < 0.5 * before, (before, after)


def test_neighbour_features_are_clamped_nearest_distances() -> None:
    props = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [30.0, 0.0]]])  # [1, 3, 2]
    # two neighbours: (now, CV endpoint); the second is not seen now
    nb = torch.tensor([[[[9.0, 0.0], [12.0, 0.0]], [[0.0, 1.0], [0.0, 1.0]]]])  # [1, 2, 2, 2]
    valid = torch.tensor([[True, False]])
    f = neighbour_features(props, nb, valid, range_units=5.0)  # [1, 3, 2]
    expected = torch.tensor([[[1.0, 1.0], [1.0 / 5.0, 2.0 / 5.0], [1.0, 1.0]]])
    assert torch.allclose(f, expected)
    none = neighbour_features(props, nb[:, :0], valid[:, :0], range_units=5.0)
    assert torch.equal(none, torch.ones(1, 3, 2))


def test_the_scorer_reads_the_neighbour_features() -> None:
    """With goal_neighbour_features the scores depend on the two extra inputs (zeroing their
    weights changes them), and in random scenes some proposals have a neighbour in range."""
    agents, mask, lanes, lane_mask = random_scene(seed=5)
    model = make_model(torch.float64, goal_decoder=True, goal_neighbour_features=True)
    seen = []
    hook = model.goal_decoder.goal_in.register_forward_hook(lambda m, inp, out: seen.append(inp[0][..., 8:]))
    with torch.no_grad():
        a = model(agents, mask, lanes, lane_mask).goal.logits
        hook.remove()
        model.goal_decoder.goal_in.weight[:, 8:] = 0.0
        b = model(agents, mask, lanes, lane_mask).goal.logits
    assert any((f < 1.0).any().item() for f in seen), "no proposal had a neighbour within range"
    fin = torch.isfinite(a)
    assert (a[fin] - b[fin]).abs().max().item() > 1e-6


def test_reach_pruning_scores_only_reachable_proposals() -> None:
    """goal_reach_m (inference): an unbounded reach gives the unpruned answer through the
    pruned code path; a short one leaves -inf exactly beyond reach, keeps the proposal at
    the agent, and training ignores it."""
    from eqdrive_ros.inference import apply_inference_settings

    model = make_model(torch.float64, goal_decoder=True)
    scene = random_scene(seed=8)
    with torch.no_grad():
        ref_t, ref_p = model.forward_focal(*scene)
        ref_logits = model.focal_proposals(*scene).logits
        apply_inference_settings(model, {"goal_reach_m": 1e6})
        t, p = model.forward_focal(*scene)
        assert torch.allclose(t, ref_t, atol=1e-9) and torch.allclose(p, ref_p, atol=1e-12)
        apply_inference_settings(model, {"goal_reach_m": 10.0, "goal_reach_speed_factor": 1.0})
        props = model.focal_proposals(*scene)
        goal = model(*scene).goal
        reach_m = 10.0 + goal.vel.norm(dim=-1) * model.cfg.t_out * model.cfg.scale  # [B]
        dist_m = goal.anchor.norm(dim=-1) * model.cfg.scale  # [B, N]
        beyond = dist_m > reach_m[:, None] + 1e-9
        assert beyond.any() and (dist_m <= reach_m[:, None] - 1e-9).any()
        assert torch.isneginf(props.logits[beyond]).all()
        inside = (dist_m <= reach_m[:, None] - 1e-9) & torch.isfinite(ref_logits)
        assert torch.allclose(props.logits[inside], ref_logits[inside], atol=1e-9)
        at_agent = (dist_m < 1e-9) & torch.isfinite(ref_logits)  # the grid point at the agent
        assert torch.isfinite(props.logits[at_agent]).all() and at_agent.any(-1).all()
        assert (model.forward_focal(*scene)[1].sum(-1) - 1).abs().max() < 1e-9
    model.train()
    out = model(*scene, focal_future=scene[0][:, 0, -30:])  # training: no pruning
    assert torch.isfinite(out.goal.logits).sum() == torch.isfinite(ref_logits).sum()


def test_lane_midpoints_halve_the_spacing_and_keep_the_mass() -> None:
    """lane_midpoints: one point halfway between each pair of neighbouring lane proposals
    (refined positions and anchors averaged, the mean probability), valid only where both
    are, and the lanes' total probability as before up to the ends of each candidate."""
    from eqdrive_ros.model.goal_decoder import lane_midpoints

    g = torch.Generator().manual_seed(4)
    B, L, P = 3, 2, 5
    logits = torch.randn(B, L, P, generator=g, dtype=torch.float64)
    valid = torch.ones(B, L, P, dtype=torch.bool)
    valid[0, 1] = False  # an invalid candidate
    valid[1, 0, 3:] = False  # beyond reach
    logits = logits.masked_fill(~valid, float("-inf"))
    pos = torch.randn(B, L, P, 2, generator=g, dtype=torch.float64)
    anchor = torch.randn(B, L, P, 2, generator=g, dtype=torch.float64)
    lg, ps, an, va = lane_midpoints(logits, pos, anchor, valid)
    n = L * P
    assert lg.shape == (B, L * (2 * P - 1)) and ps.shape == an.shape == (B, L * (2 * P - 1), 2)
    # the original proposals first, in order, each at half its probability
    assert torch.allclose(lg[:, :n].exp(), logits.reshape(B, n).exp() / 2)
    assert torch.equal(ps[:, :n], pos.reshape(B, n, 2)) and torch.equal(va[:, :n], valid.reshape(B, n))
    mid_p, mid_v = lg[:, n:].view(B, L, P - 1).exp(), va[:, n:].view(B, L, P - 1)
    expect = (logits[..., 1:].exp() + logits[..., :-1].exp()) / 4  # the mean, halved
    both = valid[..., 1:] & valid[..., :-1]
    assert torch.equal(mid_v, both) and torch.isneginf(lg[:, n:].view(B, L, P - 1)[~both]).all()
    assert torch.allclose(mid_p[both], expect[both])
    assert torch.allclose(ps[:, n:].view(B, L, P - 1, 2), (pos[..., 1:, :] + pos[..., :-1, :]) / 2)
    assert torch.allclose(an[:, n:].view(B, L, P - 1, 2), (anchor[..., 1:, :] + anchor[..., :-1, :]) / 2)
    # total lane mass: the interior points' mass is kept exactly, each end keeps half of its own
    p = logits.exp() * valid
    total = lg.exp().nan_to_num(0.0).sum(-1)
    assert torch.allclose(total[2], p[2].sum() - (p[2, :, 0] + p[2, :, -1]).sum() / 4)


def test_midpoints_are_inference_only_and_reach_the_modes() -> None:
    """goal_select_midpoints: the selection sees 2P - 1 points per candidate at inference
    (the grid untouched), training keeps the trained proposals; the modes end at points the
    selection saw, and their probabilities still sum to 1."""
    from eqdrive_ros.inference import apply_inference_settings

    model = _model_ending_at_its_goals()
    agents, mask, lanes, lane_mask = random_scene(seed=21)
    with torch.no_grad():
        before = model(agents, mask, lanes, lane_mask).goal
        apply_inference_settings(model, {"goal_select_midpoints": True})
        out = model(agents, mask, lanes, lane_mask)
    G = model.goal_decoder.grid.shape[0]
    P = model.goal_decoder.lane_index.numel()
    L = (before.logits.shape[1] - G) // P
    goal = out.goal
    assert goal.logits.shape[1] == L * (2 * P - 1) + G
    assert torch.allclose(goal.logits[:, -G:], before.logits[:, -G:], rtol=0.0, atol=1e-12)  # the grid untouched
    ends = (out.traj[:, 0, :, -1] - agents[:, :1, -1]).norm(dim=-1)  # [B, H] metres from the agent
    radius = goal.pos.norm(dim=-1) * model.cfg.scale  # [B, N']
    gap = (ends[..., None] - radius[:, None]).abs()  # [B, H, N']
    assert gap.amin(-1).max().item() < 1e-9, "every mode ends at a point the selection saw"
    assert torch.allclose(out.probs.sum(-1), torch.ones(out.probs.shape[0], dtype=out.probs.dtype))
    model.train()
    trained = model(agents, mask, lanes, lane_mask, focal_future=agents[:, 0, -30:])
    assert trained.goal.logits.shape == before.logits.shape


def test_a_midpoint_can_cover_two_proposals_neither_covers() -> None:
    """Two equally likely proposals 2 m apart and a 1 m disc: each covers only itself (and
    the midpoint), the midpoint covers all three, so the selection takes it."""
    from eqdrive_ros.model.goal_decoder import lane_midpoints

    logits = torch.log(torch.tensor([[[0.5, 0.5]]], dtype=torch.float64))  # [1, 1, 2]
    pos = torch.tensor([[[[0.0, 0.0], [2.0, 0.0]]]], dtype=torch.float64)
    lg, ps, _, va = lane_midpoints(logits, pos, pos, torch.ones(1, 1, 2, dtype=torch.bool))
    prob = torch.softmax(lg.masked_fill(~va, float("-inf")), dim=-1)
    idx, mass = select_goals(prob, ps, num=1, pool=8, radius=1.0)
    assert ps[0, idx[0, 0]].tolist() == pytest.approx([1.0, 0.0]) and mass[0, 0].item() == pytest.approx(1.0)
    idx, mass = select_goals(torch.softmax(logits.view(1, 2), -1), pos.view(1, 2, 2), num=1, pool=8, radius=1.0)
    assert mass[0, 0].item() == pytest.approx(0.5)


def test_centroid_step_moves_each_goal_to_the_mass_it_covers() -> None:
    """Written out by hand: goal 0 covers the two points of mass 0.3 and 0.1 within its
    1 m disc (the point 0.8 m from goal 1 is goal 1's, the far one nobody's); goal 1 covers
    one point; goal 2 covers nothing and stays; share 0.5 goes half the way."""
    from eqdrive_ros.model.goal_decoder import centroid_step

    prob = torch.tensor([[0.3, 0.1, 0.2, 0.25, 0.15]], dtype=torch.float64)
    pos = torch.tensor([[[0.5, 0.0], [-0.5, 0.0], [2.2, 0.0], [9.0, 0.0], [3.0, 0.0]]], dtype=torch.float64)
    goals = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [-20.0, 0.0]]], dtype=torch.float64)
    moved = centroid_step(prob, pos, goals, pool=5, radius=1.0, share=1.0)
    c0 = (0.3 * 0.5 + 0.1 * -0.5) / 0.4
    c1 = (0.2 * 2.2 + 0.15 * 3.0) / 0.35
    assert moved[0].tolist() == [pytest.approx([c0, 0.0]), pytest.approx([c1, 0.0]), [-20.0, 0.0]]
    half = centroid_step(prob, pos, goals, pool=5, radius=1.0, share=0.5)
    assert half[0, 0].tolist() == pytest.approx([c0 / 2, 0.0]) and half[0, 1].tolist() == pytest.approx([3.0 + (c1 - 3.0) / 2, 0.0])
    # only the pool's most likely proposals count: with a pool of 3, the 0.1 and 0.15 points drop out
    pooled = centroid_step(prob, pos, goals, pool=3, radius=1.0, share=1.0)
    assert pooled[0, :2].tolist() == [pytest.approx([0.5, 0.0]), pytest.approx([2.2, 0.0])]
    # a proposal halfway between two goals (a lane midpoint) counts half to each
    tie = centroid_step(torch.tensor([[0.5, 0.25, 0.25]], dtype=torch.float64),
                        torch.tensor([[[1.0, 0.0], [0.0, 0.0], [2.0, 0.0]]], dtype=torch.float64),
                        torch.tensor([[[0.0, 0.0], [2.0, 0.0]]], dtype=torch.float64), pool=3, radius=1.5, share=1.0)
    assert tie[0].tolist() == [pytest.approx([0.5, 0.0]), pytest.approx([1.5, 0.0])]


def test_centroid_step_is_inference_only_and_moves_the_modes_ends() -> None:
    """goal_select_centroid: at inference the modes end at the moved goals (no longer all at
    a refined proposal), their probabilities unchanged; training ignores it."""
    from eqdrive_ros.inference import apply_inference_settings
    from eqdrive_ros.model.goal_decoder import centroid_step

    model = _model_ending_at_its_goals()
    agents, mask, lanes, lane_mask = random_scene(seed=21)
    with torch.no_grad():
        before = model(agents, mask, lanes, lane_mask)
        apply_inference_settings(model, {"goal_select_centroid": 1.0})
        out = model(agents, mask, lanes, lane_mask)
    assert torch.allclose(out.probs, before.probs, rtol=0.0, atol=1e-12)
    cfg = model.cfg
    prob = torch.softmax(before.goal.logits / cfg.goal_select_temperature, dim=-1)
    start = before.traj[:, 0, :, -1] - agents[:, :1, -1]  # [B, H, 2] the unmoved ends, metres from the agent
    ends = out.traj[:, 0, :, -1] - agents[:, :1, -1]
    # the proposals in the map frame: frame F is centred on the agent and turned by its
    # heading, found from the proposal the first mode ended at (the one at its distance)
    pos_f = before.goal.pos * cfg.scale  # [B, N, 2]
    j = (start[:, :1].norm(dim=-1) - pos_f.norm(dim=-1)).abs().argmin(-1)  # [B]
    at = pos_f[torch.arange(len(j)), j]  # [B, 2]
    turn = torch.atan2(start[:, 0, 1], start[:, 0, 0]) - torch.atan2(at[:, 1], at[:, 0])  # [B]
    c, s_ = torch.cos(turn)[:, None], torch.sin(turn)[:, None]
    pos_map = torch.stack([c * pos_f[..., 0] - s_ * pos_f[..., 1], s_ * pos_f[..., 0] + c * pos_f[..., 1]], -1)
    moved = centroid_step(prob, pos_map, start, cfg.goal_select_pool, cfg.goal_cover_m, 1.0)
    assert torch.allclose(ends, moved, atol=1e-6)
    assert (ends - start).norm(dim=-1).amax() > 1e-3, "some goal moved"
    assert ((ends - start).norm(dim=-1) <= cfg.goal_cover_m + 1e-9).all(), "within its disc"
    model.train()
    torch.manual_seed(0)
    a = model(agents, mask, lanes, lane_mask, focal_future=agents[:, 0, -30:]).traj
    apply_inference_settings(model, {"goal_select_centroid": 0.0})
    torch.manual_seed(0)
    b = model(agents, mask, lanes, lane_mask, focal_future=agents[:, 0, -30:]).traj
    assert torch.allclose(a, b, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("slow_midpoints", [True, False])
def test_fast_agents_select_with_their_own_settings(slow_midpoints: bool) -> None:
    """goal_fast_cv_m (inference): each agent at least that fast over the horizon is answered
    exactly as with goal_fast_midpoints / goal_fast_temperature / goal_fast_cover_m for every
    agent, each other agent as with the plain settings; training ignores it."""
    from eqdrive_ros.inference import apply_inference_settings

    model = make_model(torch.float64, goal_decoder=True)
    scene = random_scene(seed=8)
    with torch.no_grad():
        cv_m = model(*scene).goal.vel.norm(dim=-1) * model.cfg.t_out * model.cfg.scale  # [B]
        threshold = float(cv_m.median())
        fast = cv_m >= threshold
        assert fast.any() and (~fast).any(), "the scene needs slow and fast agents"
        slow_set = {"goal_select_midpoints": slow_midpoints, "goal_select_temperature": 1.25, "goal_cover_m": 2.0,
                    "goal_select_refine": 2, "goal_select_centroid": 1.0}
        fast_set = {**slow_set, "goal_select_midpoints": not slow_midpoints, "goal_select_temperature": 2.0,
                    "goal_cover_m": 3.0}
        answers = {}
        for name, settings in (("slow", slow_set), ("fast", fast_set), ("mixed", {
                **slow_set, "goal_fast_cv_m": threshold, "goal_fast_midpoints": not slow_midpoints,
                "goal_fast_temperature": 2.0, "goal_fast_cover_m": 3.0})):
            apply_inference_settings(model, {"goal_fast_cv_m": 0.0, **settings})
            answers[name] = model.forward_focal(*scene)  # trajectories [B, H, T, 2], probabilities [B, H]
    for part, rows in (("slow", ~fast), ("fast", fast)):
        for got, want in zip(answers["mixed"], answers[part]):
            assert torch.allclose(got[rows], want[rows], rtol=0.0, atol=1e-9), part
    # the two settings really differ on these agents (else the test shows nothing)
    assert not torch.allclose(answers["slow"][1][fast], answers["fast"][1][fast], atol=1e-6)
    model.train()
    out = model(*scene, focal_future=scene[0][:, 0, -30:])
    P, G = model.goal_decoder.lane_index.numel(), model.goal_decoder.grid.shape[0]
    assert (out.goal.logits.shape[1] - G) % P == 0, "training scores the trained proposals only (no midpoints)"


def test_fast_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="goal_fast_cv_m"):
        EqDriveConfig(goal_fast_cv_m=-1.0)
    with pytest.raises(ValueError, match="goal_fast_temperature"):
        EqDriveConfig(goal_fast_temperature=-0.5)
    with pytest.raises(ValueError, match="goal_fast_cover_m"):
        EqDriveConfig(goal_fast_cover_m=-2.0)
