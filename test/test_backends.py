"""The network backends (backends.py, model/export.py): the focal-only forward is the full
forward's focal slot; ONNX Runtime and torch choose the same goals and give the same
trajectories (within 1e-3 m) on generated and on real scenes (the bundled demo bag);
the exported graph is cached by weights and config."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros.backends import OnnxBackend, TorchBackend, make_backend
from eqdrive_ros.bags.scenes import read_bag_scenes
from eqdrive_ros.core.lane_map import LaneMap
from eqdrive_ros.core.scene_builder import SceneBatch, SceneBuilder, window_from_scene
from eqdrive_ros.errors import UsageError
from eqdrive_ros.inference import Forecaster, model_inputs, scene_config_for
from eqdrive_ros.model import load_checkpoint
from eqdrive_ros.model.export import graph_key
from eqdrive_ros.resources import default_model_path

from test_model_symmetry import make_model, random_scene

DEMO_BAG = Path(__file__).resolve().parents[1] / "bags" / "argoverse_demo"
TRAJ_TOL_M = 1e-3
PROB_TOL = 1e-4


@pytest.fixture(scope="module")
def shipped() -> torch.nn.Module:
    return load_checkpoint(default_model_path())[0].eval()


@pytest.fixture(scope="module")
def onnx_backend(shipped: torch.nn.Module) -> OnnxBackend:
    """The shipped model in ONNX Runtime (exported once per machine into the user cache)."""
    backend = make_backend("onnx", shipped, threads=1)
    assert isinstance(backend, OnnxBackend)
    return backend


def demo_batch(model: torch.nn.Module) -> SceneBatch:
    """Every track of every scene of the bundled real demo bag that can be predicted at t0
    (what the node predicts), with the scenes' own lanes."""
    builder = SceneBuilder(scene_config_for(model.cfg))
    batches = []
    for scene in read_bag_scenes(DEMO_BAG):
        window = window_from_scene(scene, builder.cfg)
        focal = window.eligible_focals(builder.cfg.min_valid_steps)
        batches.append(builder.build(window, focal, LaneMap(scene.lanes or [])))
    return SceneBatch.concat(batches)


@pytest.mark.parametrize("decoder", [{"goal_decoder": True}, {"goal_decoder": True, "goal_neighbour_features": True},
                                     {}])
def test_forward_focal_is_the_full_forwards_focal_slot(decoder: dict) -> None:
    model = make_model(torch.float64, **decoder)
    scene = random_scene(seed=4)
    with torch.no_grad():
        full = model(*scene)
        traj, probs = model.forward_focal(*scene)
    assert torch.equal(traj, full.traj[:, 0])
    assert torch.equal(probs, full.probs)


def _compare(torch_out: tuple[torch.Tensor, torch.Tensor], onnx_out: tuple[torch.Tensor, torch.Tensor]) -> None:
    (t1, p1), (t2, p2) = torch_out, onnx_out
    assert t1.shape == t2.shape and p1.shape == p2.shape
    # the same goals: every mode ends where the torch backend's does (and so the whole path)
    gap = (t1 - t2).norm(dim=-1)  # [B, H, T]
    assert gap.max().item() < TRAJ_TOL_M, f"trajectories differ by {gap.max().item():.2e} m"
    assert (p1 - p2).abs().max().item() < PROB_TOL


@pytest.mark.parametrize("batch", [1, 3, 64])
def test_onnx_matches_torch_on_generated_scenes(shipped, onnx_backend: OnnxBackend, batch: int) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_model import synthetic_batch

    inputs = synthetic_batch(shipped.cfg, batch, seed=batch)[:4]
    with torch.inference_mode():
        _compare(TorchBackend(shipped)(*inputs), onnx_backend(*inputs))


