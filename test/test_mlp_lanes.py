"""The "MLP with lanes" baseline: shapes, masking, pooling, symmetry, training, checkpoints, CLI."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros import evaluate as eval_cli
from eqdrive_ros import train as train_cli
from eqdrive_ros.baselines.mlp import (
    FORMAT,
    VARIANTS,
    MlpBaseline,
    MlpConfig,
    MlpLanes,
    MlpLanesConfig,
    build_mlp,
    load_mlp,
    mlp_config,
    mlp_inputs,
    mlp_loss,
    predict_mlp,
    save_mlp,
    train_mlp_baseline,
)
from eqdrive_ros.core.scene_builder import SceneBatch, SceneConfig
from eqdrive_ros.data.synthetic import write_dataset
from eqdrive_ros.evaluation.evaluator import default_methods
from eqdrive_ros.metrics import forecast_errors, summarize
from eqdrive_ros.resources import default_mlp_path

torch.set_num_threads(1)

SCENE = SceneConfig()
DT_S = 0.1
SMALL = MlpLanesConfig(hidden=64, lane_hidden=32)  # fast, same geometry as the paper config


def _arc(heading: np.ndarray, curvature: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points [B, S, 2] at arc lengths ``s`` [B, S] of circles through 0 with ``heading`` [B], ``curvature`` [B]."""
    h, k = heading[:, None], curvature[:, None]
    safe = np.where(np.abs(k) < 1e-6, 1e-6, k)
    x = np.where(np.abs(k) < 1e-6, s, np.sin(safe * s) / safe)
    y = np.where(np.abs(k) < 1e-6, 0.0, (1.0 - np.cos(safe * s)) / safe)
    return np.stack([x * np.cos(h) - y * np.sin(h), x * np.sin(h) + y * np.cos(h)], -1)


