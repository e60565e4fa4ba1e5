"""The error every reader raises: the message names the file (and the line, where there is one)."""

from __future__ import annotations

from dataclasses import dataclass


class RecordingError(ValueError):
    """A file that cannot be read as what it claims to be; the message names file and line."""


@dataclass
class BadLine:
    """A row a streaming reader skipped: its line (or row) number and why."""

    line: int
    reason: str
