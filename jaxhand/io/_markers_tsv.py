"""Motion-capture marker files: Qualisys Track Manager's TSV export.

A header block of ``KEY<TAB>value...`` lines (``NO_OF_FRAMES``, ``FREQUENCY``,
``MARKER_NAMES``, ``TRAJECTORY_TYPES``...), then a row of column titles (``Frame``,
``Time``, ``<marker> X``, ``<marker> Y``, ``<marker> Z``...) and one row per frame, in
millimetres; an occluded marker is an empty cell, or 0 0 0 in older exports. Older files
have no title row (the data start after ``MARKER_NAMES``/``TRAJECTORY_TYPES``). Files
may be gzip-compressed (``.gz``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._keypoint_files import _open_text

_HEADER_KEY = re.compile(r"^[A-Z][A-Z0-9_]*$")


@dataclass
class MarkerSequence:
    """Marker trajectories of one capture.

    Attributes:
        names: ``(M,)`` marker names, in the file's order.
        points: ``(N, M, 3)`` metres, NaN where a marker was not seen.
        time_s: ``(N,)`` seconds.
        rate_hz: the capture rate (the header's ``FREQUENCY``), or None.
        source: the file it came from.
    """

    names: tuple
    points: np.ndarray
    time_s: np.ndarray
    rate_hz: float | None
    source: str = ""

    def select(self, names) -> np.ndarray:
        """``(N, len(names), 3)`` the named markers' points, in that order."""
        index = {n: i for i, n in enumerate(self.names)}
        missing = [n for n in names if n not in index]
        if missing:
            raise KeyError(f"{self.source}: no marker {missing}; markers: {', '.join(self.names)}")
        return self.points[:, [index[n] for n in names]]


def read_qualisys_tsv(path) -> MarkerSequence:
    """Read a Qualisys TSV export (3-D marker data, millimetres) into metres.

    Raises ``ValueError`` naming the line for a file that is not one (no
    ``MARKER_NAMES``, rows of the wrong width, cells that are not numbers).
    """
    path = Path(path)
    header, names, rows = {}, None, []
    with _open_text(path) as fh:
        for lineno, line in enumerate(fh, 1):
            cells = line.rstrip("\r\n").split("\t")
            key = cells[0].strip()
            if not key and len(cells) == 1:
                continue
            if not rows and _HEADER_KEY.match(key):
                if key == "MARKER_NAMES":
                    names = tuple(c for c in cells[1:] if c)
                header[key] = cells[1:]
                continue
            if not rows and key == "Frame":  # the column titles
                continue
            if names is None:
                raise ValueError(f"{path}:{lineno}: a Qualisys TSV header line (KEY<TAB>value) expected, "
                                 f"got {line[:60]!r}")
            rows.append((lineno, cells))
    if names is None:
        raise ValueError(f"{path}: no MARKER_NAMES line: not a Qualisys TSV export")
    m = len(names)
    # rows are "Frame, Time, xyz..." when the export has a title row, else "xyz..."
    width = max(len(cells) for _l, cells in rows) if rows else 0
    lead = 2 if width >= 3 * m + 2 else 0
    data = np.full((len(rows), 3 * m), np.nan)
    time_s = np.full(len(rows), np.nan)
    for r, (lineno, cells) in enumerate(rows):
        values = cells[lead:lead + 3 * m]
        if len([c for c in cells[lead:] if c.strip()]) > 3 * m:
            raise ValueError(f"{path}:{lineno}: more cells than the {m} markers' X, Y, Z")
        try:
            data[r, :len(values)] = [float(c) if c.strip() else np.nan for c in values]
            if lead:
                time_s[r] = float(cells[1])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: a cell is not a number") from None
    points = data.reshape(-1, m, 3) / 1000.0
    points[np.all(points == 0.0, axis=-1)] = np.nan  # older exports write an unseen marker as 0 0 0
    rate = None
    if "FREQUENCY" in header and header["FREQUENCY"] and header["FREQUENCY"][0].strip():
        rate = float(header["FREQUENCY"][0])
    if not lead:
        time_s = np.arange(len(rows)) / rate if rate else np.arange(len(rows), dtype=float)
    expected = header.get("NO_OF_FRAMES")
    if expected and expected[0].strip().isdigit() and int(expected[0]) != len(rows):
        raise ValueError(f"{path}: NO_OF_FRAMES says {int(expected[0])} frames, the file holds {len(rows)} "
                         "(a truncated export?)")
    return MarkerSequence(names, points, time_s, rate, str(path))
