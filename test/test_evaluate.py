"""eqdrive-eval and eqdrive-plot: files, numbers, errors; real data when present."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from eqdrive_ros import evaluate as eval_cli
from eqdrive_ros import plot as plot_cli
from eqdrive_ros.data.synthetic import write_dataset
from eqdrive_ros.resources import default_model_path

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic_eval")
    write_dataset(root, num_scenes=12, seed=5, compress=True)
    return root


def test_eval_writes_json_and_per_scene_csv(synthetic: Path, tiny_model: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval.json"
    code = eval_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "navmap"),
                          "--model", str(tiny_model), "--json", str(out), "--workers", "1", "--no-progress"])
    assert code == 0
    table = capsys.readouterr().out
    assert "| model |" in table and "| lane_following |" in table
    report = json.loads(out.read_text())
    assert report["scenes"] == 12
    for method in ("model", "constant_velocity", "lane_following"):
        for key in ("minADE", "minFDE", "MR", "brier_minFDE", "minADE_indep", "minFDE_1s", "minFDE_2s"):
            assert np.isfinite(report[method][key]), (method, key)
    # On the synthetic junction, following the lanes must beat constant velocity clearly.
    assert report["lane_following"]["minFDE"] < 0.5 * report["constant_velocity"]["minFDE"]
    rows = list(csv.DictReader(open(out.with_suffix(".scenes.csv"))))
    assert len(rows) == 12
    mean = np.mean([float(r["model.minFDE"]) for r in rows])
    assert mean == pytest.approx(report["model"]["minFDE"], abs=1e-3)


def test_eval_errors_are_clear(synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_cli.main(["--data", str(tmp_path / "missing"), "--no-model"]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_text("garbage")
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.pt" in err and "Traceback" not in err
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--no-model", "--limit", "0"]) == 2


def test_plot_writes_png(synthetic: Path, tiny_model: Path, tmp_path: Path) -> None:
    png = tmp_path / "fig.png"
    assert plot_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"),
                          "--model", str(tiny_model), "--limit", "4", "-o", str(png)]) == 0
    data = png.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000


def test_shipped_model_beats_baselines_on_real_scenes(shared_data: Path, tmp_path: Path) -> None:
    model = default_model_path()
    if not model.exists():
        pytest.skip(f"no shipped model at {model}")
    out = tmp_path / "real.json"
    code = eval_cli.main(["--data", str(shared_data / "argoverse1" / "forecasting"),
                          "--map", str(shared_data / "argoverse1" / "hd_map"),
                          "--split", "val", "--limit", "400", "--json", str(out), "--no-progress"])
    assert code == 0
    r = json.loads(out.read_text())
    assert r["model"]["minFDE"] < 0.6 * r["constant_velocity"]["minFDE"]
    assert r["model"]["minFDE"] < r["lane_following"]["minFDE"]


def test_av2_scenarios_bring_their_lanes(shared_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "av2.json"
    code = eval_cli.main(["--data", str(shared_data / "argoverse2" / "forecasting"), "--no-model",
                          "--json", str(out), "--no-progress"])
    assert code == 0
    r = json.loads(out.read_text())
    assert r["scenes"] == 8  # the test-split scenario has no future and is skipped
    assert r["lane_following"]["minFDE"] < r["constant_velocity"]["minFDE"]


def test_eval_scores_the_tracks_that_just_appeared(tiny_model: Path, tmp_path: Path) -> None:
    """``--focals new``: every non-AGENT track seen at t0 with a full future and a short
    past is scored, one row each, named <scene>/<track>; the AGENTs are not among them."""
    from dataclasses import replace

    from eqdrive_ros.data.synthetic import make_scene, scene_csv, write_hd_map

    rng = np.random.default_rng(11)
    (tmp_path / "scenes").mkdir()
    write_hd_map(tmp_path / "hd_map")
    late = {}
    for i in range(4):
        tracks = [t for t in make_scene(rng, num_others=1) if t.object_type != "OTHERS"]
        agent = tracks[0]
        first = 8 + 3 * i  # observed from step `first` on: 20 - first past steps
        late[f"{i + 1}"] = f"late-{i}"
        tracks.append(replace(agent, track_id=f"late-{i}", object_type="OTHERS", steps=agent.steps[first:],
                              xy=agent.xy[first:] + 3.5))
        (tmp_path / "scenes" / f"{i + 1}.csv").write_text(scene_csv(tracks, rng))
    common = ["--data", str(tmp_path / "scenes"), "--map", str(tmp_path / "hd_map"), "--model", str(tiny_model),
              "--workers", "1", "--no-progress"]
    assert eval_cli.main(common + ["--focals", "new", "--json", str(tmp_path / "new.json")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "new.scenes.csv")))
    assert sorted(r["scene_id"] for r in rows) == sorted(f"{s}/{t}" for s, t in late.items())
    assert all(np.isfinite(float(r["model.minFDE"])) for r in rows)
    assert json.loads((tmp_path / "new.json").read_text())["scenes"] == 4
    assert eval_cli.main(common + ["--json", str(tmp_path / "agent.json")]) == 0
    rows = list(csv.DictReader(open(tmp_path / "agent.scenes.csv")))
    assert sorted(r["scene_id"] for r in rows) == sorted(late)
    # --short-history-model: the node's routing; every new track has a short past, so 'model'
    # is then the short-history checkpoint's forecast, and every AGENT (full past) the main one's
    import torch

    from eqdrive_ros.model.checkpoint import save_checkpoint
    from eqdrive_ros.model.config import EqDriveConfig
    from eqdrive_ros.model.eqdrive import EqDrive

    torch.manual_seed(7)
    other = tmp_path / "other.pt"
    save_checkpoint(other, EqDrive(EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1,
                                                 node_hidden=32, prob_hidden=32, map_ffn=32, relation_hidden=8)), {})
    routed = common + ["--short-history-model", str(other)]
    only_other = [a if a != str(tiny_model) else str(other) for a in common]
    for focals, alone in (("new", only_other), ("agent", common)):
        assert eval_cli.main(routed + ["--focals", focals, "--json", str(tmp_path / f"r_{focals}.json")]) == 0
        assert eval_cli.main(alone + ["--focals", focals, "--json", str(tmp_path / f"a_{focals}.json")]) == 0
        got, want = (json.loads((tmp_path / f"{k}_{focals}.json").read_text())["model"] for k in ("r", "a"))
        for metric in ("minADE", "minFDE", "MR"):
            assert got[metric] == pytest.approx(want[metric], abs=1e-4), (focals, metric)
    first = json.loads((tmp_path / "new.json").read_text())["model"]["minADE"]
    assert first != pytest.approx(json.loads((tmp_path / "r_new.json").read_text())["model"]["minADE"], abs=1e-4)


def test_eval_pairs_against_a_chosen_reference(synthetic: Path, tiny_model: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    common = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--model", str(tiny_model),
              "--workers", "1", "--no-progress"]
    out = tmp_path / "ref.json"
    assert eval_cli.main(common + ["--reference", "model", "--json", str(out)]) == 0
    stats = json.loads(out.read_text())["statistics"]
    assert stats["reference"] == "model" and "model" not in stats["paired"]
    rows = list(csv.DictReader(open(out.with_suffix(".scenes.csv"))))
    lf = np.array([float(r["lane_following.minFDE"]) for r in rows])
    model = np.array([float(r["model.minFDE"]) for r in rows])
    paired = stats["paired"]["lane_following"]["minFDE"]
    assert paired["diff"] == pytest.approx((lf - model).mean(), abs=1e-4)
    assert paired["se"] == pytest.approx((lf - model).std(ddof=1) / np.sqrt(len(rows)), rel=1e-3)
    capsys.readouterr()
    assert eval_cli.main(common + ["--reference", "nobody"]) == 2
    err = capsys.readouterr().err
    assert "nobody" in err and "lane_following" in err and "Traceback" not in err


def test_compare_pairs_two_per_scene_files(synthetic: Path, tiny_model: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """``eqdrive compare A B``: the paired figures of eqdrive-eval, from its per-scene files
    (a stored reference file instead of a retrained reference)."""
    import gzip

    from eqdrive_ros import cli
    from eqdrive_ros.evaluation.compare import Side, compare

    out = tmp_path / "e.json"
    assert eval_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--model",
                          str(tiny_model), "--json", str(out), "--workers", "1", "--no-progress"]) == 0
    paired = json.loads(out.read_text())["statistics"]["paired"]["model"]["minFDE"]
    per_scene = out.with_suffix(".scenes.csv")
    # the reference stored gzipped, its rows in another order
    lines = per_scene.read_text().splitlines()
    stored = tmp_path / "ref.scenes.csv.gz"
    stored.write_bytes(gzip.compress(("\n".join([lines[0], *reversed(lines[1:])]) + "\n").encode()))
    rows, scenes = compare(Side.parse(str(per_scene)), Side.parse(f"{stored}#mlp_lanes"))
    assert scenes == 12
    fde = next(r for r in rows if r.metric == "minFDE")
    assert fde.paired.diff.mean == pytest.approx(paired["diff"], abs=1e-5)
    assert fde.paired.diff.se == pytest.approx(paired["se"], rel=1e-4)
    assert fde.paired.relative == pytest.approx(paired["relative"], abs=1e-5)
    same, _ = compare(Side.parse(str(per_scene)), Side.parse(str(stored)))
    assert all(r.paired.diff.mean == pytest.approx(0.0, abs=1e-9) for r in same)
    capsys.readouterr()
    assert cli.main(["compare", str(per_scene), f"{stored}#mlp_lanes", "--metric", "MR"]) == 0
    text = capsys.readouterr().out
    assert "| MR |" in text and "| minFDE |" not in text and "12 scenes" in text
    # other scenes, a missing method, a missing file: one clear line each
    fewer = tmp_path / "fewer.scenes.csv"
    fewer.write_text("\n".join(lines[:6]) + "\n")
    assert cli.main(["compare", str(fewer), str(per_scene)]) == 2
    assert "5 in common" in capsys.readouterr().err
    assert cli.main(["compare", str(fewer), str(per_scene), "--intersect"]) == 0
    assert "5 scenes" in capsys.readouterr().out
    assert cli.main(["compare", f"{per_scene}#nobody", str(per_scene)]) == 2
    assert "mlp_lanes" in capsys.readouterr().err
    assert cli.main(["compare", str(tmp_path / "none.csv"), str(per_scene)]) == 2
    assert "no such file" in capsys.readouterr().err
    # a side of several files is their per-scene mean (two trainings of one recipe)
    from eqdrive_ros.evaluation.compare import parse_sides, read_scene_values

    mean, _ = compare(parse_sides(f"{per_scene}#model+{stored}#mlp_lanes"), Side.parse(str(per_scene)))
    model = read_scene_values(Side.parse(str(per_scene)), ["minFDE"])["minFDE"]
    lanes = read_scene_values(Side.parse(f"{per_scene}#mlp_lanes"), ["minFDE"])["minFDE"]
    fde = next(r for r in mean if r.metric == "minFDE")
    assert fde.a.mean == pytest.approx(float(np.mean((model + lanes) / 2)), abs=1e-9)
    assert fde.paired.diff.mean == pytest.approx(float(np.mean((lanes - model) / 2)), abs=1e-9)
    assert cli.main(["compare", f"{per_scene}+{stored}", str(per_scene)]) == 0
    assert "(the mean of 2)" in capsys.readouterr().out
    assert cli.main(["compare", f"{per_scene}+{fewer}", str(per_scene)]) == 2
    assert "in common with the others" in capsys.readouterr().err
    assert cli.main(["compare", f"{per_scene}+", str(per_scene)]) == 2
    assert "joined by '+'" in capsys.readouterr().err


def test_compare_into_a_closed_pipe_is_quiet() -> None:
    """``eqdrive compare ... | head``: the reader may leave first (here it never reads: the
    command's imports take far longer than ``true``); no BrokenPipeError traceback."""
    import subprocess
    import sys

    stored = Path(__file__).resolve().parents[1] / "models" / "cv" / "shipped_recipe.scenes.csv.gz"
    code = (f"import sys; from eqdrive_ros import cli; sys.exit(cli.main(['compare', '{stored}#model', "
            f"'{stored}#mlp_lanes']))")
    proc = subprocess.run(f"'{sys.executable}' -c \"{code}\" | true", shell=True, capture_output=True,
                          text=True, timeout=120)
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