def synthetic_batch(n: int, seed: int = 0, no_lane_share: float = 0.2, max_candidates: int = SCENE.num_lanes) -> SceneBatch:
    """Focal agents driving straight at constant speed, then following candidate 0 (a random
    curve through their position) in the future; the other (1..max_candidates) candidates are
    random curves; a ``no_lane_share`` of the scenes has none (and goes straight on)."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(3.0, 12.0, n)
    steps = np.arange(-(SCENE.t_in - 1), 1) * DT_S  # [T_in] s, 0 = t0
    past = _arc(heading, np.zeros(n), speed[:, None] * steps[None])  # [n, T_in, 2]
    lane_s = np.arange(SCENE.lane_points) * SCENE.lane_spacing_m - SCENE.lane_behind_m  # [K]
    lanes = np.stack([_arc(heading + rng.normal(0, 0.05, n), rng.uniform(-0.04, 0.04, n),
                           np.broadcast_to(lane_s, (n, SCENE.lane_points)))
                      for _ in range(SCENE.num_lanes)], 1)  # [n, L, K, 2]
    lane_mask = np.arange(SCENE.num_lanes)[None] < rng.integers(1, max_candidates + 1, n)[:, None]
    lane_mask[rng.random(n) < no_lane_share] = False
    fut_s = speed[:, None] * np.arange(1, SCENE.t_out + 1)[None] * DT_S  # [n, T_out]
    along = np.stack([np.stack([np.interp(fut_s[i], lane_s, lanes[i, 0, :, d]) for d in range(2)], -1)
                      for i in range(n)])  # [n, T_out, 2]
    straight = _arc(heading, np.zeros(n), fut_s)
    future = np.where(lane_mask[:, :1, None], along, straight)
    agents = np.zeros((n, SCENE.num_agents, SCENE.t_in, 2), np.float32)
    agent_mask = np.zeros((n, SCENE.num_agents, SCENE.t_in), bool)
    agents[:, 0], agent_mask[:, 0] = past, True
    fut = np.zeros((n, SCENE.num_agents, SCENE.t_out, 2), np.float32)
    fut_mask = np.zeros((n, SCENE.num_agents, SCENE.t_out), bool)
    fut[:, 0], fut_mask[:, 0] = future, True
    lanes = np.where(lane_mask[..., None, None], lanes, 0.0).astype(np.float32)
    return SceneBatch([f"s{i}" for i in range(n)], rng.uniform(-3000, 3000, (n, 2)),
                      np.tile(np.arange(SCENE.num_agents), (n, 1)), agents, agent_mask, lanes, lane_mask, fut, fut_mask)


def _model(seed: int = 0, cfg: MlpLanesConfig = SMALL) -> MlpLanes:
    torch.manual_seed(seed)
    model = build_mlp(cfg)
    with torch.no_grad():  # nonzero "no lane" vector and lane weights that matter
        model.no_lane.normal_()
    return model.eval()


def test_config_matches_the_scene_geometry() -> None:
    cfg = MlpLanesConfig()
    assert cfg.lane_origin_index == SCENE.lane_origin_index == 20
    np.testing.assert_array_equal(cfg.point_index(), 20 + 4 * np.arange(20))
    assert (cfg.point_index()[-1] - cfg.lane_origin_index) * SCENE.lane_spacing_m == pytest.approx(76.0)
    assert mlp_config("lanes") == cfg and mlp_config("past") == MlpConfig()
    coarse = MlpLanesConfig.for_scene(replace(SCENE, lane_points=50))
    assert coarse.point_index()[-1] < 50 and coarse.lane_origin_index == SceneConfig(lane_points=50).lane_origin_index
    with pytest.raises(ValueError, match="do not fit"):
        MlpLanesConfig(lane_points=50)
    with pytest.raises(ValueError, match="unknown MLP variant"):
        mlp_config("neighbours")


def test_forward_shapes() -> None:
    b = synthetic_batch(5)
    model = _model()
    x, rot = mlp_inputs(b, np.arange(len(b)), model.cfg)
    assert x.lanes is not None and x.lane_mask is not None
    assert x.hist.shape == (5, 20, 2) and x.lanes.shape == (5, 6, 20, 2) and x.lane_mask.shape == (5, 6)
    assert rot.shape == (5, 2, 2)
    traj, logits = model(*x.tensors())
    assert traj.shape == (5, 6, 30, 2) and logits.shape == (5, 6)
    traj, probs = predict_mlp(model, b)
    assert traj.shape == (5, 6, 30, 2) and probs.shape == (5, 6)
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-6)
    assert (np.diff(probs, axis=1) <= 0).all()  # ranked


def test_lanes_change_the_output() -> None:
    b = synthetic_batch(6, no_lane_share=0.0)
    model = _model()
    bare = replace(b, lane_mask=np.zeros_like(b.lane_mask))
    assert np.abs(predict_mlp(model, b)[0] - predict_mlp(model, bare)[0]).max() > 1e-3


def test_masked_and_extra_candidates_are_ignored() -> None:
    b = synthetic_batch(8, seed=1, no_lane_share=0.25)
    model = _model()
    ref = predict_mlp(model, b)
    rng = np.random.default_rng(5)
    lanes = b.lanes.copy()
    lanes[~b.lane_mask] = rng.uniform(-1e4, 1e4, lanes[~b.lane_mask].shape)
    lanes[:, model.cfg.num_candidates :] = rng.uniform(-1e4, 1e4, lanes[:, model.cfg.num_candidates :].shape)
    mask = b.lane_mask.copy()
    mask[:, model.cfg.num_candidates :] = True  # beyond num_candidates: never used, valid or not
    out = predict_mlp(model, replace(b, lanes=lanes, lane_mask=mask))
    np.testing.assert_allclose(out[0], ref[0], atol=1e-6)
    np.testing.assert_allclose(out[1], ref[1], atol=1e-7)


def test_permuting_candidates_leaves_the_output_unchanged() -> None:
    b = synthetic_batch(8, seed=2, no_lane_share=0.0)
    model = _model()
    ref = predict_mlp(model, b)
    c = model.cfg.num_candidates
    rng = np.random.default_rng(0)
    perm = np.stack([np.concatenate([rng.permutation(c), np.arange(c, SCENE.num_lanes)]) for _ in range(len(b))])
    lanes = np.take_along_axis(b.lanes, perm[:, :, None, None], axis=1)
    mask = np.take_along_axis(b.lane_mask, perm, axis=1)
    out = predict_mlp(model, replace(b, lanes=lanes, lane_mask=mask))
    np.testing.assert_allclose(out[0], ref[0], atol=1e-5)
    np.testing.assert_allclose(out[1], ref[1], atol=1e-6)


def test_no_lanes_give_finite_output_and_gradients() -> None:
    b = synthetic_batch(6, seed=3, no_lane_share=1.0)
    assert not b.lane_mask.any()
    model = _model()
    traj, probs = predict_mlp(model, b)
    assert np.isfinite(traj).all() and np.isfinite(probs).all()
    # No lane slots at all (L = 0) works too.
    empty = replace(b, lanes=b.lanes[:, :0], lane_mask=b.lane_mask[:, :0])
    np.testing.assert_allclose(predict_mlp(model, empty)[0], traj, atol=1e-6)
    # Gradients stay finite and reach the "no lane" vector.
    model.train()
    x, _ = mlp_inputs(b, np.arange(len(b)), model.cfg)
    out, logits = model(*x.tensors())
    (out.square().mean() + logits.square().mean()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert all(torch.isfinite(g).all() for g in grads)
    assert model.no_lane.grad is not None and model.no_lane.grad.abs().sum() > 0


def _rigid(b: SceneBatch, angle: float, shift: np.ndarray) -> SceneBatch:
    """The whole scene rotated by ``angle`` about the map origin and shifted by ``shift``,
    re-centred on the moved focal agent as the scene builder does (float64, then float32)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    origin = b.origin @ rot.T + shift  # [B, 2]
    def move(centred: np.ndarray, valid: np.ndarray) -> np.ndarray:
        world = centred.astype(np.float64) + b.origin.reshape(-1, *[1] * (centred.ndim - 2), 2)
        moved = world @ rot.T + shift - origin.reshape(-1, *[1] * (centred.ndim - 2), 2)
        return np.where(valid[..., None], moved, 0.0).astype(np.float32)
    assert b.future is not None and b.future_mask is not None
    return replace(b, origin=origin, agents=move(b.agents, b.agent_mask),
                   lanes=move(b.lanes, np.broadcast_to(b.lane_mask[:, :, None], b.lanes.shape[:3])),
                   future=move(b.future, b.future_mask))


