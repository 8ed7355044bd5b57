"""Cross-validation by place (training/cross_validation.py, eqdrive-train --folds,
eqdrive-eval --cv) and the statistics it reports (evaluation/statistics.py): folds that
never split a place, every scene scored once by the fold that left it out, paired SEs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eqdrive_ros import evaluate as eval_cli
from eqdrive_ros import train as train_cli
from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.evaluation.evaluator import out_of_fold
from eqdrive_ros.evaluation.statistics import mean_se, paired_difference, training_spread, with_training_noise
from eqdrive_ros.training.split import folds_of_cells, place_cell, place_folds
from train_helpers import TINY, synthetic_fixture

synthetic = synthetic_fixture(num_scenes=40, seed=11)
CELL_M = 12.0  # the generated scenes share one junction: small cells make several places of it


# --- folds ---------------------------------------------------------------------------

def test_place_folds_keep_cells_whole_and_balance_scenes() -> None:
    rng = np.random.default_rng(0)
    # 30 cells of very different sizes (as the real data: 26 cells, the largest a fifth)
    sizes = rng.integers(1, 60, size=30)
    xy = np.concatenate([np.tile([[500.0 * i + 10.0, 250.0]], (n, 1)) for i, n in enumerate(sizes)])
    xy += rng.uniform(0, 400, size=xy.shape)  # inside the cell
    cities = ["PIT"] * len(xy)
    fold, cells = place_folds(cities, xy, folds=5)
    keys = [place_cell(c, p) for c, p in zip(cities, xy)]
    for key in set(keys):  # a place is never split
        assert len({fold[i] for i in range(len(keys)) if keys[i] == key}) == 1
    counts = np.bincount(fold, minlength=5)
    assert counts.min() > 0 and counts.max() - counts.min() <= sizes.max()  # LPT bound
    assert counts.max() / counts.mean() < 1.1  # even, for cells this small
    # deterministic, and the stored assignment gives the same folds back
    assert np.array_equal(place_folds(cities, xy, folds=5)[0], fold)
    assert np.array_equal(folds_of_cells(cities, xy, cells), fold)
    assert folds_of_cells(["MIA"], xy[:1], cells).tolist() == [-1]  # a place no fold holds
    with pytest.raises(ValueError, match="at least 2"):
        place_folds(cities, xy, folds=1)


# --- statistics ----------------------------------------------------------------------

def test_mean_se_and_paired_difference() -> None:
    x = np.array([1.0, 2.0, 3.0, 6.0])
    s = mean_se(x)
    assert s.mean == pytest.approx(3.0) and s.se == pytest.approx(np.std(x, ddof=1) / 2.0) and s.n == 4
    rng = np.random.default_rng(1)
    hard = rng.gamma(2.0, 1.0, size=2000)  # the shared scene difficulty
    b = hard + rng.normal(0, 0.1, size=2000)
    a = 0.9 * hard + rng.normal(0, 0.1, size=2000)
    d = paired_difference(a, b)
    assert d.diff.mean == pytest.approx(a.mean() - b.mean())
    assert d.diff.se < 0.25 * np.hypot(mean_se(a).se, mean_se(b).se)  # pairing removes the shared spread
    assert d.relative == pytest.approx(a.mean() / b.mean() - 1.0)
    # the delta-method SE of the relative difference agrees with a bootstrap over scenes
    boot = []
    for _ in range(400):
        i = rng.integers(0, len(a), size=len(a))
        boot.append(a[i].mean() / b[i].mean() - 1.0)
    assert d.relative_se == pytest.approx(np.std(boot), rel=0.2)
    with pytest.raises(ValueError, match="same scenes"):
        paired_difference(a, b[:-1])
    # rows that are copies of each other (several tracks of one scene, at worst) carry the
    # information of one row: clustered by scene, the SEs are those of the scenes
    scene = np.repeat(np.arange(500), 4)
    copies = paired_difference(np.repeat(a[:500], 4), np.repeat(b[:500], 4), clusters=scene)
    one = paired_difference(a[:500], b[:500])
    assert copies.diff.mean == pytest.approx(one.diff.mean)
    assert copies.diff.se == pytest.approx(one.diff.se, rel=1e-9)
    assert copies.relative_se == pytest.approx(one.relative_se, rel=1e-9)
    assert mean_se(np.repeat(a[:500], 4), clusters=scene).se == pytest.approx(mean_se(a[:500]).se, rel=1e-9)
    assert paired_difference(np.repeat(a[:500], 4), np.repeat(b[:500], 4)).diff.se < 0.6 * one.diff.se


def test_training_noise_widens_the_paired_se_to_what_retraining_shows() -> None:
    """Several trainings of each recipe: the paired SE over scenes holds the models fixed;
    adding each side's spread over its trainings (sd² / trainings) gives the SE of the
    recipes' difference, which a simulation of many retrained experiments measures."""
    rng = np.random.default_rng(7)
    scenes, runs, experiments = 400, 3, 400
    hard = rng.gamma(2.0, 0.8, size=scenes)  # the scenes, fixed: the comparison is on them
    diffs, scene_var, noisy_var = [], [], []
    for _ in range(experiments):
        # a training moves every scene of its run together (0.03 m), plus its own per-scene noise
        a = [0.95 * hard + rng.normal(0, 0.03) + rng.normal(0, 0.05, scenes) for _ in range(runs)]
        b = [hard + rng.normal(0, 0.03) + rng.normal(0, 0.05, scenes) for _ in range(runs)]
        ma, mb = np.mean(a, axis=0), np.mean(b, axis=0)
        paired = paired_difference(ma, mb)
        var_a = training_spread([x.mean() for x in a]) ** 2 / runs
        var_b = training_spread([x.mean() for x in b]) ** 2 / runs
        noisy = with_training_noise(paired, float(ma.mean()), float(mb.mean()), var_a, var_b)
        assert noisy.diff.mean == paired.diff.mean and noisy.relative == paired.relative
        assert noisy.diff.se ** 2 == pytest.approx(paired.diff.se ** 2 + var_a + var_b)
        diffs.append(paired.diff.mean)
        scene_var.append(paired.diff.se ** 2)
        noisy_var.append(noisy.diff.se ** 2)
    # across retrained experiments the difference moves by what the widened SE says, and
    # by far more than the scenes' SE alone
    assert np.mean(noisy_var) == pytest.approx(np.var(diffs), rel=0.25)
    assert np.mean(scene_var) < 0.3 * np.var(diffs)
    # the relative SE by the delta method: Ma / Mb - 1 with var_a, var_b on the means
    p = paired_difference(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 4.0]))
    w = with_training_noise(p, 2.0, 8.0 / 3.0, 0.01, 0.04)
    assert w.relative_se ** 2 == pytest.approx(p.relative_se ** 2 + (0.01 + 0.75 ** 2 * 0.04) / (8.0 / 3.0) ** 2)
    assert training_spread([1.0]) != training_spread([1.0])  # NaN: one training has no spread
    assert training_spread([1.0, 3.0]) == pytest.approx(np.sqrt(2.0))


