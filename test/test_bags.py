"""eqdrive-bag: conversion read back by the independent ``mcap`` reader + ``mcap_ros2``,
offline replay scored against eqdrive-eval (no train/serve skew), bad input, the CLI.

Always-run tests use scenes the project generates (``eqdrive synth``); the real-data
tests skip without ../shared/data. The DDS replay test is in test_bag_replay_dds.py.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from eqdrive_ros.bags.topics import CENTERLINES, CLOCK, SCENE_INFO, TRACKS
from eqdrive_ros.data.directory import list_scene_sources, read_scene
from eqdrive_ros.data.synthetic import write_dataset
from message_compare import messages_differ

BIN = Path(sys.prefix) / "bin"
REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000


def run(*args: str | Path, check: bool = True, cwd: Path | None = None) -> subprocess.CompletedProcess:
    exe, *rest = args
    proc = subprocess.run([str(BIN / str(exe)), *map(str, rest)], capture_output=True, text=True, timeout=600,
                          cwd=cwd)
    if check and proc.returncode != 0:
        raise AssertionError(f"{exe} {rest} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def mcap_messages(bag: Path) -> list[tuple[str, int, object, bytes]]:
    """(topic, log time, decoded message, raw) via the independent mcap + mcap_ros2 stack."""
    (path,) = bag.glob("*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(ch.topic, m.log_time, dec, m.data) for _, ch, m, dec in reader.iter_decoded_messages()]


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    write_dataset(root, 5, seed=11)
    return root


def test_convert_one_bag_per_scene_read_back_with_mcap(synth: Path, tmp_path: Path) -> None:
    run("eqdrive-bag", "convert", synth / "scenes", "-o", tmp_path / "bags", "--map", synth / "hd_map", "--no-progress")
    bags = sorted(p for p in (tmp_path / "bags").iterdir())
    assert [b.name for b in bags] == ["1", "2", "3", "4", "5"]
    assert not list((tmp_path / "bags").glob(".*")), "no partial folders left behind"
    scene = read_scene(synth / "scenes" / "2.csv")
    bag = tmp_path / "bags" / "2"

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 9
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    assert qos[CENTERLINES]["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert qos[TRACKS]["offered_qos_profiles"][0]["reliability"] == "reliable"
    assert qos[TRACKS]["type"] == "nav_msgs/msg/Odometry"

    with open(next(bag.glob("*.mcap")), "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}

    msgs = mcap_messages(bag)
    by_topic: dict[str, list] = {}
    for topic, log_time, dec, _ in msgs:
        by_topic.setdefault(topic, []).append((log_time, dec))
    first = min(t for _, t, _, _ in msgs)
    assert {topic for topic, t, _, _ in msgs if t == first} == {SCENE_INFO, CENTERLINES, CLOCK, TRACKS}
    start = by_topic[CLOCK][0][0]
    assert [t for t, _ in by_topic[CLOCK]] == [start + k * NS // 10 for k in range(scene.num_steps)]
    assert all(c.clock.sec * NS + c.clock.nanosec == t for t, c in by_topic[CLOCK])

    info = json.loads(by_topic[SCENE_INFO][0][1].data)
    assert info["focal_track_id"] == scene.track_ids[scene.focal_index]
    assert info["observation_end_ns"] == start + (scene.num_observed - 1) * NS // 10
    assert info["future_steps"] == 30 and info["city"] == "PIT"

    (_, lanes), = by_topic[CENTERLINES]
    assert lanes.markers[0].action == 3 and len(lanes.markers) > 1  # DELETEALL, then the lanes
    assert all(m.type == 4 and m.action == 0 and len(m.points) >= 2 for m in lanes.markers[1:])

    odo = by_topic[TRACKS]
    assert len(odo) == int(scene.valid.sum())
    for log_time, m in odo:
        i = scene.track_ids.index(m.child_frame_id)
        k = (log_time - start) // (NS // 10)
        assert m.header.stamp.sec * NS + m.header.stamp.nanosec == log_time
        assert m.header.frame_id == "map" and scene.valid[i, k]
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == tuple(scene.xy[i, k])
    # finite-difference speed of the focal agent in the body frame (REP 105)
    f = scene.focal_index
    focal = [(t, m) for t, m in odo if m.child_frame_id == scene.track_ids[f]]
    speed = np.hypot(*(scene.xy[f, 10] - scene.xy[f, 9])) / 0.1
    assert focal[10][1].twist.twist.linear.x == pytest.approx(speed)


def test_concat_bag_holds_every_scene_on_one_clock(synth: Path, tmp_path: Path) -> None:
    out = tmp_path / "all"
    run("eqdrive-bag", "convert", synth / "scenes", "-o", out, "--map", synth / "hd_map", "--concat", "--no-progress")
    msgs = mcap_messages(out)
    stamps = [t for _, t, _, _ in msgs]
    assert stamps == sorted(stamps)
    infos = [json.loads(d.data) for topic, _, d, _ in msgs if topic == SCENE_INFO]
    assert [i["scene_id"] for i in infos] == ["1", "2", "3", "4", "5"]
    assert all(b["start_ns"] > a["end_ns"] for a, b in zip(infos, infos[1:]))
    ids = {d.child_frame_id for topic, _, d, _ in msgs if topic == TRACKS}
    assert all(i.split("/", 1)[0] in {"1", "2", "3", "4", "5"} for i in ids)  # ids prefixed by scene
    assert sum(1 for topic, *_ in msgs if topic == CENTERLINES) == 5


def test_bad_input_is_named_and_nothing_half_written(synth: Path, tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "1.csv").write_text((synth / "scenes" / "1.csv").read_text())
    (scenes / "2.csv").write_text("TIMESTAMP,TRACK_ID\n1,2\n")  # wrong columns
    proc = run("eqdrive-bag", "convert", scenes, "-o", tmp_path / "out", "--map", synth / "hd_map",
               "--no-progress", check=False)
    assert proc.returncode == 1
    assert "2.csv" in proc.stderr and "Traceback" not in proc.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["1"]

    (scenes / "1.csv").unlink()
    proc = run("eqdrive-bag", "convert", scenes, "-o", tmp_path / "cat", "--concat", "--no-progress", check=False)
    assert proc.returncode == 2 and "no scene could be read" in proc.stderr
    assert not (tmp_path / "cat").exists() and not list(tmp_path.glob(".cat*"))

    proc = run("eqdrive-bag", "convert", synth / "scenes", "-o", tmp_path / "out" / "1", "--concat", check=False)
    assert proc.returncode == 2 and "exists already" in proc.stderr

    proc = run("eqdrive-bag", "convert", tmp_path / "nowhere", "-o", tmp_path / "x", check=False)
    assert proc.returncode == 2 and "nowhere" in proc.stderr and "Traceback" not in proc.stderr


def _eval_per_scene(scenes: Path, map_dir: Path, tmp: Path) -> dict[str, dict[str, float]]:
    run("eqdrive-eval", "--data", scenes, "--map", map_dir, "--csv", tmp / "eval.csv", "--no-progress")
    with open(tmp / "eval.csv") as f:
        rows = list(csv.DictReader(f))
    return {r["scene_id"]: {k.split(".", 1)[1]: float(v) for k, v in r.items() if k.startswith("model.")} for r in rows}


def _replay_per_scene(bag: Path, tmp: Path, *extra: str) -> dict[str, dict[str, float]]:
    rec = tmp / f"rec{len(list(tmp.glob('rec*')))}"
    run("eqdrive-bag", "replay", bag, "--offline", "--record", rec, "--no-progress", *extra)
    run("eqdrive-bag", "score", rec, "--input", bag, "--csv", tmp / "score.csv", "--json", tmp / "score.json")
    with open(tmp / "score.csv") as f:
        rows = list(csv.DictReader(f))
    return {r["scene_id"]: {k.split(".", 1)[1]: float(v) for k, v in r.items() if "." in k} for r in rows}


def _assert_same_scores(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for sid in a:
        for metric in ("minADE", "minFDE", "MR", "brier_minFDE", "minFDE_1s"):
            assert a[sid][metric] == pytest.approx(b[sid][metric], abs=1e-5), (sid, metric)  # CSVs hold 6 decimals


def test_offline_replay_scores_equal_eqdrive_eval(synth: Path, tmp_path: Path) -> None:
    """The node path (bag -> buffers -> PredictorCore -> MarkerArray -> scorer) and the
    direct path (CSV -> SceneBuilder -> model -> metrics) give the same numbers."""
    bag = tmp_path / "all"
    run("eqdrive-bag", "convert", synth / "scenes", "-o", bag, "--map", synth / "hd_map", "--concat", "--no-progress")
    direct = _eval_per_scene(synth / "scenes", synth / "hd_map", tmp_path)
    every_tick = _replay_per_scene(bag, tmp_path)
    _assert_same_scores(every_tick, direct)
    scored_only = _replay_per_scene(bag, tmp_path, "--ticks", "scored")
    _assert_same_scores(scored_only, every_tick)
    summary = json.loads((tmp_path / "score.json").read_text())
    assert summary["scenes"] == 5 and summary["not_scored"] == []
    # one JSON shape for every scoring command: {"scenes": N, "model": {...}, ...}
    run("eqdrive-eval", "--data", synth / "scenes", "--map", synth / "hd_map", "--json", tmp_path / "eval.json",
        "--no-progress")
    direct_summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["scenes"] == direct_summary["scenes"]
    assert summary["model"]["minFDE"] == pytest.approx(direct_summary["model"]["minFDE"], abs=1e-5)
    # eqdrive-eval reads the bag itself too (scenes + the lanes it carries): every method equal
    run("eqdrive-eval", "--data", bag, "--json", tmp_path / "from_bag.json", "--no-progress")
    from_bag = json.loads((tmp_path / "from_bag.json").read_text())
    assert sorted(from_bag) == sorted(direct_summary)
    for method in ("model", "constant_velocity", "lane_following"):
        for metric in ("minADE", "minFDE", "MR", "brier_minFDE"):
            assert from_bag[method][metric] == pytest.approx(direct_summary[method][metric], abs=1e-5), (method, metric)


def test_offline_replay_equals_eval_on_real_av1(shared_data: Path, tmp_path: Path) -> None:
    scenes = tmp_path / "av1"
    scenes.mkdir()
    for src in list_scene_sources(shared_data / "argoverse1" / "forecasting", limit=25):
        (scenes / src.name).write_bytes(src.read_bytes())
    map_dir = shared_data / "argoverse1" / "hd_map"
    bag = tmp_path / "av1.bag"
    run("eqdrive-bag", "convert", scenes, "-o", bag, "--map", map_dir, "--concat", "--no-progress")
    _assert_same_scores(_replay_per_scene(bag, tmp_path, "--ticks", "scored"), _eval_per_scene(scenes, map_dir, tmp_path))


def test_argoverse2_scenarios_convert_with_their_own_map(shared_data: Path, tmp_path: Path) -> None:
    sources = list_scene_sources(shared_data / "argoverse2", limit=2)
    run("eqdrive-bag", "convert", *sources, "-o", tmp_path / "av2", "--no-progress")
    scene = read_scene(sources[0])
    bag = tmp_path / "av2" / next(p.name for p in (tmp_path / "av2").iterdir() if p.name.startswith(scene.scene_id[:8]))
    msgs = mcap_messages(bag)
    (lanes,) = [d for topic, _, d, _ in msgs if topic == CENTERLINES]
    assert len(lanes.markers) - 1 == len(scene.lanes)
    assert sum(1 for topic, *_ in msgs if topic == TRACKS) == int(scene.valid.sum())
    info = json.loads(next(d.data for topic, _, d, _ in msgs if topic == SCENE_INFO))
    assert info["dataset"] == "argoverse2" and info["future_steps"] == scene.num_steps - scene.num_observed
    run("eqdrive-bag", "replay", bag, "--offline", "--ticks", "scored", "--record", tmp_path / "rec", "--no-progress")
    report = run("eqdrive-bag", "score", tmp_path / "rec", "--input", bag).stdout
    assert "Scenes: 1" in report


def _remake_sample_bag(out: Path, env: dict[str, str] | None = None) -> list[tuple[str, int, object, bytes]]:
    """Remake bags/sample by its recipe (the Makefile's seed and scene count) under ``out``."""
    makefile = (REPO / "Makefile").read_text()
    seed = int(makefile.split("SAMPLE_SEED := ")[1].split()[0])
    count = int(makefile.split("SAMPLE_SCENES := ")[1].split()[0])
    script = (f"from eqdrive_ros.data.synthetic import write_dataset; from pathlib import Path; "
              f"write_dataset(Path('build/sample-data'), {count}, seed={seed})")
    out.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-c", script], cwd=out, env=env, check=True, timeout=300)
    proc = subprocess.run([str(BIN / "eqdrive-bag"), "convert", "build/sample-data/scenes", "-o", "sample", "--map",
                           "build/sample-data/hd_map", "--concat", "--no-progress"],  # the paths of `make sample-bag`
                          cwd=out, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return mcap_messages(out / "sample")


def _assert_same_bag(fresh: list, shipped: list, ignore_source: bool = False) -> None:
    """Every message equal, decoded (floats to 1e-9); ``ignore_source``: the scene infos'
    source path may differ (a bag remade from files in another folder)."""
    assert len(shipped) > 1000 and len(fresh) == len(shipped)
    for (t1, s1, d1, _), (t2, s2, d2, _) in zip(fresh, shipped):
        assert (t1, s1) == (t2, s2)
        if ignore_source and t1 == SCENE_INFO:
            a, b = json.loads(d1.data), json.loads(d2.data)
            a.pop("source"), b.pop("source")
            assert a == b
            continue
        diff = messages_differ(d1, d2, t1)
        assert diff is None, diff


def test_sample_bag_is_what_its_recipe_makes(tmp_path: Path) -> None:
    """bags/README.md says how bags/sample was made; remake it and compare every message,
    decoded (floats to 1e-9: sin/cos/arctan2 differ in the last bits between CPUs)."""
    _assert_same_bag(_remake_sample_bag(tmp_path), mcap_messages(REPO / "bags" / "sample"))


def test_sample_bag_recipe_holds_on_another_simd_level(tmp_path: Path) -> None:
    """What another CPU would compute: numpy limited to a lower SIMD dispatch level
    (``NPY_DISABLE_CPU_FEATURES``) gives other last bits for arctan2 on AVX-512 machines;
    the remade bag must still match the committed one within tolerance."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    top = [f for f in ("X86_V4", "AVX512_SKX", "ASIMDHP") if f in __cpu_dispatch__ and __cpu_features__.get(f)]
    if not top:
        pytest.skip("this CPU dispatches no SIMD level that can be switched off (needs AVX-512 or ASIMDHP)")
    import os

    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=top[0])
    _assert_same_bag(_remake_sample_bag(tmp_path, env), mcap_messages(REPO / "bags" / "sample"))


def test_offline_replay_is_deterministic_and_plots(tmp_path: Path) -> None:
    rec, again = tmp_path / "rec", tmp_path / "again"
    for out in (rec, again):
        run("eqdrive-bag", "replay", REPO / "bags" / "sample", "--offline", "--ticks", "scored", "--record", out,
            "--no-progress")
    first = [(t, s, raw) for t, s, _, raw in mcap_messages(rec)]
    assert len(first) == 9 and first == [(t, s, raw) for t, s, _, raw in mcap_messages(again)]
    run("eqdrive-bag", "plot", rec, "--input", REPO / "bags" / "sample", "-o", tmp_path / "f.png", "--limit", "4")
    import matplotlib.image

    img = matplotlib.image.imread(tmp_path / "f.png")
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert img[..., :3].std() > 0.05  # not a blank canvas
    proc = run("eqdrive-bag", "plot", rec, "--input", REPO / "bags" / "sample", "-o", tmp_path / "g.png",
               "--scene", "no-such-scene", check=False)
    assert proc.returncode == 2 and "no-such-scene" in proc.stderr


def test_offline_replay_runs_without_the_cycle_budget(tmp_path: Path) -> None:
    """The node's cycle_budget_ms (on by default) has no deadline to keep offline: a replay
    with a budget no cycle could meet still predicts every agent by the model, byte for byte
    as with the budget off (else the demo bag's scenes with more than MIN_BUDGET_AGENTS
    agents at t0 would answer the rest with 'prev'/'cv' forecasts)."""
    from eqdrive_ros.client import decode_predictions
    from eqdrive_ros.core.params import NODE_NAME
    from eqdrive_ros.core.predictor_core import MIN_BUDGET_AGENTS

    records = {}
    for name, budget in (("tight", 0.001), ("off", 0.0)):
        params = tmp_path / f"{name}.yaml"
        params.write_text(yaml.safe_dump({NODE_NAME: {"ros__parameters": {"cycle_budget_ms": budget}}}))
        proc = run("eqdrive-bag", "replay", DEMO_BAG, "--offline", "--ticks", "scored", "--params-file", params,
                   "--record", tmp_path / name, "--no-progress")
        assert "more agents than" not in proc.stdout
        records[name] = [raw for topic, _, _, raw in mcap_messages(tmp_path / name)]
    preds = [decode_predictions(raw) for raw in records["tight"]]
    assert max(len(p.track_ids) for p in preds) > MIN_BUDGET_AGENTS  # a budget would have capped these
    assert all(kind == "model" for p in preds for kind in p.kinds)
    assert records["tight"] == records["off"]


def test_cli_help_and_user_errors(tmp_path: Path) -> None:
    out = run("eqdrive-bag", "--help").stdout
    assert all(cmd in out for cmd in ("convert", "replay", "score", "plot"))
    assert "--offline" in run("eqdrive-bag", "replay", "--help").stdout
    for args, needle in [
        (("replay", tmp_path / "missing", "--offline"), "bag not found"),
        (("replay", tmp_path, "--offline"), "not a rosbag2 folder"),
        (("replay", REPO / "bags" / "sample", "--offline", "--rate", "2"), "--rate applies to DDS"),
        (("replay", REPO / "bags" / "sample", "--offline", "--lockstep"), "--lockstep applies to DDS"),
        (("replay", REPO / "bags" / "sample", "--lockstep", "--rate", "2"), "leave out --rate"),
        (("score", REPO / "bags" / "sample", "--input", REPO / "bags" / "sample"), "output/predictions"),
        (("replay", REPO / "bags" / "sample", "--offline", "--model", tmp_path / "nope.pt"), "nope.pt"),
    ]:
        proc = run("eqdrive-bag", *args, check=False)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert needle in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)


def test_offline_replay_survives_malformed_messages(tmp_path: Path) -> None:
    """Truncated Odometry and garbage centerlines are counted, never crash the replay."""
    from eqdrive_ros.bags.offline import replay_offline
    from eqdrive_ros.bags.reader import SceneBag
    from eqdrive_ros.bags.topics import INPUT_TOPICS
    from eqdrive_ros.bags.writer import BagWriter
    from eqdrive_ros.core.predictor_core import PredictorCore
    from eqdrive_ros.inference import Forecaster
    from eqdrive_ros.resources import default_model_path
    from eqdrive_ros.ros.encoders import encode_clock, encode_odometry_track

    bag = tmp_path / "bad"
    t0 = 1_000 * NS
    with BagWriter(bag, INPUT_TOPICS) as w:
        for k in range(5):
            t = t0 + k * NS // 10
            (good,) = encode_odometry_track(np.array([t]), "map", "car", np.array([[k * 1.0, 0.0]]), np.zeros(1), np.ones(1))
            w.write(TRACKS, t, good)
            w.write(TRACKS, t, good[:20])  # truncated
            w.write(CENTERLINES, t, b"\x00\x01\x00\x00\xff\xff")  # not a MarkerArray
            w.write(CLOCK, t, encode_clock(t))
    core = PredictorCore(Forecaster.from_checkpoint(default_model_path()))
    with SceneBag(bag) as b:
        stats = replay_offline(b, core, None, progress=False)
    assert stats.cycles == 5 and stats.dropped["malformed"] == 10
    assert stats.predicted_agents == 4  # the good track, from its 2nd step on


def test_duplicate_scene_ids_are_skipped_not_merged(synth: Path, tmp_path: Path) -> None:
    one = synth / "scenes" / "1.csv"
    copy = tmp_path / "again"
    copy.mkdir()
    (copy / "1.csv").write_bytes(one.read_bytes())
    proc = run("eqdrive-bag", "convert", one, copy, "-o", tmp_path / "cat", "--concat", "--map", synth / "hd_map",
               "--no-progress", check=False)
    assert proc.returncode == 1 and "duplicate scene id '1'" in proc.stderr
    infos = [json.loads(d.data) for topic, _, d, _ in mcap_messages(tmp_path / "cat") if topic == SCENE_INFO]
    assert [i["scene_id"] for i in infos] == ["1"]


def test_scenes_without_future_are_reported_not_scored(synth: Path, tmp_path: Path) -> None:
    """A test-split scene (observation only) replays, but cannot be scored: say so."""
    lines = (synth / "scenes" / "1.csv").read_text().splitlines()
    stamps = sorted({float(line.split(",")[0]) for line in lines[1:]})
    keep = [lines[0]] + [line for line in lines[1:] if float(line.split(",")[0]) <= stamps[19]]
    scenes = tmp_path / "test_split"
    scenes.mkdir()
    (scenes / "1.csv").write_text("\n".join(keep) + "\n")
    run("eqdrive-bag", "convert", scenes, "-o", tmp_path / "bag", "--concat", "--map", synth / "hd_map", "--no-progress")
    run("eqdrive-bag", "replay", tmp_path / "bag", "--offline", "--record", tmp_path / "rec", "--no-progress")
    proc = run("eqdrive-bag", "score", tmp_path / "rec", "--input", tmp_path / "bag", check=False)
    assert proc.returncode == 2 and "0 future steps in the bag, 30 needed" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_malformed_scene_info_is_a_clear_error(tmp_path: Path) -> None:
    from eqdrive_ros.bags.topics import INPUT_TOPICS
    from eqdrive_ros.bags.writer import BagWriter
    from eqdrive_ros.ros.encoders import encode_clock, encode_string

    with BagWriter(tmp_path / "bag", INPUT_TOPICS) as w:
        w.write(SCENE_INFO, NS, b"\x00\x01\x00\x00\xff\xff\xff\x7f")  # a string longer than the message
        w.write(CLOCK, NS, encode_clock(NS))
        w.write(SCENE_INFO, 2 * NS, encode_string('{"scene_id": "x"}'))  # valid String, incomplete JSON
    for rec in ("a", "b"):
        proc = run("eqdrive-bag", "replay", tmp_path / "bag", "--offline", "--ticks", "scored", "--record",
                   tmp_path / rec, "--no-progress", check=False)
        assert proc.returncode == 2 and "malformed scene info" in proc.stderr and "Traceback" not in proc.stderr
        assert not (tmp_path / rec).exists()


DEMO_BAG = REPO / "bags" / "argoverse_demo"


def test_demo_bag_is_small_real_and_licensed() -> None:
    """The committed real-traffic bag: at most 20 scenes, each with HD lanes, and its license."""
    license_text = (DEMO_BAG / "LICENSE.md").read_text()
    assert "CC BY-NC-SA 4.0" in license_text and "Argo AI" in license_text
    msgs = mcap_messages(DEMO_BAG)
    infos = [json.loads(d.data) for topic, _, d, _ in msgs if topic == SCENE_INFO]
    assert 1 <= len(infos) <= 20 and all(i["dataset"] == "argoverse1" for i in infos)
    lane_sets = [d for topic, _, d, _ in msgs if topic == CENTERLINES]
    assert len(lane_sets) == len(infos) and all(len(d.markers) > 20 for d in lane_sets)  # DELETEALL + lanes


def test_demo_bag_is_what_its_recipe_makes(shared_data: Path, tmp_path: Path) -> None:
    """`make demo-bag` remade here from ../shared: every message equal (floats within 1e-9)."""
    scenes = tmp_path / "demo-data" / "scenes"
    scenes.mkdir(parents=True)
    for line in (REPO / "bags" / "argoverse_demo.scenes").read_text().splitlines():
        if line and not line.startswith("#"):
            src = shared_data / "argoverse1" / line
            name = f"sample-{src.name}" if line.startswith("forecasting_sample/") else src.name
            (scenes / name).write_bytes(src.read_bytes())
    run("eqdrive-bag", "convert", scenes, "-o", tmp_path / "argoverse_demo", "--map",
        shared_data / "argoverse1" / "hd_map", "--concat", "--no-progress")
    _assert_same_bag(mcap_messages(tmp_path / "argoverse_demo"), mcap_messages(DEMO_BAG), ignore_source=True)


def test_offline_replay_takes_an_ego_topic_if_the_bag_has_one(tmp_path: Path) -> None:
    """A bag with ``~/input/ego`` (scene bags have none): the offline replay feeds it to the
    core like the node does, so over max_agents the agents nearest the ego get the model."""
    from eqdrive_ros.bags.offline import replay_offline
    from eqdrive_ros.bags.reader import SceneBag
    from eqdrive_ros.bags.topics import EGO, INPUT_TOPICS, PREDICTIONS
    from eqdrive_ros.bags.writer import BagWriter
    from eqdrive_ros.client import decode_predictions
    from eqdrive_ros.core.predictor_core import CoreConfig, PredictorCore
    from eqdrive_ros.inference import Forecaster
    from eqdrive_ros.resources import default_model_path
    from eqdrive_ros.ros.encoders import encode_clock, encode_odometry_track

    bag, out = tmp_path / "ego", tmp_path / "out"
    t0 = 1_000 * NS
    with BagWriter(bag, (*INPUT_TOPICS, EGO)) as w:
        for k in range(5):
            t = t0 + k * NS // 10
            (ego,) = encode_odometry_track(np.array([t]), "map", "base_link", np.array([[-5.0, 0.0]]), np.zeros(1),
                                           np.ones(1))
            w.write(EGO, t, ego)
            w.write(EGO, t, ego[:20])  # truncated: counted, never a crash
            for car in range(4):  # car3 reports last (the most recent); car0 is nearest the ego
                xy = np.array([[100.0 * car + k, 0.0]])
                (msg,) = encode_odometry_track(np.array([t]), "map", f"car{car}", xy, np.zeros(1), np.ones(1))
                w.write(TRACKS, t, msg)
            w.write(CLOCK, t, encode_clock(t))
    # no rotation (reuse_max_age_s 0): the model's two slots are the two nearest every cycle
    core = PredictorCore(Forecaster.from_checkpoint(default_model_path()), CoreConfig(max_agents=2, reuse_max_age_s=0.0))
    with SceneBag(bag) as b, BagWriter(out, [PREDICTIONS], recording=True) as rec:
        stats = replay_offline(b, core, rec, progress=False)
    assert stats.cycles == 5 and stats.dropped == {"malformed": 5}
    assert stats.predicted_agents == 4 * 2 and stats.cheap_agents == 4 * 2  # from the 2nd step on
    assert stats.reused_agents == 0
    with SceneBag(out) as b:
        last = decode_predictions([raw for _, _, raw in b.messages([PREDICTIONS])][-1])
    model = {tid for tid, kind in zip(last.track_ids, last.kinds) if kind == "model"}
    assert model == {"car0", "car1"} and sorted(last.track_ids) == ["car0", "car1", "car2", "car3"]