def test_rigid_motion_moves_the_predictions() -> None:
    b = synthetic_batch(16, seed=4)
    model = train_mlp_baseline(b, replace(SMALL, epochs=3, batch_size=8), seed=0)  # not just the init
    traj, probs = predict_mlp(model, b)
    for angle, shift in ((0.7, np.array([1234.5, -678.9])), (-2.9, np.array([-2500.0, 4100.0]))):
        moved = _rigid(b, angle, shift)
        traj2, probs2 = predict_mlp(model, moved)
        c, s = np.cos(angle), np.sin(angle)
        expect = traj @ np.array([[c, -s], [s, c]]).T  # centred predictions rotate, the origin carries the shift
        np.testing.assert_allclose(traj2 + moved.origin[:, None, None], expect + moved.origin[:, None, None],
                                   atol=1e-3)
        np.testing.assert_allclose(probs2, probs, atol=1e-4)


def test_short_training_reduces_the_loss() -> None:
    b = synthetic_batch(256, seed=6)  # up to 10 candidates, a fifth of the scenes without lanes
    cfg = replace(SMALL, epochs=20, batch_size=64)
    torch.manual_seed(0)  # the same initial weights as train_mlp_baseline(seed=0)
    start = mlp_loss(build_mlp(cfg), b)
    trained = mlp_loss(train_mlp_baseline(b, cfg, seed=0), b)
    assert np.isfinite(trained) and trained < 0.5 * start, (start, trained)


def test_lanes_beat_the_past_when_the_future_follows_the_lane() -> None:
    """One candidate per scene, and the future follows it: the past alone cannot know the curve."""
    train, held_out = synthetic_batch(384, seed=6, max_candidates=1), synthetic_batch(256, seed=60, max_candidates=1)
    cfg = replace(SMALL, epochs=30, batch_size=64)
    lanes = train_mlp_baseline(train, cfg, seed=0)
    past = train_mlp_baseline(train, MlpConfig(hidden=cfg.hidden, epochs=cfg.epochs, batch_size=cfg.batch_size),
                              seed=0)
    assert held_out.future is not None
    fde = {name: summarize(forecast_errors(*predict_mlp(m, held_out), held_out.future[:, 0]))["minFDE"]
           for name, m in (("lanes", lanes), ("past", past))}
    assert fde["lanes"] < 0.6 * fde["past"], fde


