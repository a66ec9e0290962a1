"""The project's own error type: a user's mistake, reported in one line."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TextIO


class PhaseRLError(Exception):
    """A bad input (file, marker, config value, checkpoint) that the user can fix.

    Entry points catch it and print ``error: <message>`` on one line, exit status 2.
    The message names the file or key and what is wrong with it.
    """


class RecordingError(PhaseRLError):
    """A recording that cannot be read: wrong layout, missing marker, bad cell, no data."""


class CheckpointError(PhaseRLError):
    """A checkpoint that is missing, of another version, or of another shape."""


def run_command(
    command: Callable[[list[str]], str], argv: list[str] | None = None, *, summary: TextIO | None = None
) -> int:
    """Run a ``key=value`` command: print its summary (on ``summary``, default stdout) and
    return 0, or print one ``error: ...`` line on stderr and return 2 for a user's mistake."""
    try:
        text = command(sys.argv[1:] if argv is None else argv)
    except PhaseRLError as error:
        print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    print(text, file=summary or sys.stdout)
    return 0
