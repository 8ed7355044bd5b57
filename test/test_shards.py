"""The sharded, memory-mapped feature cache: the same samples as the in-memory path,
row for row; resumable after a kill; trains like the in-memory cache."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from eqdrive_ros import train as train_cli
from eqdrive_ros.core.scene_builder import SceneBatch
from eqdrive_ros.data.directory import list_scene_sources
from eqdrive_ros.inference import model_inputs, scene_config_for
from eqdrive_ros.model.config import EqDriveConfig
from eqdrive_ros.training.samples import build_samples
from eqdrive_ros.training.shards import RowStack, build_shards, open_shards
from train_helpers import TINY, synthetic_fixture


synthetic = synthetic_fixture(num_scenes=23, seed=7)


def _same(a, b) -> None:
    for f in fields(SceneBatch):
        x, y = getattr(a.batch, f.name), getattr(b.batch, f.name)
        if f.name == "focal_ids":
            assert x == y
        elif x is None:
            assert y is None, f.name
        else:
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f.name)
    np.testing.assert_array_equal(a.scene_of, b.scene_of)
    np.testing.assert_array_equal(a.is_focal, b.is_focal)
    assert (a.scene_ids, a.sources, a.cities) == (b.scene_ids, b.sources, b.cities)


def test_shards_hold_the_in_memory_samples_and_a_killed_build_resumes(synthetic: Path, tmp_path: Path) -> None:
    sources = list_scene_sources(synthetic / "scenes")
    cfg = scene_config_for(EqDriveConfig())
    ref = build_samples(sources, synthetic / "hd_map", cfg, workers=1, progress=False)
    root = build_shards(sources, synthetic / "hd_map", cfg, tmp_path, workers=2, shard_scenes=5, progress=False)
    shards = sorted(p.name for p in root.glob("shard-*"))
    assert len(shards) == 5  # 23 scenes, 5 per shard
    got = open_shards(root)
    assert isinstance(got.batch.agents, RowStack)
    _same(got, ref)
    # Rows in any order, across shard boundaries, read only what is asked for.
    rows = np.array([22, 0, 7, 5, 13, 4, 21])
    rows = rows[rows < len(ref)]
    np.testing.assert_array_equal(np.asarray(got.batch.lanes[rows]), ref.batch.lanes[rows])
    sub = got.subset(np.flatnonzero(got.is_focal))
    x, y = model_inputs(sub.batch, np.array([1, 3])), model_inputs(ref.subset(np.flatnonzero(ref.is_focal)).batch,
                                                                   np.array([1, 3]))
    assert all(np.array_equal(getattr(x, k).numpy(), getattr(y, k).numpy()) for k in ("agents", "lanes", "future"))
    np.testing.assert_array_equal(sub.batch.future[:, 0], ref.batch.future[ref.is_focal][:, 0])
    # A build killed after two shards (and one half-written): only the rest is built again.
    (root / "manifest.json").unlink()
    for name in shards[2:]:
        (root / name / "meta.json").unlink()
        (root / name).rename(root / f"{name}.tmp-999")
    kept = {name: (root / name / "agents.npy").stat().st_mtime_ns for name in shards[:2]}
    again = build_shards(sources, synthetic / "hd_map", cfg, tmp_path, workers=1, shard_scenes=5, progress=False)
    assert again == root and json.loads((root / "manifest.json").read_text())["shards"] == shards
    assert {name: (root / name / "agents.npy").stat().st_mtime_ns for name in shards[:2]} == kept
    assert not list(root.glob("*.tmp-*"))
    _same(open_shards(root), ref)


def test_training_on_shards_equals_training_in_memory(synthetic: Path, tmp_path: Path) -> None:
    logs = []
    for fmt in ("npz", "shards"):
        out = tmp_path / fmt
        args = ["--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"), "--out", str(out),
                "--cache-dir", str(tmp_path / f"cache-{fmt}"), "--cache-format", fmt, "--epochs", "2",
                "--batch-size", "16", "--val-fraction", "0.3", "--split", "scene", "--workers", "1",
                "--threads", "1", "--no-progress", *TINY]
        assert train_cli.main(args) == 0
        logs.append([json.loads(r) for r in (out / "log.jsonl").read_text().splitlines()])
    assert (tmp_path / "cache-shards").is_dir() and list((tmp_path / "cache-shards").glob("shards-*/manifest.json"))
    for a, b in zip(*logs):  # same rows, same order, same process: the same numbers
        assert a["train_loss"] == b["train_loss"] and a["val_minFDE"] == b["val_minFDE"]


def test_torchrun_ranks_read_their_own_shards(synthetic: Path, tmp_path: Path) -> None:
    """DDP on CPU (gloo) over a sharded cache: shard i goes to rank i mod 2."""
    import os
    import signal
    import subprocess
    import sys

    from eqdrive_ros.training.shards import shard_of_rows

    cache = tmp_path / "cache"
    root = build_shards(list_scene_sources(synthetic / "scenes"), synthetic / "hd_map",
                        scene_config_for(EqDriveConfig()), cache, workers=1, shard_scenes=4,
                        progress=False)
    shard = shard_of_rows(open_shards(root))
    assert list(np.unique(shard)) == list(range(6)) and np.all(np.diff(shard) >= 0)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "eqdrive_ros.train", "--data", str(synthetic / "scenes"), "--map", str(synthetic / "hd_map"),
           "--out", str(out), "--cache-dir", str(cache), "--cache-format", "shards", "--shard-scenes", "4",
           "--epochs", "1", "--batch-size", "8", "--workers", "1", "--threads", "1", "--no-progress",
           "--split", "scene", "--val-fraction", "0.2", *TINY]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"), start_new_session=True)
    try:
        _, stderr = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, stderr = proc.communicate()
        pytest.fail(f"torchrun did not finish in 180 s: {stderr[-3000:]}")
    assert proc.returncode == 0, stderr[-3000:]
    assert (out / "best.pt").exists()
