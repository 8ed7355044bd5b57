"""Which torch device a run uses: ``--device auto|cpu|cuda[:N]``, checked up front.

``auto`` is CUDA when torch reports it, else the CPU. Under torchrun each rank takes
``cuda:LOCAL_RANK`` (one GPU per process, as torchrun documents); an explicit
``cuda:N`` is used as given. A device that is not there is a :class:`UsageError` that
says what torch sees, never a CUDA traceback from the first tensor.
"""

from __future__ import annotations

import os
import re

import torch

from eqdrive_ros.errors import UsageError

DEVICE_HELP = "auto (CUDA when torch reports it, else CPU), cpu, cuda or cuda:N"
_SPEC = re.compile(r"^(auto|cpu|cuda)(?::(\d+))?$")


def resolve_device(spec: str = "auto") -> torch.device:
    """The torch device for ``spec`` (see the module docstring)."""
    match = _SPEC.match(spec.strip().lower())
    if not match or (match.group(1) != "cuda" and match.group(2) is not None):
        raise UsageError(f"--device {spec!r}: expected {DEVICE_HELP}")
    kind, index = match.group(1), match.group(2)
    if kind == "cpu" or (kind == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise UsageError(f"--device {spec}: torch {torch.__version__} ({build}) sees no CUDA device here; "
                         "use --device cpu (or auto)")
    count = torch.cuda.device_count()
    n = int(index) if index is not None else int(os.environ.get("LOCAL_RANK", "0"))
    if n >= count:
        raise UsageError(f"--device {spec}: CUDA device {n} does not exist ({count} visible)")
    return torch.device("cuda", n)


def distributed_backend(device: torch.device) -> str:
    """nccl for CUDA ranks, gloo for CPU ranks."""
    return "nccl" if device.type == "cuda" else "gloo"
