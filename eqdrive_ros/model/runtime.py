"""Process-level CPU runtime settings for running EqDrive (opt-in, call once at startup).

* ``torch.set_num_threads(n)`` explicitly (DESIGN §6).
* glibc ``malloc``: by default large freed blocks are returned to the OS (heap trimming,
  mmap for big blocks), so every forward pass page-faults its ~20 MB working set again;
  on this 2-core VM that is ~1 ms of a ~22 ms batch-64 forward. Raising the mmap and trim
  thresholds keeps that memory mapped. Process-wide, hence opt-in; a no-op off glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def tune_malloc(mmap_threshold: int = 32 << 20, trim_threshold: int = 512 << 20) -> bool:
    """Raise glibc's mmap / trim thresholds (bytes). Returns True if applied."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
        return bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok)
    except (OSError, AttributeError):
        return False


def configure_cpu(threads: int = 2, malloc: bool = True) -> None:
    """Set torch's intra-op threads and (optionally) tune malloc for inference services."""
    torch.set_num_threads(int(threads))
    if malloc:
        tune_malloc()
