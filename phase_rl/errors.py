"""The project's own error type: a user's mistake, reported in one line."""

from __future__ import annotations


class PhaseRLError(Exception):
    """A bad input (file, marker, config value, checkpoint) that the user can fix.

    Entry points catch it and print ``error: <message>`` on one line, exit status 2.
    The message names the file or key and what is wrong with it.
    """


class RecordingError(PhaseRLError):
    """A recording that cannot be read: wrong layout, missing marker, bad cell, no data."""


class CheckpointError(PhaseRLError):
    """A checkpoint that is missing, of another version, or of another shape."""
