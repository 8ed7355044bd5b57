"""Miss attribution (evaluation/attribution.py): speeds, distances to the candidates, and
the goal decoder's proposal recall and heatmap mass, on hand cases and real forward passes."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.evaluation.attribution import (candidate_recall, distance_to_polylines, focal_speed, goal_recall,
                                                speed_band, speed_band_names)
from eqdrive_ros.evaluation.evaluator import evaluate
from eqdrive_ros.inference import Forecaster
from eqdrive_ros.model.frame import to_frame

from test_model_symmetry import make_model, random_scene


def _batch(agents: np.ndarray, mask: np.ndarray, lanes: np.ndarray, lane_mask: np.ndarray,
           future: np.ndarray) -> SceneBatch:
    b, a = agents.shape[:2]
    return SceneBatch(focal_ids=[f"f{i}" for i in range(b)], origin=np.zeros((b, 2)),
                      agent_index=np.zeros((b, a), np.int64), agents=agents.astype(np.float32), agent_mask=mask,
                      lanes=lanes.astype(np.float32), lane_mask=lane_mask, future=future.astype(np.float32),
                      future_mask=np.ones(future.shape[:3], bool))


def test_focal_speed_and_bands() -> None:
    t = np.arange(20, dtype=np.float64)
    agents = np.zeros((3, 1, 20, 2))
    agents[0, 0, :, 0] = 0.8 * t  # 8 m/s
    agents[1, 0, :, 1] = 0.05 * t  # 0.5 m/s
    agents[2, 0, :, 0] = 2.0 * t  # 20 m/s, but only two steps seen, 3 steps apart
    mask = np.ones((3, 1, 20), bool)
    mask[2, 0] = False
    mask[2, 0, [16, 19]] = True
    b = _batch(agents, mask, np.zeros((3, 1, 2, 2)), np.ones((3, 1), bool), np.zeros((3, 1, 30, 2)))
    assert focal_speed(b) == pytest.approx([8.0, 0.5, 20.0])
    assert speed_band(np.array([0.5, 1.0, 4.9, 8.0, 12.0, 20.0])).tolist() == [0, 1, 1, 2, 3, 4]
    assert speed_band_names() == ["0-1", "1-5", "5-10", "10-15", ">15"]


def test_distance_to_polylines_and_candidate_recall() -> None:
    lanes = np.zeros((2, 2, 3, 2))
    lanes[:, 0] = [[0, 0], [10, 0], [20, 0]]  # along x
    lanes[:, 1] = [[0, 5], [0, 15], [0, 25]]  # along y, from y = 5
    valid = np.array([[True, True], [False, True]])
    point = np.array([[15.0, 1.5], [15.0, 1.5]])
    d = distance_to_polylines(point, lanes, valid)
    assert d[0] == pytest.approx(1.5)  # onto the first segment's interior
    assert d[1] == pytest.approx(np.hypot(15.0, 3.5))  # the valid lane only, its end point
    future = np.zeros((2, 1, 30, 2))
    future[:, 0, -1] = point
    b = _batch(np.zeros((2, 1, 20, 2)), np.ones((2, 1, 20), bool), lanes, valid, future)
    assert candidate_recall(b)["candidate_recall"].tolist() == [1.0, 0.0]
    assert distance_to_polylines(point, lanes, np.zeros((2, 2), bool)).tolist() == [np.inf, np.inf]


def _goal_model():
    return make_model(torch.float32, goal_decoder=True, goal_select_refine=1, hidden=16, channels=16,
                      num_shared_layers=1, map_layers=1, node_hidden=32, prob_hidden=32, map_ffn=32,
                      relation_hidden=8, goal_hidden=32)


def test_goal_recall_finds_a_planted_endpoint() -> None:
    """Put the true endpoint exactly on one refined proposal: proposal recall 1 at a tiny
    radius, and the mass within it at least that proposal's own probability."""
    model = _goal_model()
    agents, mask, lanes, lane_mask = (x.float() if x.is_floating_point() else x for x in random_scene(B=3, seed=4))
    with torch.no_grad():
        out = model(agents, mask, lanes, lane_mask)
    goal, heading, s = out.goal, out.heading, model.cfg.scale
    prob = torch.softmax(goal.logits, -1)
    pick = prob.argmax(-1)  # [B] the likeliest proposal
    p_f = goal.pos[torch.arange(3), pick] * s  # [B, 2] metres in F
    c, sn = heading[:, 0:1], heading[:, 1:2]
    end = torch.cat([c * p_f[:, :1] - sn * p_f[:, 1:], sn * p_f[:, :1] + c * p_f[:, 1:]], -1)  # back to the input frame
    assert torch.allclose(to_frame(end.unsqueeze(1), heading)[:, 0], p_f, atol=1e-4)
    future = np.zeros((3, agents.shape[1], 30, 2), np.float32)
    future[:, 0, -1] = (end + agents[:, 0, -1]).numpy()
    batch = _batch(agents.numpy(), mask.numpy(), lanes.numpy(), lane_mask.numpy(), future)
    got = goal_recall(Forecaster(model), batch, radius_m=0.01)
    assert got["proposal_recall"].tolist() == [1.0, 1.0, 1.0]
    assert (got["goal_mass"] >= prob[torch.arange(3), pick].numpy() - 1e-6).all()
    wide = goal_recall(Forecaster(model), batch, radius_m=1e6)  # every valid proposal: all the mass
    assert wide["goal_mass"] == pytest.approx([1.0, 1.0, 1.0], abs=1e-5)
    # a model without a goal decoder has no proposals: NaN columns, not zeros
    plain = make_model(torch.float32, hidden=16, channels=16, num_shared_layers=1, map_layers=1, node_hidden=32,
                       prob_hidden=32, map_ffn=32, relation_hidden=8)
    assert np.isnan(goal_recall(Forecaster(plain), batch)["proposal_recall"]).all()


