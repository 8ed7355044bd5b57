"""Shared by the tests that run the trainer's CLI: a small model and generated scenes."""

from __future__ import annotations

from pathlib import Path

import pytest

from eqdrive_ros.data.synthetic import write_dataset

# A small model so the CLI tests take seconds on 2 cores.
TINY = ["--set", "hidden=16", "--set", "channels=16", "--set", "num_shared_layers=1",
        "--set", "map_layers=1", "--set", "node_hidden=32", "--set", "prob_hidden=32",
        "--set", "map_ffn=32", "--set", "relation_hidden=8"]


def synthetic_fixture(num_scenes: int, seed: int):
    """A module-scoped fixture: ``num_scenes`` generated junction scenes (scenes/, hd_map/)."""

    @pytest.fixture(scope="module")
    def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
        root = tmp_path_factory.mktemp("synthetic")
        write_dataset(root, num_scenes=num_scenes, seed=seed)
        return root

    return synthetic
