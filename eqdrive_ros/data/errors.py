"""The one error type every data reader raises for bad input."""

from __future__ import annotations

from pathlib import Path


class DataError(Exception):
    """A data file (or folder) that cannot be read as what it claims to be.

    ``str(error)`` is ``"<path>: <problem>"``, a message a user can act on, e.g.
    ``"scenes/17.csv: row 17 (line 18): non-finite X"``.
    """

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self) -> tuple[type[DataError], tuple[Path, str]]:
        # Keep the two-argument signature picklable (multiprocessing workers).
        return (type(self), (self.path, self.problem))
