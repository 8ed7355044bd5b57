"""Test-wide setup: ROS environment defaults and the location of the shared real data.

``make test`` sets the ROS environment; these defaults make a bare ``pytest`` run safe
too (DDS on localhost only, a random domain id, logs in a temp dir). They must be set
before rclpy is first initialised, hence at import time of this conftest.
"""

from __future__ import annotations

import os
import random
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="eqdrive-roslog-"))
os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real Argoverse data); skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real Argoverse data not found at {SHARED_DATA} (../shared/data beside the repo)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small randomly initialised EqDrive checkpoint (fast; constant-velocity residual and
    lane decoder make it move forward): for tests about plumbing, not about accuracy."""
    import torch

    from eqdrive_ros.model.checkpoint import save_checkpoint
    from eqdrive_ros.model.config import EqDriveConfig
    from eqdrive_ros.model.eqdrive import EqDrive

    torch.manual_seed(0)
    cfg = EqDriveConfig(hidden=16, channels=16, num_shared_layers=1, map_layers=1, node_hidden=32,
                        prob_hidden=32, map_ffn=32, relation_hidden=8)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_checkpoint(path, EqDrive(cfg), {"note": "test model"})
    return path