def test_onnx_matches_torch_on_real_scenes(shipped, onnx_backend: OnnxBackend) -> None:
    batch = demo_batch(shipped)
    assert len(batch) > 50
    inputs = model_inputs(batch)
    args = (inputs.agents, inputs.agent_mask, inputs.lanes, inputs.lane_mask)
    with torch.inference_mode():
        _compare(TorchBackend(shipped)(*args), onnx_backend(*args))
    # and through the Forecaster, as the node runs it
    a = Forecaster(shipped, backend="torch").predict(batch)
    b = Forecaster(shipped, backend="onnx").predict(batch)
    assert np.abs(a.traj - b.traj).max() < TRAJ_TOL_M
    assert np.abs(a.probs - b.probs).max() < PROB_TOL


def test_scenes_without_lanes_and_failing_batches(onnx_backend: OnnxBackend, shipped) -> None:
    """No lane candidate in the whole batch (the graph's lane rows would be empty), and a
    batch ONNX Runtime rejects: answered, by torch, never an exception."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_model import synthetic_batch

    agents, agent_mask, lanes, lane_mask = synthetic_batch(shipped.cfg, 5, seed=2)[:4]
    no_lanes = torch.zeros_like(lane_mask)
    with torch.inference_mode():
        _compare(TorchBackend(shipped)(agents, agent_mask, lanes, no_lanes), onnx_backend(agents, agent_mask, lanes, no_lanes))
        before = onnx_backend.fallbacks
        bad = agents[:, :, :-1]  # one step short: the graph refuses it
        with pytest.raises(ValueError, match="steps"):  # torch says why, as it would without onnx
            onnx_backend(bad, agent_mask[:, :, :-1], lanes, lane_mask)
    assert onnx_backend.fallbacks == before + 1


def test_empty_batch(onnx_backend: OnnxBackend, shipped) -> None:
    cfg = shipped.cfg
    empty = (torch.zeros(0, cfg.num_agents, cfg.t_in, 2), torch.zeros(0, cfg.num_agents, cfg.t_in, dtype=torch.bool),
             torch.zeros(0, cfg.num_lanes, cfg.lane_points, 2), torch.zeros(0, cfg.num_lanes, dtype=torch.bool))
    with torch.inference_mode():
        traj, probs = onnx_backend(*empty)
    assert traj.shape == (0, cfg.num_modes, cfg.t_out, 2) and probs.shape == (0, cfg.num_modes)


def test_the_graph_is_cached_by_weights_and_config(shipped, onnx_backend: OnnxBackend) -> None:
    stamp = onnx_backend.path.stat().st_mtime_ns
    again = make_backend("onnx", shipped)
    assert again.path == onnx_backend.path and again.path.stat().st_mtime_ns == stamp  # no new export
    other = load_checkpoint(default_model_path())[0]
    assert graph_key(other) == graph_key(shipped)
    other.cfg = other.cfg.replace(goal_max_candidates=3)
    assert graph_key(other) != graph_key(shipped)  # the graph depends on it
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)
    other.cfg = shipped.cfg
    assert graph_key(other) != graph_key(shipped)


def test_the_graph_is_cached_by_the_model_code(shipped, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A changed model module (a new release's selection) exports a new graph: the cache
    must not answer with the old code's graph for the same weights and config."""
    import shutil

    from eqdrive_ros.model import export

    package = Path(export.__file__).parent
    copy = tmp_path / "model"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    before = graph_key(shipped)
    monkeypatch.setattr(export, "__file__", str(copy / "export.py"))
    assert graph_key(shipped) == before  # the same code
    decoder = copy / "goal_decoder.py"
    decoder.write_text(decoder.read_text() + "\n# a change\n")
    assert graph_key(shipped) != before


def test_backend_choice_errors_and_fallback(caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(UsageError, match="unknown backend 'tensorrt'"):
        make_backend("tensorrt", make_model(torch.float32))
    lanes_model = make_model(torch.float32)  # lane decoder: not exportable, still runs
    with caplog.at_level(logging.WARNING):
        backend = make_backend("onnx", lanes_model)
    assert isinstance(backend, TorchBackend) and "no goal decoder" in caplog.text
