"""Masks, degenerate inputs, gradients, loss, overfitting, checkpoints, config and
summary of the EqDrive model (real forward passes, seeded random model)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from eqdrive_ros.model import (CheckpointError, EqDrive, EqDriveConfig, EqDriveOutput, eqdrive_loss,
                               load_checkpoint, parameter_summary, save_checkpoint)

from test_model_symmetry import DECODERS, L, T_IN, make_model, random_scene


def run(model, scene):
    with torch.no_grad():
        return model(*scene)


# --- masks -----------------------------------------------------------------------------

@pytest.mark.parametrize("decoder", list(DECODERS))
def test_padded_agent_has_no_influence(decoder: str) -> None:
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=7)
    mask[:, 3] = False
    ref = run(model, (agents[:, :3], mask[:, :3], lanes, lane_mask))
    for garbage in (0.0, 1e4, float("nan"), float("inf")):
        a = agents.clone()
        a[:, 3] = garbage
        out = run(model, (a, mask, lanes, lane_mask))
        assert torch.isfinite(out.traj[:, :3]).all() and torch.isfinite(out.probs).all()
        assert (out.traj[:, :3] - ref.traj).abs().amax().item() < 1e-9
        assert (out.probs - ref.probs).abs().amax().item() < 1e-12


@pytest.mark.parametrize("decoder", list(DECODERS))
def test_garbage_in_invalid_steps_has_no_influence(decoder: str) -> None:
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=8)
    mask[:, 1, ::3] = False
    mask[:, 0, :5] = False
    ref = run(model, (agents, mask, lanes, lane_mask))
    for garbage in (0.0, -777.0, float("nan")):
        a = torch.where(mask[..., None], agents, torch.full_like(agents, garbage))
        out = run(model, (a, mask, lanes, lane_mask))
        assert (out.traj - ref.traj).abs().amax().item() < 1e-9
        assert (out.probs - ref.probs).abs().amax().item() < 1e-12


@pytest.mark.parametrize("decoder", list(DECODERS))
def test_invalid_lanes_have_no_influence(decoder: str) -> None:
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=9)
    keep = lane_mask[0]  # use row 0's valid set in every row
    ref = run(model, (agents, mask, lanes[:, keep], torch.ones(lanes.shape[0], int(keep.sum()), dtype=torch.bool)))
    # the same valid lanes plus invalid lanes full of NaN, interleaved
    lm = keep.expand_as(lane_mask).clone()
    ln = torch.where(lm[..., None, None], lanes, torch.full_like(lanes, float("nan")))
    out = run(model, (agents, mask, ln, lm))
    assert (out.traj - ref.traj).abs().amax().item() < 1e-9
    assert (out.probs - ref.probs).abs().amax().item() < 1e-12


def test_ablation_switches() -> None:
    scene = random_scene(seed=10)
    agents, mask, lanes, lane_mask = scene
    no_nb = make_model(use_neighbours=False)
    out = run(no_nb, scene)
    moved = agents.clone()
    moved[:, 1:] += 5.0
    out2 = run(no_nb, (moved, mask, lanes, lane_mask))
    assert (out2.traj[:, 0] - out.traj[:, 0]).abs().amax().item() < 1e-9
    no_map = make_model(use_map=False)
    assert no_map.map_encoder is None
    out = run(no_map, scene)
    out2 = run(no_map, (agents, mask, lanes + 3.0, lane_mask))
    assert (out2.traj - out.traj).abs().amax().item() < 1e-12
    assert sum(p.numel() for p in no_map.parameters()) < sum(p.numel() for p in make_model().parameters())


# --- degenerate inputs -------------------------------------------------------------------

def degenerate_scenes():
    agents, mask, lanes, lane_mask = random_scene(seed=11)
    yield "no lanes", (agents, mask, lanes, torch.zeros_like(lane_mask))
    yield "zero lanes (L=0)", (agents, mask, lanes[:, :0], lane_mask[:, :0])
    only_focal = mask.clone()
    only_focal[:, 1:] = False
    yield "single valid agent", (agents, only_focal, lanes, lane_mask)
    yield "A=1", (agents[:, :1], mask[:, :1], lanes, lane_mask)
    two = mask.clone()
    two[:, 0] = False
    two[:, 0, -2:] = True
    yield "focal with 2 valid steps", (agents, two, lanes, lane_mask)
    one = mask.clone()
    one[:, 0] = False
    one[:, 0, -1] = True
    one[:, 1] = False
    one[:, 1, 4] = True
    yield "focal and neighbour with one step", (agents, one, lanes, lane_mask)
    still = agents.clone()
    still[:, :] = 0.0
    yield "everything static at the origin, no lanes", (still, mask, lanes, torch.zeros_like(lane_mask))


@pytest.mark.parametrize("decoder", list(DECODERS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_degenerate_inputs_finite_with_finite_gradients(dtype, decoder: str) -> None:
    model = make_model(dtype, **DECODERS[decoder])
    model.train()
    for name, scene in degenerate_scenes():
        scene = tuple(x.to(dtype) if x.is_floating_point() else x for x in scene)
        model.zero_grad()
        with torch.no_grad():
            future = model.eval()(*scene).traj[:, :, 0] + 1.0
        model.train()
        out = model(*scene, focal_future=future[:, 0])
        assert torch.isfinite(out.traj).all(), name
        assert torch.isfinite(out.logits).all(), name
        B, A = out.traj.shape[:2]
        loss = eqdrive_loss(out, future, torch.ones(B, A, 30, dtype=torch.bool), beta=0.5, cfg=model.cfg).total
        loss.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads, name
        assert all(torch.isfinite(g).all() for g in grads), name


def test_batch_independence_and_dtypes() -> None:
    model = make_model(torch.float32)
    agents, mask, lanes, lane_mask = (x.float() if x.is_floating_point() else x for x in random_scene(seed=12))
    with torch.no_grad():
        full = model(agents, mask, lanes, lane_mask)
        one = model(agents[1:2], mask[1:2], lanes[1:2], lane_mask[1:2])
    assert (full.traj[1:2] - one.traj).abs().amax().item() < 1e-4
    assert full.traj.dtype == torch.float32 and full.traj.shape == (3, 4, 6, 30, 2)
    assert torch.allclose(full.probs.sum(-1), torch.ones(3))
    with torch.inference_mode():
        inf = model(agents, mask, lanes, lane_mask)
    assert torch.equal(inf.traj, full.traj)


# --- loss ------------------------------------------------------------------------------

def test_loss_winner_takes_all_and_masking() -> None:
    B, A, H, T = 2, 3, 4, 30
    traj = torch.zeros(B, A, H, T, 2)
    for h in range(H):
        traj[:, :, h, :, 0] = float(h)  # mode h is h metres off in x
    future = torch.zeros(B, A, T, 2)
    future[..., 0] = 2.2  # closest: mode 2 (ADE 0.2)
    fmask = torch.ones(B, A, T, dtype=torch.bool)
    fmask[1, 2, 5] = False  # incomplete future: not supervised
    future[1, 2] = float("nan")  # and garbage there must not matter
    logits = torch.zeros(B, H)
    out = EqDriveOutput(traj=traj, logits=logits, probs=logits.softmax(-1))
    parts = eqdrive_loss(out, future, fmask, beta=0.5)
    assert torch.isfinite(parts.total)
    assert math.isclose(parts.reg.item(), 0.5 * 0.2, rel_tol=1e-5)
    assert math.isclose(parts.cls.item(), 0.5 * math.log(H), rel_tol=1e-5)
    assert parts.best_mode[0, 0].item() == 2 and not parts.supervised[1, 2]
    assert math.isclose(parts.total.item(), parts.reg.item() + parts.cls.item(), rel_tol=1e-6)
    # focal not supervised anywhere -> cls is 0, still differentiable
    fmask[:, 0, 0] = False
    logits.requires_grad_(True)
    parts = eqdrive_loss(EqDriveOutput(traj, logits, logits.softmax(-1)), future, fmask, beta=0.5)
    assert parts.cls.item() == 0.0
    parts.total.backward()


def test_loss_neighbour_weight_and_endpoint_winner() -> None:
    B, A, H, T = 1, 2, 2, 30
    t = torch.arange(1, T + 1, dtype=torch.float32)
    future = torch.zeros(B, A, T, 2)
    future[..., 0] = t
    future[:, 1, :, 1] = 5.0  # the neighbour is 5 m beside both modes
    traj = future[:, 0].clone()[:, None, None].repeat(1, A, H, 1, 1)  # [B, A, H, T, 2]
    traj[:, :, 0, -1, 1] += 3.0  # mode 0: exact but its endpoint 3 m off (ADE 0.1, FDE 3)
    traj[:, :, 1, :, 1] += 0.5  # mode 1: 0.5 m off everywhere (ADE 0.5, FDE 0.5)
    fmask = torch.ones(B, A, T, dtype=torch.bool)
    out = EqDriveOutput(traj=traj, logits=torch.zeros(B, H), probs=torch.full((B, H), 0.5))
    full = eqdrive_loss(out, future, fmask, beta=1.0)
    focal_only = eqdrive_loss(out, future, fmask, beta=1.0, neighbour_weight=0.0)
    assert focal_only.reg.item() == pytest.approx(0.1, rel=1e-5)  # the far neighbour no longer counts
    assert full.reg.item() > 1.0
    assert full.best_mode[0, 0].item() == 0  # by ADE
    assert eqdrive_loss(out, future, fmask, beta=1.0, winner="ade+fde").best_mode[0, 0].item() == 1
    with pytest.raises(ValueError, match="winner"):
        eqdrive_loss(out, future, fmask, beta=1.0, winner="fde-only")


def synthetic_batch(n: int = 8, seed: int = 0):
    """Scenes whose futures are learnable functions of the past (curving, braking)."""
    g = torch.Generator().manual_seed(seed)
    A, T_OUT = 4, 30
    steps = torch.arange(T_IN + T_OUT, dtype=torch.float32)
    start = torch.randn(n, A, 1, 2, generator=g) * 10.0
    speed = 0.5 + torch.rand(n, A, 1, 1, generator=g)
    yaw0 = torch.rand(n, A, 1, 1, generator=g) * 2 * math.pi
    yaw_rate = 0.02 * torch.randn(n, A, 1, 1, generator=g)
    yaw = yaw0 + yaw_rate * steps[:, None]
    pos = start + torch.cumsum(speed * torch.cat([torch.cos(yaw), torch.sin(yaw)], -1), dim=2)
    pos = pos - pos[:, :1, T_IN - 1:T_IN]
    agents, future = pos[:, :, :T_IN], pos[:, :, T_IN:]
    mask = torch.ones(n, A, T_IN, dtype=torch.bool)
    fmask = torch.ones(n, A, T_OUT, dtype=torch.bool)
    lanes = torch.zeros(n, L, 100, 2)
    lanes[..., 0] = torch.linspace(-50, 50, 100)
    lanes[..., 1] = torch.arange(L, dtype=torch.float32)[None, :, None] * 3.5 - 15.0
    lane_mask = torch.ones(n, L, dtype=torch.bool)
    return agents, mask, lanes, lane_mask, future, fmask


def test_overfit_small_batch() -> None:
    torch.manual_seed(0)
    cfg = EqDriveConfig(dropout=0.0)
    model = EqDrive(cfg)
    agents, mask, lanes, lane_mask, future, fmask = synthetic_batch()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(150):
        opt.zero_grad()
        parts = eqdrive_loss(model(agents, mask, lanes, lane_mask), future, fmask, cfg.beta)
        parts.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append((parts.total.item(), parts.reg.item() / cfg.beta))
    first, last = losses[0], min(losses[-10:])
    assert last[0] < 0.5 * first[0], (first, last)
    assert last[1] < 0.5 * first[1], (first, last)  # best-mode ADE in metres halves at least


# --- checkpoints -------------------------------------------------------------------------

def test_checkpoint_round_trip(tmp_path) -> None:
    cfg = EqDriveConfig(dropout=0.0, prob_context=True)
    torch.manual_seed(3)
    model = EqDrive(cfg).eval()
    path = save_checkpoint(tmp_path / "sub" / "m.pt", model, {"epoch": 7, "val": {"minFDE": 2.5}})
    loaded, extra = load_checkpoint(path)
    assert extra == {"epoch": 7, "val": {"minFDE": 2.5}}
    assert loaded.cfg == cfg and not loaded.training
    scene = tuple(x.float() if x.is_floating_point() else x for x in random_scene(seed=13))
    a, b = run(model, scene), run(loaded, scene)
    assert torch.equal(a.traj, b.traj) and torch.equal(a.probs, b.probs)


def test_checkpoint_errors(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"this is not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    good = save_checkpoint(tmp_path / "good.pt", EqDrive(EqDriveConfig(hidden=16, channels=16)), {})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(CheckpointError):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not an EqDrive checkpoint"):
        load_checkpoint(foreign)
    payload = torch.load(good, weights_only=True)
    payload["config"]["hidden"] = 32  # config no longer matches the weights
    mismatch = tmp_path / "mismatch.pt"
    torch.save(payload, mismatch)
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(mismatch)
    payload = torch.load(good, weights_only=True)
    payload["config"]["flux_capacitor"] = 1
    unknown = tmp_path / "unknown.pt"
    torch.save(payload, unknown)
    with pytest.raises(CheckpointError, match="flux_capacitor"):
        load_checkpoint(unknown)
    payload = torch.load(good, weights_only=True)
    del payload["state_dict"][next(iter(payload["state_dict"]))]
    missing = tmp_path / "missing_tensor.pt"
    torch.save(payload, missing)
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(missing)


# --- config / summary ------------------------------------------------------------------------

def test_config_round_trip_and_validation() -> None:
    cfg = EqDriveConfig()
    assert EqDriveConfig.from_dict(cfg.to_dict()) == cfg
    assert (cfg.t_in, cfg.t_out, cfg.num_agents, cfg.num_lanes, cfg.lane_points, cfg.num_modes) == (20, 30, 4, 10, 100, 6)
    assert (cfg.hidden, cfg.channels, cfg.beta, cfg.scale) == (64, 64, 0.5, 10.0)
    with pytest.raises(ValueError, match="unknown EqDriveConfig key"):
        EqDriveConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError):
        replace(cfg, beta=1.5)
    with pytest.raises(ValueError):
        replace(cfg, activation="tanh")
    with pytest.raises(ValueError):
        replace(cfg, heading_stationary_m=2.0, heading_moving_m=1.0)


def test_parameter_budget_and_summary() -> None:
    model = EqDrive(EqDriveConfig())
    n = sum(p.numel() for p in model.parameters())
    print(f"EqDrive paper config: {n:,} parameters")
    assert 1.0e6 <= n <= 1.4e6
    table = parameter_summary(model)
    assert "total" in table and f"{n:,}" in table
    for name in ("map_encoder", "interaction", "shared", "heads", "decoder", "probability"):
        assert name in table


def test_runtime_helpers() -> None:
    from eqdrive_ros.model.runtime import configure_cpu, tune_malloc
    assert isinstance(tune_malloc(), bool)
    n = torch.get_num_threads()
    configure_cpu(threads=n, malloc=False)
    assert torch.get_num_threads() == n
