"""Training end to end: CLI, cache, checkpoints, resume, determinism, DDP, overfitting."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros import train as train_cli
from eqdrive_ros.core.scene_builder import SceneConfig
from eqdrive_ros.inference import model_inputs
from eqdrive_ros.model.checkpoint import load_checkpoint
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.model.eqdrive import EqDrive
from eqdrive_ros.model.loss import eqdrive_loss
from eqdrive_ros.training.samples import build_samples
from eqdrive_ros.training.split import is_validation_scene
from eqdrive_ros.data.directory import list_scene_sources
from train_helpers import TINY, synthetic_fixture


synthetic = synthetic_fixture(num_scenes=40, seed=3)


def _train(args: list[str]) -> int:
    # the generated scenes are all one junction (one place): split them by scene id
    return train_cli.main(args + TINY + ["--no-progress", "--workers", "1", "--threads", "1", "--split", "scene"])


def test_summary_paper_config_within_budget(capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["--summary"]) == 0
    total = [line for line in capsys.readouterr().out.splitlines() if line.startswith("total")]
    count = int(total[0].split()[1].replace(",", ""))
    assert 1_000_000 <= count <= 1_400_000


def test_train_resume_and_logs(synthetic: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    common = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
              "--cache-dir", str(tmp_path / "cache"), "--batch-size", "16", "--val-fraction", "0.3"]
    assert _train(common + ["--epochs", "2"]) == 0
    assert (out / "latest.pt").exists() and (out / "best.pt").exists()
    rows = [json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    assert all(np.isfinite(r["val_minFDE"]) for r in rows)
    assert (out / "log.csv").read_text().count("\n") == 3
    # Same --out without --resume is refused (never overwrite a run silently).
    assert _train(common + ["--epochs", "3"]) == 2
    assert _train(common + ["--epochs", "3", "--resume"]) == 0
    rows = [json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert len(list((tmp_path / "cache").glob("samples-*.npz"))) == 1  # built once, reused
    # the run's curves as a picture (eqdrive curve)
    from eqdrive_ros import cli

    assert cli.main(["curve", str(out), "-o", str(tmp_path / "curve.png")]) == 0
    import matplotlib.image

    img = matplotlib.image.imread(tmp_path / "curve.png")
    assert img.shape[1] > 800 and img[..., :3].std() > 0.05
    (tmp_path / "empty.csv").write_text("epoch,train_loss\n")
    assert cli.main(["curve", str(tmp_path / "empty.csv"), "-o", str(tmp_path / "x.png")]) == 2


def test_train_goal_decoder_and_reload(synthetic: Path, tmp_path: Path) -> None:
    """The trainer feeds the goal decoder its teacher future; the checkpoint reloads as one."""
    out = tmp_path / "goal"
    assert _train(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                   "--cache-dir", str(tmp_path / "cache"), "--epochs", "2", "--batch-size", "16",
                   "--val-fraction", "0.3", "--set", "goal_decoder=true"]) == 0
    rows = [json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["val_minFDE"]) and np.isfinite(r["train_loss"]) for r in rows)
    model, _ = load_checkpoint(out / "best.pt")
    assert model.cfg.goal_decoder and model.goal_decoder is not None and model.probability is None


def test_weight_average_is_scored_and_resumed(synthetic: Path, tmp_path: Path) -> None:
    """--ema-decay: best.pt holds the averaged weights, latest.pt the raw ones, and a
    resumed run continues the average exactly where a straight run would be."""
    def common(out: Path) -> list[str]:
        return ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                "--cache-dir", str(tmp_path / "cache"), "--batch-size", "16", "--val-fraction", "0.3",
                "--ema-decay", "0.9", "--patience", "0"]
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    assert _train(common(straight) + ["--epochs", "2"]) == 0
    assert _train(common(resumed) + ["--epochs", "1"]) == 0
    assert _train(common(resumed) + ["--epochs", "2", "--resume"]) == 0
    a = torch.load(straight / "train_state.pt", weights_only=False)
    b = torch.load(resumed / "train_state.pt", weights_only=False)
    assert a["ema_steps"] == b["ema_steps"] > 0
    assert all(torch.equal(a["ema"][k], b["ema"][k]) for k in a["ema"])
    best, _ = load_checkpoint(straight / "best.pt")
    latest, _ = load_checkpoint(straight / "latest.pt")
    assert any(not torch.equal(x, y) for x, y in zip(best.state_dict().values(), latest.state_dict().values()))
    assert _train(common(tmp_path / "bad") + ["--ema-decay", "1.5", "--epochs", "1"]) == 2


def test_training_on_every_scene_ships_the_final_weights(synthetic: Path, tmp_path: Path) -> None:
    """--val-fraction 0 (the shipped model, once cross-validation chose the recipe): every
    scene trains, nothing validates, and best.pt is the weight average after the last epoch."""
    out = tmp_path / "all"
    assert _train(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                   "--cache-dir", str(tmp_path / "cache"), "--batch-size", "16", "--val-fraction", "0",
                   "--ema-decay", "0.9", "--epochs", "2"]) == 0
    rows = [json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and not any(k.startswith("val_") for r in rows for k in r)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["val_scenes"] == 0 and summary["train_samples"] > 0 and summary["best"]["epoch"] == 2
    best, extra = load_checkpoint(out / "best.pt")
    state = torch.load(out / "train_state.pt", weights_only=False)
    assert extra["epoch"] == 2
    from eqdrive_ros import cli  # its curve: the loss alone
    assert cli.main(["curve", str(out), "-o", str(tmp_path / "all.png")]) == 0
    assert (tmp_path / "all.png").read_bytes()[:4] == b"\x89PNG"
    assert all(torch.equal(v, state["ema"][k]) for k, v in best.state_dict().items())


def test_training_is_deterministic(synthetic: Path, tmp_path: Path) -> None:
    losses = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert _train(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                       "--epochs", "1", "--batch-size", "16", "--seed", "7"]) == 0
        losses.append(json.loads((out / "log.jsonl").read_text().splitlines()[0]))
    assert losses[0]["train_loss"] == losses[1]["train_loss"]
    assert losses[0]["val_minFDE"] == losses[1]["val_minFDE"]


def test_bad_settings_are_clear_errors(synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["--set", "hidden=-3", "--summary"]) == 2
    assert "hidden" in capsys.readouterr().err
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("epochz: 3\n")
    assert train_cli.main(["--config", str(cfg)]) == 2
    assert "unknown setting" in capsys.readouterr().err
    assert train_cli.main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_split_is_deterministic_by_scene_id() -> None:
    ids = [str(i) for i in range(2000)]
    val = [is_validation_scene(i, 0.15) for i in ids]
    assert val == [is_validation_scene(i, 0.15) for i in ids]
    assert 0.12 < np.mean(val) < 0.18


def test_torchrun_two_processes(synthetic: Path, tmp_path: Path) -> None:
    """DistributedDataParallel with gloo on CPU: a 2-process run trains and checkpoints."""
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "eqdrive_ros.train", "--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"),
           "--out", str(out), "--epochs", "2", "--batch-size", "8", "--workers", "1", "--threads", "1",
           "--no-progress", "--split", "scene"] + TINY
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # never leave hung workers behind
        _, stderr = proc.communicate()
        pytest.fail(f"torchrun did not finish in 180 s: {stderr[-3000:]}")
    assert proc.returncode == 0, stderr[-3000:]
    rows = [json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    assert (out / "best.pt").exists()


@pytest.mark.parametrize("goal_decoder", [False, True])
def test_overfits_8_real_scenes(shared_data: Path, tmp_path: Path, goal_decoder: bool) -> None:
    """The paper-config model (and its goal-decoder variant) drives its loss down on 8 real AV1 scenes."""
    sources = list_scene_sources(shared_data / "argoverse1" / "forecasting", limit=8)
    samples = build_samples(sources, shared_data / "argoverse1" / "hd_map", SceneConfig(), workers=1, progress=False)
    torch.manual_seed(0)
    cfg = EqDriveConfig(dropout=0.0, goal_decoder=goal_decoder)
    model = EqDrive(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    x = model_inputs(samples.batch)
    losses = []
    for _ in range(120):
        out = model(x.agents, x.agent_mask, x.lanes, x.lane_mask, focal_future=x.future[:, 0])
        parts = eqdrive_loss(out, x.future, x.future_mask, cfg.beta, cfg=cfg)
        opt.zero_grad()
        parts.total.backward()
        opt.step()
        losses.append((float(parts.total.detach()), float(parts.reg.detach())))
    # in 120 steps the trajectory term must drop below 45 % of the first loss and the total
    # (with the CE) below 60 %; without learning both stay near 100 %. The lane decoder
    # starts as lane following (a low first loss); the goal decoder's terms include the
    # proposal CE over ~300 goals. The end is the mean of the last 10 steps: one step's loss
    # jumps by 30 % (0.74 at step 90, 0.98 at step 119 on one CPU), and where it levels off
    # depends on the CPU: the lane decoder's trajectory term ended below 35 % on one machine,
    # 38 % on another (an AMD EPYC; the earlier bound of 35 % failed there).
    reg_ratio, total_ratio = 0.45, 0.6
    end_total, end_reg = np.mean(losses[-10:], axis=0)
    assert end_reg < reg_ratio * losses[0][1], losses[::30]
    assert end_total < total_ratio * losses[0][0], losses[::30]


def test_mlp_baseline_trains_and_is_scored(synthetic: Path, tmp_path: Path) -> None:
    from eqdrive_ros import evaluate as eval_cli

    out = tmp_path / "mlp"
    assert _train(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                   "--epochs", "3", "--mlp-baseline"]) == 0
    ckpt = out / "mlp_baseline.pt"
    assert ckpt.exists()
    report = tmp_path / "r.json"
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--no-model",
                          "--mlp", str(ckpt), "--json", str(report), "--workers", "1", "--no-progress"]) == 0
    r = json.loads(report.read_text())
    assert set(r) >= {"scenes", "constant_velocity", "lane_following", "mlp"}
    assert np.isfinite(r["mlp"]["minFDE"])


def test_training_focals_with_a_short_past() -> None:
    """``train_min_past_steps`` admits tracks that appeared during the observation (as the
    node sees them) with a full future; the AGENT stays the one flagged focal."""
    from eqdrive_ros.core.lane_map import LaneMap
    from eqdrive_ros.data.records import Centerline, Scene
    from eqdrive_ros.core.scene_builder import SceneBuilder
    from eqdrive_ros.training.samples import scene_samples

    steps = np.arange(50, dtype=np.float64)
    xy = np.stack([np.stack([steps, np.full_like(steps, y)], -1) for y in (0.0, 3.0, -3.0, 6.0)]) + 4000.0
    valid = np.ones(xy.shape[:2], dtype=bool)
    valid[1, :12] = False  # appeared 8 steps before t0, full future
    valid[2, :18] = False  # 2 past steps, full future
    valid[3, :15] = False
    valid[3, 45:] = False  # leaves before the endpoint: never a training focal
    xy[~valid] = np.nan
    scene = Scene("s", "MIA", steps * 0.1, ["agent", "late", "new", "leaves"], ["AGENT", "OTHERS", "OTHERS", "OTHERS"],
                  xy, valid, num_observed=20, focal_index=0)
    lanes = LaneMap([Centerline("road", np.array([[-100.0, 0.0], [300.0, 0.0]]) + 4000.0)])
    counts = {}
    for min_past in (20, 8, 2):
        batch, is_focal = scene_samples(scene, SceneBuilder(SceneConfig(train_min_past_steps=min_past)), lanes)
        counts[min_past] = batch.focal_ids
        assert is_focal.tolist() == [fid == "agent" for fid in batch.focal_ids]
        assert np.isfinite(batch.agents).all()  # masked steps are zero, never NaN
    assert counts == {20: ["agent"], 8: ["agent", "late"], 2: ["agent", "late", "new"]}


def test_min_past_steps_is_validated(capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["--min-past-steps", "1", "--summary"]) == 2
    assert "min_past_steps" in capsys.readouterr().err


def test_time_shifted_training_windows() -> None:
    """``train_t0_shifts``: each scene also gives windows ending S steps before its t0, the
    steps before the scene masked, their futures the S-step earlier ones; never focal."""
    from eqdrive_ros.core.lane_map import LaneMap
    from eqdrive_ros.core.scene_builder import SceneBuilder, window_from_scene
    from eqdrive_ros.data.records import Centerline, Scene
    from eqdrive_ros.training.samples import scene_samples

    steps = np.arange(50, dtype=np.float64)
    xy = np.stack([np.stack([steps * s, np.full_like(steps, y)], -1) for s, y in ((1.0, 0.0), (0.5, 3.0))]) + 4000.0
    valid = np.ones(xy.shape[:2], dtype=bool)
    valid[1, :3] = False  # missing from the scene's first 3 steps
    xy[~valid] = np.nan
    scene = Scene("s", "MIA", steps * 0.1, ["agent", "other"], ["AGENT", "OTHERS"], xy, valid,
                  num_observed=20, focal_index=0)
    lanes = LaneMap([Centerline("road", np.array([[-100.0, 0.0], [300.0, 0.0]]) + 4000.0)])
    cfg = SceneConfig(train_t0_shifts=(5, 15))
    w = window_from_scene(scene, cfg, 5)
    assert w.valid[0].tolist() == [False] * 5 + [True] * 15 and np.isnan(w.xy[0, :5]).all()
    np.testing.assert_array_equal(w.future[0], xy[0, 15:45])
    batch, is_focal = scene_samples(scene, SceneBuilder(cfg), lanes)
    # t0 19, shift 5 (scene steps 0..14) and shift 15 (steps 0..4): the agent only,
    # "other" lacks 3 of the scene's steps in each
    assert batch.focal_ids == ["agent", "agent", "agent"]
    assert is_focal.tolist() == [True, False, False]
    np.testing.assert_allclose(batch.origin[:, 0], [4019.0, 4014.0, 4004.0])
    np.testing.assert_allclose(batch.future[1, 0, -1] + batch.origin[1], xy[0, 44], atol=1e-4)
    assert batch.agent_mask[1, 0].sum() == 15 and batch.agent_mask[2, 0].sum() == 5
    assert np.isfinite(batch.agents).all()
    with pytest.raises(ValueError, match="train_t0_shifts"):
        SceneConfig(train_t0_shifts=(19,))
    assert SceneConfig(train_t0_shifts=[5]) == SceneConfig(train_t0_shifts=(5,))  # lists from YAML / asdict


def test_the_shipped_recipe_and_t0_shift_zero() -> None:
    """config/train_av1.yaml is the shipped model's recipe (time-shifted windows, 12 epochs);
    ``--t0-shift 0`` trains without them (the short-history model's recipe), others replace them."""
    config = Path(__file__).resolve().parents[1] / "config" / "train_av1.yaml"
    parse = train_cli.build_parser().parse_args
    _, cfg = train_cli.resolve_settings(parse(["--config", str(config)]))
    assert cfg.t0_shifts == [5] and cfg.epochs == 12
    _, cfg = train_cli.resolve_settings(parse(["--config", str(config), "--t0-shift", "0", "--epochs", "20",
                                               "--min-past-steps", "2"]))
    assert cfg.t0_shifts == [] and cfg.epochs == 20 and cfg.min_past_steps == 2
    _, cfg = train_cli.resolve_settings(parse(["--config", str(config), "--t0-shift", "3", "--t0-shift", "7"]))
    assert cfg.t0_shifts == [3, 7]