def test_out_of_fold_answers_each_row_with_its_fold() -> None:
    n = 7
    batch = SceneBatch(focal_ids=[str(i) for i in range(n)], origin=np.zeros((n, 2)),
                       agent_index=np.zeros((n, 1), np.int64), agents=np.arange(n, dtype=np.float32).reshape(n, 1, 1, 1)
                       .repeat(2, -1), agent_mask=np.ones((n, 1, 1), bool), lanes=np.zeros((n, 1, 2, 2), np.float32),
                       lane_mask=np.ones((n, 1), bool))
    fold = np.array([1, 0, 1, 2, 0, 2, 1])

    def method(k: int):
        return lambda b: (b.agents[:, 0, 0, 0] * 0 + k, b.agents[:, 0, 0, 0])

    got_fold, got_row = out_of_fold(fold, [method(k) for k in range(3)])(batch)
    assert got_fold.tolist() == fold.tolist()
    assert got_row.tolist() == list(range(n))  # scattered back into row order
    cols = out_of_fold(fold, [lambda b, k=k: {"k": np.full(len(b), k)} for k in range(3)])(batch)
    assert cols["k"].tolist() == fold.tolist()


# --- the commands --------------------------------------------------------------------

def _cv_train(synthetic: Path, out: Path, cache: Path, *extra: str) -> int:
    return train_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                           "--cache-dir", str(cache), "--folds", "2", "--cell-m", str(CELL_M), "--epochs", "1",
                           "--batch-size", "16", "--set", "goal_decoder=true", "--no-progress", "--workers", "1",
                           "--threads", "1", *TINY, *extra])


