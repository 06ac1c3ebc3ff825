"""The command line's one error type, importable by every command's module without importing the CLI."""

from __future__ import annotations


class UsageError(ValueError):
    """A bad command-line argument; the message names the flag and the fix."""
