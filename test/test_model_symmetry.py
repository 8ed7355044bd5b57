"""SE(2) equivariance and permutation symmetries of EqDrive (real forward passes of a
randomly initialised, seeded model). The model is first checked to produce
non-trivial, input-dependent outputs -- otherwise a symmetry test proves nothing."""

from __future__ import annotations

import math

import pytest
import torch

from eqdrive_ros.model import EqDrive, EqDriveConfig

T_IN, A, L, K = 20, 4, 10, 100


def rot(theta: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]], dtype=dtype)


def transform(x: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return x @ R.T + t


def random_scene(B: int = 3, seed: int = 0, dtype=torch.float64):
    """Generic scene: curved tracks, partial observations, a padded agent, random lanes."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(T_IN, dtype=dtype)
    start = torch.randn(B, A, 1, 2, generator=g, dtype=dtype) * 12.0
    vel = torch.randn(B, A, 1, 2, generator=g, dtype=dtype) * 1.2
    acc = torch.randn(B, A, 1, 2, generator=g, dtype=dtype) * 0.05
    agents = start + vel * steps[:, None] + 0.5 * acc * steps[:, None] ** 2
    agents = agents + 0.03 * torch.randn(B, A, T_IN, 2, generator=g, dtype=dtype)
    agents = agents - agents[:, :1, -1:]  # centred on the focal agent
    mask = torch.rand(B, A, T_IN, generator=g) > 0.15
    mask[:, 0, -1] = True
    mask[0, 3] = False  # a padded agent
    mask[1, 2, :15] = False  # a late-appearing agent
    agents = torch.where(mask[..., None], agents, torch.full_like(agents, 123.0))  # garbage
    lane_start = torch.randn(B, L, 1, 2, generator=g, dtype=dtype) * 15.0
    heading = torch.rand(B, L, 1, 1, generator=g, dtype=dtype) * 2 * math.pi
    u = torch.cat([torch.cos(heading), torch.sin(heading)], -1)
    s = torch.linspace(-30, 30, K, dtype=dtype)[None, None, :, None]
    bend = 0.002 * torch.randn(B, L, 1, 1, generator=g, dtype=dtype)
    lanes = lane_start + u * s + torch.cat([-u[..., 1:], u[..., :1]], -1) * bend * s ** 2
    lane_mask = torch.rand(B, L, generator=g) > 0.3
    lane_mask[:, 0] = True
    return agents, mask, lanes, lane_mask


def parked_scene(dtype=torch.float64):
    """Focal agent stationary (tiny jitter): the heading must come from the nearest lane."""
    agents, mask, lanes, lane_mask = random_scene(B=2, seed=3, dtype=dtype)
    g = torch.Generator().manual_seed(5)
    agents[:, 0] = 2.0 + 0.01 * torch.randn(2, T_IN, 2, generator=g, dtype=dtype)
    mask[:, 0] = True
    return agents, mask, lanes, lane_mask


def straight_scene(dtype=torch.float64):
    """Everyone drives straight at constant speed along parallel lanes."""
    B = 2
    steps = torch.arange(T_IN, dtype=dtype)
    offsets = torch.tensor([[0.0, 0.0], [-15.0, 3.5], [10.0, -3.5], [-30.0, 0.0]], dtype=dtype)
    speeds = torch.tensor([1.2, 1.0, 1.4, 0.9], dtype=dtype)
    x = offsets[None, :, None, 0] + speeds[None, :, None] * steps
    y = offsets[None, :, None, 1].expand(1, A, T_IN)
    agents = torch.stack([x, y], -1).expand(B, A, T_IN, 2).clone()
    agents = agents - agents[:, :1, -1:]
    mask = torch.ones(B, A, T_IN, dtype=torch.bool)
    s = torch.linspace(-50, 50, K, dtype=dtype)
    lanes = torch.zeros(B, L, K, 2, dtype=dtype)
    for i in range(L):
        lanes[:, i, :, 0] = s
        lanes[:, i, :, 1] = 3.5 * (i - 3) + 0.1 * i
    lane_mask = torch.ones(B, L, dtype=torch.bool)
    lane_mask[:, 7:] = False
    return agents, mask, lanes, lane_mask


def make_model(dtype=torch.float64, **overrides) -> EqDrive:
    torch.manual_seed(0)
    model = EqDrive(EqDriveConfig(**overrides)).to(dtype).eval()
    return model


def check_nontrivial(model: EqDrive, scene) -> None:
    """Outputs must vary across modes and depend on neighbours and lanes."""
    agents, mask, lanes, lane_mask = scene
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
        spread = (out.traj[:, 0] - out.traj[:, 0].mean(1, keepdim=True)).abs().amax()
        assert spread > 0.05, "modes are (nearly) identical"
        assert out.probs.std(-1).amin() > 1e-4, "probabilities are uniform"
        moved = agents.clone()
        moved[:, 1] = moved[:, 1] + torch.tensor([1.5, -2.0], dtype=agents.dtype)
        out2 = model(moved, mask, lanes, lane_mask)
        assert (out2.traj[:, 0] - out.traj[:, 0]).abs().amax() > 1e-3, "focal ignores neighbours"
        lanes2 = lanes.clone()
        lanes2[:, 0] = lanes2[:, 0] + 2.0
        out3 = model(agents, mask, lanes2, lane_mask)
        assert (out3.traj[:, 0] - out.traj[:, 0]).abs().amax() > 1e-4, "focal ignores the map"


SCENES = {"generic": random_scene, "parked": parked_scene, "straight": straight_scene}
# the focal decoders (model/lane_decoder.py, model/goal_decoder.py)
DECODERS = {"lanes": {}, "goals": {"goal_decoder": True},
            "goals+neighbours": {"goal_decoder": True, "goal_neighbour_features": True}}


@pytest.mark.parametrize("decoder", list(DECODERS))
@pytest.mark.parametrize("cv_residual", [True, False])
@pytest.mark.parametrize("name", list(SCENES))
def test_se2_equivariance_float64(name: str, cv_residual: bool, decoder: str) -> None:
    model = make_model(cv_residual=cv_residual, **DECODERS[decoder])
    scene = SCENES[name]()
    if name == "generic":
        check_nontrivial(model, scene)
    agents, mask, lanes, lane_mask = scene
    R, t = rot(2.1), torch.tensor([3000.0, -2500.0], dtype=torch.float64)
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
        out_t = model(transform(agents, R, t), mask, transform(lanes, R, t), lane_mask)
    expected = transform(out.traj, R, t)
    err = (out_t.traj - expected).abs().amax().item()
    assert err < 1e-7, f"{name}: trajectory error {err:.3g} m"
    assert (out_t.probs - out.probs).abs().amax().item() < 1e-9
    assert torch.isfinite(out.traj).all()


@pytest.mark.parametrize("decoder", list(DECODERS))
@pytest.mark.parametrize("name", list(SCENES))
def test_se2_equivariance_float32(name: str, decoder: str) -> None:
    model = make_model(torch.float32, **DECODERS[decoder])
    agents, mask, lanes, lane_mask = (x.float() if x.is_floating_point() else x for x in SCENES[name]())
    R, t = rot(-0.7, torch.float32), torch.tensor([4.0, -3.0])
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
        out_t = model(transform(agents, R, t), mask, transform(lanes, R, t), lane_mask)
    err = (out_t.traj - transform(out.traj, R, t)).abs()
    assert err.median().item() < 1e-4, f"{name}: median error {err.median().item():.3g} m"
    assert err.max().item() < 1e-2
    assert (out_t.probs - out.probs).abs().amax().item() < 1e-3


def test_float32_city_coordinates_keep_precision() -> None:
    """float64 inputs far from the origin with a float32 model: the model subtracts the
    origin in float64 first, so the result matches the centred scene."""
    model = make_model(torch.float32)
    agents, mask, lanes, lane_mask = random_scene(seed=2)
    t = torch.tensor([4500.0, 3200.0], dtype=torch.float64)
    with torch.no_grad():
        out = model(agents.float(), mask, lanes.float(), lane_mask)
        out_far = model(agents + t, mask, lanes + t, lane_mask)
    err = (out_far.traj - t - out.traj.double()).abs()
    assert err.median().item() < 1e-4


@pytest.mark.parametrize("decoder", list(DECODERS))
def test_neighbour_permutation(decoder: str) -> None:
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=4)
    perm = torch.tensor([0, 3, 1, 2])
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
        out_p = model(agents[:, perm], mask[:, perm], lanes, lane_mask)
    assert (out_p.traj - out.traj[:, perm]).abs().amax().item() < 1e-9
    assert (out_p.probs - out.probs).abs().amax().item() < 1e-12


@pytest.mark.parametrize("decoder", list(DECODERS))
def test_lane_permutation(decoder: str) -> None:
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=5)
    perm = torch.randperm(L, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
        out_p = model(agents, mask, lanes[:, perm], lane_mask[:, perm])
    assert (out_p.traj - out.traj).abs().amax().item() < 1e-9
    assert (out_p.probs - out.probs).abs().amax().item() < 1e-12


@pytest.mark.parametrize("decoder", list(DECODERS))
def test_lane_point_order_matters(decoder: str) -> None:
    """Lanes are directed (travel direction): reversing one is a different map."""
    model = make_model(**DECODERS[decoder])
    agents, mask, lanes, lane_mask = random_scene(seed=6)
    lanes2 = lanes.clone()
    lanes2[:, 0] = lanes2[:, 0].flip(-2)
    with torch.no_grad():
        a = model(agents, mask, lanes, lane_mask).traj
        b = model(agents, mask, lanes2, lane_mask).traj
    assert (a - b).abs().amax() > 1e-5