def test_evaluate_attribution_splits_every_miss() -> None:
    model = _goal_model()
    agents, mask, lanes, lane_mask = (x.float() if x.is_floating_point() else x for x in random_scene(B=6, seed=9))
    rng = np.random.default_rng(0)
    future = rng.normal(0, 8.0, size=(6, agents.shape[1], 30, 2)).astype(np.float32)
    batch = _batch(agents.numpy(), mask.numpy(), lanes.numpy(), lane_mask.numpy(), future)
    fc = Forecaster(model)

    def method(b: SceneBatch):
        f = fc.predict(b)
        return f.traj_centred, f.probs

    report = evaluate(batch, batch.focal_ids, ["x"] * 6, {"model": method},
                      {"model": lambda b: goal_recall(fc, b)})
    att = report.attribution()["model"]
    assert att["MR"] == pytest.approx(att["miss_no_candidate"] + att["miss_with_candidate"])
    assert att["miss_with_candidate"] == pytest.approx(att["miss_candidate_no_proposal"]
                                                       + att["miss_with_proposal"] - _miss_prop_no_cand(report))
    assert "Where the misses come from" in report.markdown()
    # empty speed bands (NaN MR) are written as null: standard JSON
    import json
    path = Path(tempfile.mkdtemp()) / "r.json"
    report.write_json(path)
    text = path.read_text()
    assert "NaN" not in text and json.loads(text)["statistics"]["mr_by_speed"]


def _miss_prop_no_cand(report) -> float:
    """Misses with a (grid) proposal near the truth but no candidate: counted in
    miss_with_proposal, not in miss_with_candidate."""
    v = report.per_scene["model"]
    cand = report.scene_columns["candidate_recall"] > 0.5
    return float(((v["MR"] > 0.5) & (v["proposal_recall"] > 0.5) & ~cand).mean())
