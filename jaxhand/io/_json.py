"""Reading a JSON file with one-line errors that name the file (and the line)."""

from __future__ import annotations

import json
from pathlib import Path

from ._errors import RecordingError


def read_json(path, what: str = "file"):
    """``path``'s JSON value; ``RecordingError`` (a ``ValueError``) naming the file, and the
    line of a syntax error, for a missing, unreadable, non-UTF-8 or malformed file."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise RecordingError(f"cannot read {what} {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise RecordingError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise RecordingError(f"{path}:{e.lineno}: not valid JSON ({e.msg})") from None
