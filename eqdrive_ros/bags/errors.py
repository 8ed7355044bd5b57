"""Errors of the bag tools; each message names the bag or file and what to do."""

from __future__ import annotations

from pathlib import Path


class BagError(Exception):
    """A bag cannot be written or read as asked (the message says why)."""

    def __init__(self, path: Path | str, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")