def test_save_load_round_trip(tmp_path: Path) -> None:
    b = synthetic_batch(6, seed=7)
    model = _model()
    path = tmp_path / "lanes.pt"
    save_mlp(path, model, {"note": "x"})
    loaded = load_mlp(path)
    assert isinstance(loaded, MlpLanes) and loaded.cfg == model.cfg
    assert load_mlp(path, "lanes").cfg == model.cfg
    for a, c in zip(predict_mlp(model, b), predict_mlp(loaded, b)):
        np.testing.assert_array_equal(a, c)
    with pytest.raises(ValueError, match="expected 'past'"):
        load_mlp(path, "past")
    torch.save({"format": "something-else"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not an eqdrive MLP"):
        load_mlp(tmp_path / "bad.pt")


OLD_CONFIG = {"t_in": 20, "t_out": 30, "num_modes": 6, "hidden": 32, "heading_window": 10, "min_heading_m": 0.5,
              "beta": 0.5, "epochs": 60, "batch_size": 256, "lr": 0.001, "weight_decay": 0.01}  # before lanes


def test_old_past_only_checkpoint_still_loads(tmp_path: Path) -> None:
    b = synthetic_batch(6, seed=8)
    torch.manual_seed(0)
    old = MlpBaseline(MlpConfig(**OLD_CONFIG))
    path = tmp_path / "old.pt"
    torch.save({"format": FORMAT, "config": OLD_CONFIG, "state_dict": old.state_dict(), "extra": {}}, path)
    loaded = load_mlp(path, "past")
    assert isinstance(loaded, MlpBaseline) and not isinstance(loaded, MlpLanes)
    np.testing.assert_array_equal(predict_mlp(loaded, b)[0], predict_mlp(old.eval(), b)[0])
    # A past-only model saved now keeps the old format string.
    save_mlp(tmp_path / "new.pt", loaded, {})
    assert torch.load(tmp_path / "new.pt", weights_only=True)["format"] == FORMAT
    shipped = default_mlp_path()
    if shipped.exists():
        assert isinstance(load_mlp(shipped, "past"), MlpBaseline)


def test_evaluator_scores_both_mlps() -> None:
    b = synthetic_batch(4, seed=9)
    past = build_mlp(MlpConfig(hidden=16))
    methods = default_methods(None, SCENE.t_out, past, _model())
    assert {"mlp", "mlp_lanes"} <= set(methods)
    assert methods["mlp_lanes"](b)[0].shape == (4, 6, 30, 2)
    assert "mlp_lanes" not in default_methods(None, SCENE.t_out, past)


def test_cli_flag_values() -> None:
    parser = train_cli.build_parser()
    assert parser.parse_args([]).mlp_baseline is None
    assert parser.parse_args(["--mlp-baseline"]).mlp_baseline == "past"
    assert parser.parse_args(["--mlp-baseline", "lanes"]).mlp_baseline == "lanes"
    action = next(a for a in parser._actions if a.dest == "mlp_baseline")
    assert tuple(action.choices) == VARIANTS
    with pytest.raises(SystemExit):
        parser.parse_args(["--mlp-baseline", "neighbours"])


def test_cli_trains_and_scores_mlp_lanes(tmp_path: Path) -> None:
    data = tmp_path / "synthetic"
    write_dataset(data, num_scenes=24, seed=3)
    out = tmp_path / "run"
    common = ["--data", str(data / "scenes"), "--map", str(data / "hd_map")]
    assert train_cli.main(common + ["--out", str(out), "--epochs", "1", "--mlp-baseline", "lanes", "--split", "scene",
                                    "--val-fraction", "0.3", "--no-progress", "--workers", "1", "--threads", "1"]) == 0
    ckpt = out / "mlp_lanes.pt"
    assert ckpt.exists() and not (out / "mlp_baseline.pt").exists()
    model = load_mlp(ckpt, "lanes")
    assert model.cfg == mlp_config("lanes", epochs=1)
    extra = torch.load(ckpt, weights_only=True)["extra"]
    assert np.isfinite(extra["val"]["minFDE"]) and asdict(model.cfg)["num_candidates"] == 6
    report = tmp_path / "r.json"
    assert eval_cli.main(common + ["--no-model", "--mlp-lanes", str(ckpt), "--json", str(report), "--workers", "1",
                                   "--no-progress"]) == 0
    r = json.loads(report.read_text())
    assert np.isfinite(r["mlp_lanes"]["minFDE"])
    # A lanes checkpoint is not accepted as the past-only --mlp.
    assert eval_cli.main(common + ["--no-model", "--mlp", str(ckpt), "--workers", "1", "--no-progress"]) == 2
