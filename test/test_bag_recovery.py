"""Recordings that survive a crash (bags/recovery.py, SceneBag): MCAP files cut at many
byte offsets, or left unclosed by a killed writer, are read up to their last complete
message -- checked against the original read by the independent ``mcap`` library -- and
every command that reads bags takes them with one warning."""

from __future__ import annotations

import json
import logging
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from eqdrive_ros.bags.errors import BagError
from eqdrive_ros.bags.reader import SceneBag
from eqdrive_ros.bags.recovery import RecoveryError, recover_mcap
from eqdrive_ros.bags.topics import PREDICTIONS

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "sample"  # generated scenes, committed (always present)


def _original(mcap: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, data) of every message in file order, by the mcap library."""
    with open(mcap, "rb") as f:
        return [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def _by_time(msgs: list[tuple[str, int, bytes]]) -> list[tuple[str, int, bytes]]:
    return sorted(msgs, key=lambda m: m[1])  # stable


def _cut(src: Path, dst: Path, size: int, keep_metadata: bool) -> Path:
    shutil.copytree(src, dst)
    mcap = next(dst.glob("*.mcap"))
    mcap.write_bytes(next(src.glob("*.mcap")).read_bytes()[:size])
    if not keep_metadata:
        (dst / "metadata.yaml").unlink()
    return dst


@pytest.mark.parametrize("keep_metadata", [True, False])
def test_cut_at_many_offsets_reads_a_prefix(tmp_path: Path, keep_metadata: bool,
                                            caplog: pytest.LogCaptureFixture) -> None:
    src_mcap = next(SAMPLE.glob("*.mcap"))
    original = _original(src_mcap)
    size = src_mcap.stat().st_size
    counts = []
    for i, frac in enumerate([0.12, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95, 0.999]):
        bag = _cut(SAMPLE, tmp_path / f"cut{i}", int(size * frac), keep_metadata)
        caplog.clear()
        with caplog.at_level(logging.WARNING), SceneBag(bag) as b:
            got = [(t, stamp, raw) for t, stamp, raw in b.messages()]
            assert b.recovered
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "cut off" in warnings[0].getMessage()
        if keep_metadata:
            assert f"of {len(original):,} messages lost" in warnings[0].getMessage()
        n = len(got)
        assert 0 < n <= len(original)
        assert got == _by_time(original[:n]), f"not the first {n} messages at {frac:.0%}"
        counts.append(n)
    assert counts == sorted(counts) and counts[0] < counts[-1]
    # the data of every chunk but the cut one: at 99.9 % only the summary is gone
    assert counts[-1] == len(original)


def test_whole_file_and_hopeless_files(tmp_path: Path) -> None:
    src_mcap = next(SAMPLE.glob("*.mcap"))
    rec = recover_mcap(src_mcap)
    assert rec.whole and rec.lost_bytes == 0 and len(rec.messages) == len(_original(src_mcap))
    with SceneBag(SAMPLE) as b:
        assert not b.recovered  # a whole bag goes through rosbags as before
    tiny = _cut(SAMPLE, tmp_path / "tiny", 40, keep_metadata=False)
    with pytest.raises(BagError, match="no complete message"):
        SceneBag(tiny)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "x.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        SceneBag(junk)
    with pytest.raises(RecoveryError):
        recover_mcap(junk / "x.mcap")


KILLED_WRITER = """
import os, random, sys
from pathlib import Path
from eqdrive_ros.bags.writer import BagWriter
from eqdrive_ros.bags.topics import PREDICTIONS
w = BagWriter(Path(sys.argv[1]), [PREDICTIONS], recording=True).__enter__()
for i in range(int(sys.argv[2])):
    w.write(PREDICTIONS, 1_000_000_000 + i * 100_000_000, random.Random(i).randbytes(2048))
os._exit(0)  # as a kill: nothing closes (or flushes) the bag
"""


def test_a_killed_recorder_leaves_a_readable_recording(tmp_path: Path) -> None:
    """8 MB of incompressible messages, then the process dies: everything but the chunk
    still in memory is on disk (the recorder flushes every chunk) and reads back."""
    rec = tmp_path / "killed"
    subprocess.run([sys.executable, "-c", KILLED_WRITER, str(rec), "4000"], check=True, cwd=REPO)
    assert not (rec / "metadata.yaml").exists() and list(rec.glob("*.mcap"))
    with SceneBag(rec) as b:
        got = list(b.messages([PREDICTIONS]))
    assert 3000 < len(got) < 4000  # the flushed chunks (1 MiB each); the last one died with the process
    assert [stamp for _, stamp, _ in got] == [1_000_000_000 + i * 100_000_000 for i in range(len(got))]
    assert all(data == random.Random(i).randbytes(2048) for i, (_, _, data) in enumerate(got))


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, cwd=REPO)


def test_bag_commands_read_a_cut_recording(tmp_path: Path) -> None:
    """replay -> a recording; cut it; score, plot and eval read it with one warning line."""
    venv_bin = Path(sys.executable).parent
    rec = tmp_path / "rec"
    proc = _run(venv_bin / "eqdrive-bag", "replay", SAMPLE, "--offline", "--ticks", "scored", "--record", rec,
                "--no-progress")
    assert proc.returncode == 0, proc.stderr
    whole = _run(venv_bin / "eqdrive-bag", "score", rec, "--input", SAMPLE, "--json", tmp_path / "whole.json")
    assert whole.returncode == 0, whole.stderr
    mcap = next(rec.glob("*.mcap"))
    cut = _cut(rec, tmp_path / "cut", int(mcap.stat().st_size * 0.6), keep_metadata=False)
    proc = _run(venv_bin / "eqdrive-bag", "score", cut, "--input", SAMPLE, "--json", tmp_path / "cut.json")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("cut off") == 1 and "Traceback" not in proc.stderr
    scored = json.loads((tmp_path / "cut.json").read_text())
    assert 0 < scored["scenes"] < json.loads((tmp_path / "whole.json").read_text())["scenes"]
    assert scored["not_scored"]  # the scenes after the cut say so
    proc = _run(venv_bin / "eqdrive-bag", "plot", cut, "--input", SAMPLE, "-o", tmp_path / "cut.png", "--limit", "2",
                "--no-progress")
    assert proc.returncode == 0 and proc.stderr.count("cut off") == 1, proc.stderr
    # a scene bag cut the same way still replays and evaluates, up to the cut
    scene_cut = _cut(SAMPLE, tmp_path / "scene_cut", int(next(SAMPLE.glob("*.mcap")).stat().st_size * 0.7),
                     keep_metadata=True)
    proc = _run(venv_bin / "eqdrive-eval", "--data", scene_cut, "--no-progress", "--json", tmp_path / "e.json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "e.json").read_text())["scenes"] > 0
    proc = _run(venv_bin / "eqdrive-bag", "replay", scene_cut, "--offline", "--ticks", "scored",
                "--record", tmp_path / "rec2", "--no-progress")
    assert proc.returncode == 0 and "cut off" in proc.stderr, proc.stderr
    # nothing complete: one clear line, exit 2
    hopeless = _cut(rec, tmp_path / "hopeless", 30, keep_metadata=False)
    proc = _run(venv_bin / "eqdrive-bag", "score", hopeless, "--input", SAMPLE)
    assert proc.returncode == 2 and "no complete message" in proc.stderr and "Traceback" not in proc.stderr
