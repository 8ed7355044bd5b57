"""The one error type of the lane-map readers: a map file that cannot be served."""

from __future__ import annotations

from pathlib import Path


class MapError(Exception):
    """A lane map that cannot be read as what it claims to be, or options that do not fit it.

    ``str(error)`` is ``"<path>: <problem>"``, one line a user can act on, e.g.
    ``"town.osm: nodes carry lat/lon only: set origin_lat and origin_lon (the UTM
    projection origin)"``.
    """

    def __init__(self, path: Path | str, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self) -> tuple[type[MapError], tuple[Path, str]]:
        return (type(self), (self.path, self.problem))
