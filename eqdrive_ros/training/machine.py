"""What machine a model was trained on: CPU, SIMD level, library versions.

Training on the CPU is deterministic on one machine, not across machines (the kernels'
float rounding differs with the SIMD level), so two runs of one recipe on different CPUs
are two draws of the training noise (models/README.md). Every fold of a cross-validation
run records this beside its timing (``fold.json``), so a comparison can say whether its
two sides shared a machine.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

CPUINFO = Path("/proc/cpuinfo")
# the SIMD features that change which kernels numpy and torch dispatch to
SIMD_FEATURES = ("AVX", "FMA3", "AVX2", "AVX512F", "AVX512_SKX", "AVX512_VNNI", "AVX512_BF16", "AVX512_FP16",
                 "ASIMD", "ASIMDHP", "ASIMDDP", "SVE")


def cpu_model(cpuinfo: Path = CPUINFO) -> str:
    """The CPU's model name (``/proc/cpuinfo``; else the platform's processor string)."""
    try:
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "Hardware") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def simd_features() -> list[str]:
    """The SIMD features numpy detected on this CPU, among :data:`SIMD_FEATURES`."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as found
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as found  # type: ignore[no-redef]
        except ImportError:
            return []
    return [f for f in SIMD_FEATURES if found.get(f)]


def machine_facts() -> dict[str, Any]:
    """A JSON-able description of this machine and the numeric libraries."""
    import numpy
    import torch

    return {
        "cpu": cpu_model(),
        "arch": platform.machine(),
        "logical_cpus": os.cpu_count(),
        "simd": simd_features(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "python": platform.python_version(),
    }


def machine_label(facts: dict[str, Any]) -> str:
    """A short label of :func:`machine_facts`: CPU, torch's kernel level, top SIMD feature and,
    where recorded, the torch version (another torch rounds differently too)."""
    simd = facts.get("simd") or []
    torch_version = f"; torch {facts['torch']}" if facts.get("torch") else ""
    return (f"{facts.get('cpu', 'unknown')} ({facts.get('torch_cpu_capability', '?')}; "
            f"{simd[-1] if simd else 'no SIMD'}{torch_version})")