@pytest.fixture(scope="module")
def cv_run(synthetic: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cv") / "run"
    assert _cv_train(synthetic, out, out.parent / "cache") == 0
    return out


def test_cross_validation_trains_every_fold(cv_run: Path, synthetic: Path) -> None:
    desc = json.loads((cv_run / "cv.json").read_text())
    assert desc["folds"] == 2 and desc["cell_m"] == CELL_M and desc["train_config"]["patience"] == 0
    for k in range(2):
        d = cv_run / f"fold{k}"
        assert (d / "final.pt").exists() and (d / "mlp_lanes.pt").exists() and (d / "mlp_baseline.pt").exists()
        summary = json.loads((d / "fold.json").read_text())
        assert summary["val_scenes"] > 0
        # the machine it trained on (CPU training is deterministic on one machine only)
        assert summary["machine"]["logical_cpus"] >= 1 and summary["machine"]["torch"]
    from eqdrive_ros.training.cross_validation import fold_machines

    labels = fold_machines(cv_run)
    assert labels == [labels[0]] * 2 and "unknown" not in labels
    assert (cv_run / "cv_curve.csv").read_text().startswith("epoch,val_minADE,val_minFDE,val_MR")
    # a second call finds every fold done and trains nothing; other settings are refused
    before = (cv_run / "fold0" / "final.pt").stat().st_mtime_ns
    assert _cv_train(synthetic, cv_run, cv_run.parent / "cache", "--threads", "2") == 0  # runtime settings may change
    assert (cv_run / "fold0" / "final.pt").stat().st_mtime_ns == before
    assert _cv_train(synthetic, cv_run, cv_run.parent / "cache", "--lr", "0.01") == 2


def test_a_run_written_before_a_setting_existed_still_resumes(cv_run: Path, synthetic: Path, tmp_path: Path) -> None:
    """A cv.json without settings added since (here min_past_steps, t0_shifts) counts them
    at their defaults: the run continues, other values are still refused."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(cv_run, old)
    desc = json.loads((old / "cv.json").read_text())
    for key in ("min_past_steps", "t0_shifts"):
        del desc["train_config"][key]
    (old / "cv.json").write_text(json.dumps(desc))
    before = (old / "fold0" / "final.pt").stat().st_mtime_ns
    assert _cv_train(synthetic, old, cv_run.parent / "cache") == 0
    assert (old / "fold0" / "final.pt").stat().st_mtime_ns == before  # nothing retrained
    (old / "cv.json").write_text(json.dumps(desc))
    assert _cv_train(synthetic, old, cv_run.parent / "cache", "--min-past-steps", "2") == 2


def test_folds_in_parallel_jobs_train_the_same_models(cv_run: Path, synthetic: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """--jobs 2: two child processes, one fold each, give the models one process gives."""
    from eqdrive_ros.errors import UsageError
    from eqdrive_ros.training.fold_jobs import assign_folds, child_command, run_fold_jobs, strip_options

    assert assign_folds([0, 1, 2, 3, 4], 2) == [[0, 2, 4], [1, 3]]
    assert assign_folds([3], 4) == [[3]]
    assert strip_options(["--jobs", "2", "--fold=1", "--out", "o", "--threads", "1", "--fold", "3"]) == ["--out", "o"]
    cmd = child_command(["--folds", "5", "--jobs", "2", "--threads", "2"], [1, 3], 1)
    assert cmd[1:] == ["-m", "eqdrive_ros.train", "--folds", "5", "--fold", "1", "--fold", "3", "--threads", "1",
                       "--jobs", "1", "--no-progress"]  # --jobs 1 last: an abbreviated --job N cannot recurse
    out = tmp_path / "jobs"
    capsys.readouterr()
    assert _cv_train(synthetic, out, cv_run.parent / "cache", "--jobs", "2") == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["folds"]
    assert [s["fold"] for s in summaries] == [0, 1]
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["job0.log", "job1.log"]
    assert (out / "cv_curve.csv").exists()
    for k in range(2):
        mine = torch.load(out / f"fold{k}" / "final.pt", map_location="cpu", weights_only=False)["state_dict"]
        ref = torch.load(cv_run / f"fold{k}" / "final.pt", map_location="cpu", weights_only=False)["state_dict"]
        assert mine.keys() == ref.keys()
        for name in ref:
            torch.testing.assert_close(mine[name], ref[name], rtol=1e-5, atol=1e-6)
        assert (out / f"fold{k}" / "mlp_lanes.pt").exists()
    # a fold that is not one is refused before any child starts; a failing child is one
    # clear error naming its log
    assert _cv_train(synthetic, tmp_path / "bad", cv_run.parent / "cache", "--jobs", "2", "--fold", "7") == 2
    assert "--fold 7" in capsys.readouterr().err
    with pytest.raises(UsageError, match="job0.log") as err:
        run_fold_jobs(["--no-such-flag"], tmp_path / "failing", [0], jobs=1, threads=1, epochs=1, progress=False)
    assert "unrecognized arguments" in str(err.value)


def test_eval_cv_scores_each_scene_with_the_fold_that_left_it_out(cv_run: Path, synthetic: Path,
                                                                 tmp_path: Path) -> None:
    data = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--workers", "1",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert eval_cli.main(data + ["--cv", str(cv_run), "--json", str(tmp_path / "cv.json")]) == 0
    report = json.loads((tmp_path / "cv.json").read_text())
    assert report["scenes"] == 40
    stats = report["statistics"]
    assert stats["reference"] == "mlp_lanes"
    paired = stats["paired"]["model"]["minFDE"]
    assert paired["diff"] == pytest.approx(report["model"]["minFDE"] - report["mlp_lanes"]["minFDE"], abs=1e-9)
    assert np.isfinite(paired["se"]) and paired["se"] > 0
    att = stats["attribution"]["model"]
    assert att["MR"] == pytest.approx(att["miss_no_candidate"] + att["miss_with_candidate"])
    assert 0.0 <= att["proposal_recall"] <= 1.0 and 0.0 <= att["goal_mass"] <= 1.0
    rows = {r["scene_id"]: r for r in csv.DictReader(open(tmp_path / "cv.scenes.csv"))}
    assert {"candidate_recall", "speed_mps", "model.proposal_recall", "model.goal_mass"} <= set(next(iter(rows.values())))
    # fold 0's scenes, scored directly by fold 0's model, give the same per-scene numbers
    folds = json.loads((cv_run / "cv.json").read_text())["cells"]
    assert eval_cli.main(data + ["--model", str(cv_run / "fold0" / "final.pt"), "--csv", str(tmp_path / "f0.csv")]) == 0
    direct = {r["scene_id"]: r for r in csv.DictReader(open(tmp_path / "f0.csv"))}
    assert sorted(direct) == sorted(rows)
    from eqdrive_ros.data.directory import list_scene_sources
    from eqdrive_ros.training.samples import build_samples
    from eqdrive_ros.core.scene_builder import SceneConfig

    samples = build_samples(list_scene_sources(synthetic / "scenes"), synthetic / "hd_map", SceneConfig(), workers=1)
    fold_of_scene = folds_of_cells(samples.cities, samples.focal_origins(), folds, CELL_M)
    in_fold0 = [samples.scene_ids[i] for i in range(len(samples.scene_ids)) if fold_of_scene[i] == 0]
    assert 0 < len(in_fold0) < 40
    for sid in in_fold0:
        for key in ("model.minFDE", "model.MR", "model.proposal_recall"):
            assert float(rows[sid][key]) == pytest.approx(float(direct[sid][key]), abs=1e-5), (sid, key)
    # an inference setting changes the out-of-fold answer, and is recorded nowhere else
    assert eval_cli.main(data + ["--cv", str(cv_run), "--set", "goal_select_r=0", "--set", "goal_select_refine=2",
                                 "--json", str(tmp_path / "r0.json")]) == 0
    assert json.loads((tmp_path / "r0.json").read_text())["model"] != report["model"]


def test_eval_cv_scores_the_tracks_with_a_short_past_out_of_fold(cv_run: Path, synthetic: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """--cv --focals new: every non-AGENT track with a short past, answered by the fold
    model of its scene, rows named <scene>/<track>."""
    # the generated scenes plus, in each, a copy of the AGENT that appears at step 8
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    for src in sorted((synthetic / "scenes").iterdir()):
        lines = src.read_text().splitlines()
        agent = [line.split(",") for line in lines[1:] if line.split(",")[2] == "AGENT"]
        late = [f"{t},late-{src.stem},OTHERS,{x},{float(y) + 3.5!r},{c}" for t, _, _, x, y, c in agent[8:]]
        (scenes / src.name).write_text("\n".join(lines + late) + "\n")
    out = tmp_path / "new.json"
    code = eval_cli.main(["--cv", str(cv_run), "--data", str(scenes), "--map", str(synthetic / "hd_map"),
                          "--cache-dir", str(tmp_path / "cache"), "--focals", "new", "--json", str(out),
                          "--workers", "1", "--no-progress"])
    assert code == 0, capsys.readouterr().err
    report = json.loads(out.read_text())
    rows = list(csv.DictReader(open(out.with_suffix(".scenes.csv"))))
    assert report["rows"] == len(rows) > 0 and report["scenes"] <= len(rows)
    assert all("/" in r["scene_id"] for r in rows) and report["focals"].startswith("tracks with a short past")
    # each row is answered by its scene's fold model: the same as that model scoring it directly
    from eqdrive_ros.core.scene_builder import SceneConfig
    from eqdrive_ros.data.directory import list_scene_sources
    from eqdrive_ros.training.samples import build_samples

    samples = build_samples(list_scene_sources(scenes), synthetic / "hd_map", SceneConfig(), workers=1, progress=False)
    fold_of_scene = folds_of_cells(samples.cities, samples.focal_origins(),
                                   json.loads((cv_run / "cv.json").read_text())["cells"], CELL_M)
    fold_of = dict(zip(samples.scene_ids, fold_of_scene))
    checked = 0
    for k in range(2):
        direct_csv = tmp_path / f"direct{k}.csv"
        assert eval_cli.main(["--model", str(cv_run / f"fold{k}" / "final.pt"), "--data", str(scenes),
                              "--map", str(synthetic / "hd_map"), "--cache-dir", str(tmp_path / "cache"),
                              "--focals", "new", "--csv", str(direct_csv), "--workers", "1", "--no-progress"]) == 0
        direct = {r["scene_id"]: r for r in csv.DictReader(open(direct_csv))}
        assert sorted(direct) == sorted(r["scene_id"] for r in rows)
        for r in rows:
            if fold_of[r["scene_id"].split("/")[0]] == k:
                assert float(r["model.minFDE"]) == pytest.approx(float(direct[r["scene_id"]]["model.minFDE"]), abs=1e-5)
                checked += 1
    assert checked == len(rows) and {r["scene_id"].split("/")[1] for r in rows} >= {"late-1", "late-2"}


def test_cv_errors_are_clear(cv_run: Path, synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--workers", "1",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert eval_cli.main(data + ["--cv", str(tmp_path)]) == 2
    assert "not a cross-validation run" in capsys.readouterr().err
    assert eval_cli.main(data + ["--cv", str(cv_run), "--set", "hidden=8"]) == 2
    assert "cannot change after training" in capsys.readouterr().err
    assert eval_cli.main(data + ["--cv", str(cv_run), "--split", "val"]) == 2
    assert eval_cli.main(data + ["--cv", str(cv_run), "--set", "goal_select_r=2"]) == 2
    assert "goal_select_r" in capsys.readouterr().err
    assert train_cli.main(["--data", str(synthetic / "scenes"), "--fold", "1"]) == 2
    assert "--folds" in capsys.readouterr().err
    # one place only (the default 500 m cell around the junction): a fold would be empty
    assert train_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--folds", "2",
                           "--out", str(tmp_path / "one"), "--cache-dir", str(tmp_path / "cache"), "--epochs", "1",
                           "--no-progress", "--workers", "1", *TINY]) == 2
    assert "without scenes" in capsys.readouterr().err


def test_more_seeds_of_the_mlp_with_lanes_join_a_finished_run(cv_run: Path, synthetic: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """--mlp-lanes-seeds on a finished run: only the new seeds train (EqDrive and the
    baselines stay as they are), cv.json keeps every seed added, eqdrive-eval scores each as
    mlp_lanes_seed<S>, and eqdrive compare widens the SE by their spread."""
    import shutil

    from eqdrive_ros import cli

    run = tmp_path / "run"
    shutil.copytree(cv_run, run)
    cache = cv_run.parent / "cache"
    kept = {p: p.stat().st_mtime_ns for k in range(2) for p in (run / f"fold{k}").glob("*") if p.is_file()}
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:  # --threads holds for the baselines too, when no EqDrive trains in the call
        assert _cv_train(synthetic, run, cache, "--mlp-lanes-seeds", "3") == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert _cv_train(synthetic, run, cache, "--mlp-lanes-seeds", "4") == 0
    for path, mtime in kept.items():
        assert path.stat().st_mtime_ns == mtime, path  # nothing retrained, the folds' own records kept
    assert json.loads((run / "cv.json").read_text())["cross_validation"]["mlp_lanes_seeds"] == [3, 4]
    for k in range(2):
        seeded = torch.load(run / f"fold{k}" / "mlp_lanes.seed3.pt", map_location="cpu", weights_only=False)
        own = torch.load(run / f"fold{k}" / "mlp_lanes.pt", map_location="cpu", weights_only=False)
        assert (run / f"fold{k}" / "mlp_lanes.seed4.pt").exists()
        key = next(k for k, v in own["state_dict"].items() if v.dim() == 2)
        assert not torch.equal(seeded["state_dict"][key], own["state_dict"][key])  # another seed, another model
    # the run's own seed, a repeated one and a malformed list are clear errors
    assert _cv_train(synthetic, run, cache, "--mlp-lanes-seeds", "0") == 2
    assert "the run's own seed" in capsys.readouterr().err
    assert _cv_train(synthetic, run, cache, "--mlp-lanes-seeds", "5,5") == 2
    assert "repeats a seed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _cv_train(synthetic, run, cache, "--mlp-lanes-seeds", "one")
    assert "comma-separated list of integer seeds" in capsys.readouterr().err
    assert train_cli.main(["--data", str(synthetic / "scenes"), "--mlp-lanes-seeds", "1"]) == 2
    assert "--folds" in capsys.readouterr().err

    data = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--workers", "1",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert eval_cli.main(data + ["--cv", str(run), "--json", str(tmp_path / "e.json")]) == 0
    report = json.loads((tmp_path / "e.json").read_text())
    assert {"mlp_lanes", "mlp_lanes_seed3", "mlp_lanes_seed4"} <= set(report)
    assert "mlp_lanes_seed3" in report["statistics"]["paired"]
    scenes = tmp_path / "e.scenes.csv"
    rows = list(csv.DictReader(open(scenes)))
    assert any(r["mlp_lanes_seed3.minFDE"] != r["mlp_lanes.minFDE"] for r in rows)
    capsys.readouterr()
    assert cli.main(["compare", str(scenes), f"{scenes}#mlp_lanes+{scenes}#mlp_lanes_seed3+{scenes}#mlp_lanes_seed4",
                     "--metric", "minFDE"]) == 0
    text = capsys.readouterr().out
    three = [np.mean([float(r[f"{m}.minFDE"]) for r in rows]) for m in ("mlp_lanes", "mlp_lanes_seed3", "mlp_lanes_seed4")]
    assert three[1] == pytest.approx(report["mlp_lanes_seed3"]["minFDE"], abs=1e-4)
    assert "SE with training noise" in text and f"3: {three[0]:.3f} / {three[1]:.3f} / {three[2]:.3f}" in text


def test_two_runs_compared_paired_on_the_same_folds(cv_run: Path, synthetic: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A second recipe without baselines (--no-baselines: the paper's decoder here) is scored
    beside the first run's models and paired against the first run's MLP with lanes."""
    paper = tmp_path / "paper"
    assert _cv_train(synthetic, paper, tmp_path / "cache", "--no-baselines", "--set", "goal_decoder=false",
                     "--set", "lane_decoder=false") == 0
    assert not (paper / "fold0" / "mlp_lanes.pt").exists() and (paper / "fold1" / "final.pt").exists()
    data = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--workers", "1",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert eval_cli.main(data + ["--cv", str(cv_run), "--cv", str(paper), "--json", str(tmp_path / "both.json")]) == 0
    both = json.loads((tmp_path / "both.json").read_text())
    assert {"model", "model:paper", "mlp_lanes", "mlp"} <= set(both)
    assert "model:paper" in both["statistics"]["paired"] and both["statistics"]["reference"] == "mlp_lanes"
    assert "proposal_recall" not in both["statistics"]["attribution"]["model:paper"]  # no goal decoder
    # runs cut into other folds cannot be paired
    other = tmp_path / "other"
    assert train_cli.main(["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(other),
                           "--cache-dir", str(tmp_path / "cache"), "--folds", "3", "--cell-m", str(CELL_M),
                           "--epochs", "1", "--batch-size", "16", "--no-baselines", "--no-progress", "--workers", "1",
                           "--threads", "1", *TINY]) == 0
    assert eval_cli.main(data + ["--cv", str(cv_run), "--cv", str(other)]) == 2
    assert "other folds" in capsys.readouterr().err


def test_configure_writes_inference_settings_into_a_checkpoint(cv_run: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    from eqdrive_ros import cli
    from eqdrive_ros.model.checkpoint import load_checkpoint

    src = cv_run / "fold0" / "final.pt"
    out = tmp_path / "r.pt"
    assert cli.main(["configure", str(src), "--set", "goal_select_r=0.3", "--set", "goal_select_refine=2",
                     "-o", str(out)]) == 0
    model, extra = load_checkpoint(out)
    assert model.cfg.goal_select_r == 0.3 and model.cfg.goal_select_refine == 2
    assert extra["inference_settings_history"][-1]["to"] == {"goal_select_r": 0.3, "goal_select_refine": 2}
    original, _ = load_checkpoint(src)
    assert all(torch_equal(a, b) for a, b in zip(model.state_dict().values(), original.state_dict().values()))
    assert cli.main(["configure", str(src), "--set", "hidden=8", "-o", str(out)]) == 2
    assert "cannot change after training" in capsys.readouterr().err
    assert cli.main(["configure", str(tmp_path / "missing.pt"), "--set", "goal_select_r=1"]) == 2
    assert "not found" in capsys.readouterr().err


def test_configure_help_names_every_inference_setting(capsys: pytest.CaptureFixture[str]) -> None:
    from eqdrive_ros import cli
    from eqdrive_ros.model.config import INFERENCE_KEYS

    with pytest.raises(SystemExit):
        cli.main(["configure", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    legacy = {"goal_select_miss_cost_m"}  # kept for old checkpoints, not advertised
    assert [k for k in INFERENCE_KEYS if k not in legacy and k not in text] == []


def torch_equal(a, b) -> bool:  # type: ignore[no-untyped-def]
    import torch

    return bool(torch.equal(a, b))


def test_cv_ensemble_scores_each_fold_with_its_members(cv_run: Path, synthetic: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """--cv-ensemble: fold k's scenes are answered by the ensemble of every run's fold-k
    model (heatmaps averaged), the same answer as scoring those two checkpoints directly."""
    seed1 = tmp_path / "seed1"
    assert _cv_train(synthetic, seed1, tmp_path / "cache", "--no-baselines", "--seed", "1") == 0
    data = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--workers", "1",
            "--cache-dir", str(tmp_path / "cache"), "--no-progress"]
    assert eval_cli.main(data + ["--cv", str(cv_run), "--cv", str(seed1), "--cv-ensemble", "--ensemble-select",
                                 "heatmap", "--json", str(tmp_path / "ens.json")]) == 0
    report = json.loads((tmp_path / "ens.json").read_text())
    assert {"model", "model:seed1", "ensemble", "mlp_lanes"} <= set(report)
    assert "ensemble" in report["statistics"]["paired"]
    rows = {r["scene_id"]: r for r in csv.DictReader(open(tmp_path / "ens.scenes.csv"))}
    assert eval_cli.main(data + ["--model", str(cv_run / "fold0" / "final.pt"), "--model", str(seed1 / "fold0" / "final.pt"),
                                 "--ensemble-select", "heatmap", "--csv", str(tmp_path / "f0.csv")]) == 0
    direct = {r["scene_id"]: r for r in csv.DictReader(open(tmp_path / "f0.csv"))}
    folds = json.loads((cv_run / "cv.json").read_text())["cells"]
    from eqdrive_ros.core.scene_builder import SceneConfig
    from eqdrive_ros.data.directory import list_scene_sources
    from eqdrive_ros.training.samples import build_samples

    samples = build_samples(list_scene_sources(synthetic / "scenes"), synthetic / "hd_map", SceneConfig(), workers=1)
    fold_of_scene = folds_of_cells(samples.cities, samples.focal_origins(), folds, CELL_M)
    in_fold0 = [samples.scene_ids[i] for i in range(len(samples.scene_ids)) if fold_of_scene[i] == 0]
    assert in_fold0
    for sid in in_fold0:
        assert float(rows[sid]["ensemble.minFDE"]) == pytest.approx(float(direct[sid]["model.minFDE"]), abs=1e-5), sid
    assert any(float(rows[sid]["ensemble.minFDE"]) != pytest.approx(float(rows[sid]["model.minFDE"]), abs=1e-5)
               for sid in in_fold0)  # the second member changes answers
    assert eval_cli.main(data + ["--cv", str(cv_run), "--cv-ensemble"]) == 2
    assert "two or more --cv runs" in capsys.readouterr().err


def test_distillation_teaches_each_fold_with_the_teacher_run_s_fold_model(cv_run: Path, synthetic: Path,
                                                                         tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """--distill-from RUN --distill-weight W under --folds: fold k's student learns the
    heatmap of RUN's fold-k model (which never saw fold k either); the heatmaps are the
    teacher's training-time proposals (rows sum to 1, 0 where invalid), the weight changes
    what is learned, and bad combinations are clear errors."""
    from eqdrive_ros.core.scene_builder import SceneConfig
    from eqdrive_ros.data.directory import list_scene_sources
    from eqdrive_ros.errors import UsageError
    from eqdrive_ros.model.checkpoint import load_checkpoint
    from eqdrive_ros.training.distillation import resolve_teachers, teacher_heatmaps
    from eqdrive_ros.training.samples import build_samples

    assert resolve_teachers([cv_run], fold=1) == [cv_run / "fold1" / "final.pt"]
    assert resolve_teachers([cv_run / "fold0" / "final.pt"], fold=None) == [cv_run / "fold0" / "final.pt"]
    with pytest.raises(UsageError, match="teaches fold by fold"):
        resolve_teachers([cv_run], fold=None)
    with pytest.raises(UsageError, match="neither a checkpoint"):
        resolve_teachers([tmp_path / "nothing"], fold=0)

    samples = build_samples(list_scene_sources(synthetic / "scenes"), synthetic / "hd_map", SceneConfig(), workers=1)
    teacher, _ = load_checkpoint(cv_run / "fold0" / "final.pt")
    heat = teacher_heatmaps([cv_run / "fold0" / "final.pt"], samples, teacher.cfg, batch_size=7)
    assert heat.shape[0] == len(samples) and heat.dtype == np.float32
    np.testing.assert_allclose(heat.sum(-1), 1.0, atol=1e-4)
    assert (heat >= 0).all() and (heat == 0).any()  # invalid proposals (absent candidates) get nothing
    two = teacher_heatmaps([cv_run / "fold0" / "final.pt", cv_run / "fold1" / "final.pt"], samples, teacher.cfg)
    other = teacher_heatmaps([cv_run / "fold1" / "final.pt"], samples, teacher.cfg)
    np.testing.assert_allclose(two, (heat + other) / 2, atol=1e-5)  # teachers are averaged

    student = tmp_path / "student"
    assert _cv_train(synthetic, student, tmp_path / "cache", "--no-baselines", "--distill-from", str(cv_run),
                     "--distill-weight", "0.5") == 0
    desc = json.loads((student / "cv.json").read_text())
    assert desc["train_config"]["distill_from"] == [str(cv_run)] and desc["train_config"]["distill_weight"] == 0.5
    plain = tmp_path / "plain"
    assert _cv_train(synthetic, plain, tmp_path / "cache", "--no-baselines") == 0
    a, _ = load_checkpoint(student / "fold0" / "final.pt")
    b, _ = load_checkpoint(plain / "fold0" / "final.pt")
    moved = max(float((pa - pb).detach().abs().max()) for pa, pb in zip(a.parameters(), b.parameters()))
    assert moved > 1e-6  # the same seed and batches: only the target differs

    for extra, message in ((["--distill-weight", "0.5"], "distill_from"),
                           (["--distill-from", str(cv_run)], "distill_weight"),
                           (["--distill-from", str(cv_run), "--distill-weight", "1.5"], "distill_weight"),
                           (["--distill-from", str(cv_run), "--distill-weight", "0.5", "--mirror"], "mirror")):
        assert _cv_train(synthetic, tmp_path / "bad", tmp_path / "cache", "--no-baselines", *extra) == 2
        assert message in capsys.readouterr().err


@pytest.mark.parametrize(("name", "seeds"), [("shipped_recipe", ()),
                                             ("shipped_recipe_rerun", ("mlp_lanes_seed1", "mlp_lanes_seed2"))])
def test_the_stored_reference_holds_every_shared_scene_out_of_fold(shared_data: Path, name: str,
                                                                   seeds: tuple[str, ...]) -> None:
    """models/cv/<name>.scenes.csv.gz (eqdrive compare's references: the shipped recipe and
    a second run of it, whose MLP with lanes was trained with two more seeds): one row per
    shared scene, the shipped recipe and its baselines, every metric finite."""
    import gzip

    from eqdrive_ros.data.directory import list_scene_sources
    from eqdrive_ros.data.argoverse1 import av1_scene_id

    path = Path(__file__).resolve().parents[1] / "models" / "cv" / f"{name}.scenes.csv.gz"
    with gzip.open(path, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    ids = [r["scene_id"] for r in rows]
    scenes = {av1_scene_id(p) for p in list_scene_sources(shared_data / "argoverse1" / "forecasting", limit=None)}
    assert len(ids) == len(set(ids)) == len(scenes) and set(ids) == scenes
    for method in ("model", "mlp_lanes", "mlp", "lane_following", "constant_velocity", *seeds):
        fde = np.array([float(r[f"{method}.minFDE"]) for r in rows])
        mr = np.array([float(r[f"{method}.MR"]) for r in rows])
        assert np.isfinite(fde).all() and set(np.unique(mr)) <= {0.0, 1.0}
    model = np.mean([float(r["model.minFDE"]) for r in rows])
    for lanes_method in ("mlp_lanes", *seeds):
        lanes = np.mean([float(r[f"{lanes_method}.minFDE"]) for r in rows])
        assert 1.0 < model < lanes < 2.5  # the goal model ahead of the MLP with lanes, both plausible
    for seed in seeds:  # another training: other answers on some scenes
        assert any(r[f"{seed}.minFDE"] != r["mlp_lanes.minFDE"] for r in rows)


def test_make_cv_scores_with_the_shipped_selection() -> None:
    """The Makefile's SELECTION (what `make cv` scores the fold models with) is the goal
    selection written into the shipped checkpoint, setting for setting."""
    import re

    from eqdrive_ros.model import load_checkpoint
    from eqdrive_ros.overrides import parse_settings
    from eqdrive_ros.resources import default_model_path

    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    block = re.search(r"^SELECTION \?=((?:.*\\\n)*.*)$", makefile, re.M)
    assert block, "Makefile defines SELECTION"
    pairs = parse_settings(block.group(1).replace("\\\n", " ").split())  # as `--set` reads them
    cfg = load_checkpoint(default_model_path())[0].cfg
    for key, value in pairs.items():
        assert value == getattr(cfg, key), key
    for key in ("goal_select_r", "goal_cover_m", "goal_select_temperature", "goal_select_refine",
                "goal_select_moves", "goal_select_midpoints", "goal_select_centroid", "goal_reach_m"):
        assert key in pairs, key
