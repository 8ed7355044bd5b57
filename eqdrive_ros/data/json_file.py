"""Reading a JSON data file with errors that name the file and the problem."""

from __future__ import annotations

import json
from pathlib import Path

from eqdrive_ros.data.errors import DataError


def read_json(path: Path, kind: str) -> object:
    """Parse ``path``; ``kind`` names the file in messages (e.g. "map file")."""
    try:
        return json.loads(Path(path).read_bytes())
    except FileNotFoundError:
        raise DataError(path, f"{kind} not found") from None
    except OSError as error:
        raise DataError(path, f"cannot read {kind}: {error.strerror or error}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataError(path, f"invalid JSON: {error}") from None
