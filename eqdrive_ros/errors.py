"""Errors a user can act on, shared by the command-line tools."""

from __future__ import annotations


class UsageError(Exception):
    """A mistake in the command line or a config file; the message says how to fix it."""


class CheckpointError(Exception):
    """A checkpoint could not be loaded (missing, corrupt, or not matching the model)."""
