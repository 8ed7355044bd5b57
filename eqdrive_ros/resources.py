"""Where the package's installed files are: share dir, default config and model.

Resolution goes through the ament index first (what ``ros2 run`` uses, and what a colcon
or pip install provides), then falls back to the source tree this module lives in, so a
checkout works before anything is installed.
"""

from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = "eqdrive_ros"
DEFAULT_MODEL_NAME = "eqdrive_av1.pt"
DEFAULT_SHORT_HISTORY_MODEL_NAME = "eqdrive_av1_short.pt"
DEFAULT_MLP_NAME = "mlp_baseline_av1.pt"
DEFAULT_MLP_LANES_NAME = "mlp_lanes_av1.pt"
DEFAULT_PARAMS_NAME = "predictor.yaml"


def source_root() -> Path:
    """The repository root when running from a checkout (parent of the package dir)."""
    return Path(__file__).resolve().parent.parent


def share_dir() -> Path:
    """``share/eqdrive_ros`` of the install, or the source root of a checkout.

    Order: the ament index on ``AMENT_PREFIX_PATH`` (a sourced ROS workspace), then the
    running interpreter's prefix (a pip install used without sourcing anything), then the
    source tree.
    """
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )

        return Path(get_package_share_directory(PACKAGE))
    except (ImportError, PackageNotFoundError, ValueError, LookupError, OSError):
        pass  # not importable, not indexed, or AMENT_PREFIX_PATH unset (OSError)
    marker = Path(sys.prefix) / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE
    if marker.exists():
        return Path(sys.prefix) / "share" / PACKAGE
    return source_root()


def default_model_path() -> Path:
    """The shipped weights (``models/eqdrive_av1.pt``)."""
    return share_dir() / "models" / DEFAULT_MODEL_NAME


def default_short_history_model_path() -> Path:
    """The shipped short-history weights (``models/eqdrive_av1_short.pt``): the node's
    model for tracks seen at fewer than all past steps (history_routing.py)."""
    return share_dir() / "models" / DEFAULT_SHORT_HISTORY_MODEL_NAME


def default_mlp_path() -> Path:
    """The shipped MLP baseline (``models/mlp_baseline_av1.pt``), scored by eqdrive-eval."""
    return share_dir() / "models" / DEFAULT_MLP_NAME


def default_mlp_lanes_path() -> Path:
    """The shipped MLP-with-lanes baseline (``models/mlp_lanes_av1.pt``), scored by eqdrive-eval
    when present."""
    return share_dir() / "models" / DEFAULT_MLP_LANES_NAME


def default_params_path() -> Path:
    """The node's default parameter file (``config/predictor.yaml``)."""
    return share_dir() / "config" / DEFAULT_PARAMS_NAME
