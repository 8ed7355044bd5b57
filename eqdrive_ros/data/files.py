"""Reading data files (plain or gzip-compressed, JSON) with errors that name the file."""

from __future__ import annotations

import gzip
import json
import zlib
from pathlib import Path

from eqdrive_ros.data.errors import DataError

GZIP_MAGIC = b"\x1f\x8b"


def read_bytes(path: Path, kind: str, gzip_suffix_required: bool = False) -> bytes:
    """The bytes of ``path``, decompressed when it is gzip (by its magic number);
    ``kind`` names the file in messages (e.g. "GeoJSON file"). With
    ``gzip_suffix_required``, a ``.gz`` file that is not gzip is an error."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(path, f"{kind} not found") from None
    except OSError as error:
        raise DataError(path, f"cannot read {kind}: {error.strerror or error}") from None
    if raw.startswith(GZIP_MAGIC):
        try:
            return gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as error:
            raise DataError(path, f"corrupt gzip data: {error}") from None
    if gzip_suffix_required and path.suffix.lower() == ".gz":
        raise DataError(path, "not a gzip file")
    return raw


def read_json(path: Path, kind: str, gzip_suffix_required: bool = False) -> object:
    """Parse ``path`` (plain or gzip JSON); ``kind`` names the file in messages (e.g. "map file")."""
    raw = read_bytes(path, kind, gzip_suffix_required)
    try:
        return json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DataError(path, f"invalid JSON: {error}") from None
