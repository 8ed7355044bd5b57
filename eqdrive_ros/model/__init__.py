"""EqDrive model (torch): EqMotion backbone, map self-attention, per-mode equivariant
heads and a detached probability head. See DESIGN.md §2."""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import EqDriveConfig
from .eqdrive import EqDrive, EqDriveOutput
from .loss import LossParts, eqdrive_loss
from .runtime import configure_cpu, tune_malloc
from .summary import count_parameters, parameter_summary

__all__ = [
    "CheckpointError",
    "EqDrive",
    "EqDriveConfig",
    "EqDriveOutput",
    "LossParts",
    "configure_cpu",
    "count_parameters",
    "eqdrive_loss",
    "load_checkpoint",
    "parameter_summary",
    "save_checkpoint",
    "tune_malloc",
]
