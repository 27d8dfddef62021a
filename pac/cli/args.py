"""The user-error exception every command shares."""

from __future__ import annotations


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""
