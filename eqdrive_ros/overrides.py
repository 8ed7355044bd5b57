"""``--set KEY=VALUE`` on the command line: one parser for every CLI (eqdrive-train,
eqdrive-eval, eqdrive configure). Values are YAML, so ``--set use_map=false`` is a bool."""

from __future__ import annotations

import yaml

from eqdrive_ros.errors import UsageError


def parse_settings(items: list[str]) -> dict[str, object]:
    """``--set KEY=VALUE`` items -> {key: YAML value} (later items win)."""
    out: dict[str, object] = {}
    for item in items:
        if "=" not in item:
            raise UsageError(f"--set expects KEY=VALUE, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            out[key.strip()] = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise UsageError(f"--set {item}: not a value: {exc}") from None
    return out
