"""``eqdrive-bag replay --spawn``: the sample bag played over localhost DDS into the real
predictor executable on sim time, its outputs recorded and scored.

Over DDS the node's own timer and its input decide when cycles run. With ``--lockstep``
the player advances bag time only once the node has answered each step, so every step is
predicted on its complete burst however slow the machine, and the recording scores like
the deterministic offline replay, scene by scene. At real time (``--rate``) the node
does not predict a step whose burst is still arriving (input_settle_ms); a stalled
process can still make it miss a step, so that test checks that the scenes get scored.
"""

from __future__ import annotations

import csv
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from eqdrive_ros.bags.reader import SceneBag
from eqdrive_ros.bags.topics import PATHS, PREDICTIONS

BIN = Path(sys.prefix) / "bin"
SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "sample"


def bag_tool(*args: object) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(BIN / "eqdrive-bag"), *map(str, args)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"eqdrive-bag {args}:\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_marker_array_stamp_is_the_first_markers() -> None:
    import numpy as np

    from eqdrive_ros.ros.encoders import encode_prediction_markers
    from eqdrive_ros.ros.player import marker_array_stamp_ns

    stamp = 1_700_000_123_400_000_000
    raw = encode_prediction_markers(["a"], np.zeros((1, 6, 30, 2)), np.full((1, 6), 1 / 6), stamp, "map")
    assert marker_array_stamp_ns(raw) == stamp
    assert marker_array_stamp_ns(b"\x00\x01\x00\x00" + struct.pack("<I", 0)) is None  # no markers
    assert marker_array_stamp_ns(b"\x00\x01") is None  # truncated


def test_dds_lockstep_replay_into_spawned_predictor_scores_like_offline(tmp_path: Path) -> None:
    live = tmp_path / "live"
    out = bag_tool("replay", SAMPLE, "--spawn", "--lockstep", "--record", live, "--record-paths", "--no-progress")
    assert "recorded" in out.stdout
    # a scoring replay: the spawned node runs without the default cycle budget (which agents the
    # model takes would otherwise depend on this machine's speed)
    start = (tmp_path / "live.predictor.log").read_text()
    assert "no cycle budget" in start and "cycle_budget_ms 60" not in start
    with SceneBag(live) as rec:
        counts = {topic: sum(1 for _ in rec.messages([topic])) for topic in (PREDICTIONS, PATHS)}
        # every cycle's MarkerArray holds DELETEALL + 6 strips per agent; as many Paths were sent
        strips = sum(struct.unpack_from("<I", raw, 4)[0] - 1 for _, _, raw in rec.messages([PREDICTIONS]))
    assert counts[PREDICTIONS] > 400  # ~10 Hz over the bag's 54 s of sim time
    assert counts[PATHS] == strips > 1000  # none lost on the way to the recording

    offline = tmp_path / "offline"
    bag_tool("replay", SAMPLE, "--offline", "--ticks", "scored", "--record", offline, "--no-progress")
    scores = {}
    for name, rec in (("live", live), ("offline", offline)):
        bag_tool("score", rec, "--input", SAMPLE, "--json", tmp_path / f"{name}.json", "--csv", tmp_path / f"{name}.csv")
        with open(tmp_path / f"{name}.csv") as f:
            scores[name] = {r["scene_id"]: r for r in csv.DictReader(f)}
    live_summary = json.loads((tmp_path / "live.json").read_text())
    assert live_summary["scenes"] == 9 and live_summary["not_scored"] == []
    assert scores["live"].keys() == scores["offline"].keys()
    for sid, off in scores["offline"].items():
        live_row = scores["live"][sid]
        metrics = [k for k in off if k.startswith("model.")]
        assert len(metrics) >= 4
        for k in metrics:  # same code and inputs; a tolerance for the float formatting only
            assert float(live_row[k]) == pytest.approx(float(off[k]), abs=1e-4), (sid, k)
    method = "model"  # the key eqdrive-eval --json uses too
    offline_summary = json.loads((tmp_path / "offline.json").read_text())
    assert live_summary[method]["minADE"] == pytest.approx(offline_summary[method]["minADE"], abs=1e-4)


def test_replay_without_a_predictor_says_what_to_do(tmp_path: Path) -> None:
    proc = subprocess.run([str(BIN / "python"), "-c", (
        "import sys\n"
        "from eqdrive_ros.ros.player import PlayConfig, play\n"
        "from eqdrive_ros.bags.errors import BagError\n"
        f"try:\n    play({str(SAMPLE)!r}, cfg=PlayConfig(discovery_timeout_s=2), progress=False)\n"
        "except BagError as e:\n    print(e); sys.exit(3)\n")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    assert "no predictor subscribed" in proc.stdout and "--spawn" in proc.stdout


def test_lockstep_into_a_predictor_that_skips_steps_says_what_to_do(tmp_path: Path) -> None:
    """At rate_hz 5 the node predicts every other step: lockstep waits for an answer to a
    step that never comes, and says so (not a hang, not a traceback)."""
    proc = subprocess.run([str(BIN / "python"), "-c", (
        "import sys\n"
        "from eqdrive_ros.ros.player import PlayConfig, play\n"
        "from eqdrive_ros.bags.errors import BagError\n"
        f"try:\n    play({str(SAMPLE)!r}, spawn=True, predictor_args=['-p', 'rate_hz:=5.0'], progress=False,\n"
        "         cfg=PlayConfig(lockstep=True, answer_timeout_s=3.0))\n"
        "except BagError as e:\n    print(e); sys.exit(3)\n")], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "did not answer the step" in proc.stdout and "rate_hz 10" in proc.stdout


def test_replay_into_a_running_predictor(tmp_path: Path) -> None:
    """Without --spawn: a predictor the user started (use_sim_time:=true) gets the bag."""
    from eqdrive_ros.data.synthetic import write_dataset
    from ros_harness import NodeProcess

    write_dataset(tmp_path / "syn", 2, seed=5)
    bag = tmp_path / "two"
    bag_tool("convert", tmp_path / "syn" / "scenes", "-o", bag, "--map", tmp_path / "syn" / "hd_map", "--concat",
             "--no-progress")
    node = NodeProcess("-p", "use_sim_time:=true", log=tmp_path / "node.log")
    try:
        # real time: above it the half-step gap between a burst and /clock (25 ms at rate 2) is
        # close to the node's 20 ms settle time, and a loaded machine can miss a scene's end
        played = bag_tool("replay", bag, "--rate", "1", "--record", tmp_path / "rec", "--no-progress").stdout
    finally:
        code, _ = node.stop()
    assert code == 0, node.output()
    # paced by bag time: never faster than real time (a slow machine only takes longer)
    m = re.search(r"\(([\d.]+) s of bag time\) in ([\d.]+) s", played)
    assert m and float(m.group(2)) >= float(m.group(1)) - 0.1, played
    out = bag_tool("score", tmp_path / "rec", "--input", bag).stdout
    # both scenes here in every run; a stalled process on a loaded machine may miss one's end
    assert re.search(r"Scenes: [12]\b", out), out
