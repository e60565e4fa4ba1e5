"""Posture tables: ``JOINT_NAMES`` columns in degrees (CSV), or ``(N, 24)`` degree arrays (NPY/NPZ).

Streamed in chunks so files of any length fit in memory; malformed rows are reported
with their line numbers. Nothing is loaded with pickle.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from itertools import islice
from pathlib import Path

import numpy as np

from .._names import JOINT_NAMES
from ._atomic import atomic_output
from ._errors import BadLine, RecordingError
from .._typing import OnBadRow


def _parse_header(path, header_line: bytes, required=JOINT_NAMES) -> tuple[list[str], list[int]]:
    """Header names and the column of each required name. Posture columns may also carry
    their unit (``<joint>_deg``, as recordings store them)."""
    text = header_line.decode("utf-8", "replace").lstrip("\ufeff").strip()
    header = [h.strip() for h in text.split(",")]
    names = list(required)
    if tuple(names) == JOINT_NAMES and not all(n in header for n in names) \
            and all(f"{n}_deg" in header for n in names):
        names = [f"{n}_deg" for n in names]
    missing = [n for n in names if n not in header]
    if missing:
        more = "..." if len(missing) > 4 else ""
        raise RecordingError(f"{path}:1: missing columns {', '.join(missing[:4])}{more}")
    return header, [header.index(n) for n in names]


def posture_source(path) -> Path:
    """The file a posture table is read from (a recording directory's ``recording.csv``);
    ``RecordingError`` naming the path when there is none."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    if path.is_dir():
        if not (path / "recording.csv").exists():
            raise RecordingError(f"{path}: a directory, but not a recording (no recording.csv)")
        path = path / "recording.csv"
    return path


def iter_posture_chunks(path, chunk_rows: int = 65536, on_error: OnBadRow = "skip", columns=JOINT_NAMES,
                        progress=None, positions: bool = False, nan_ok=()) -> Iterator[tuple]:
    """Stream ``(rows, bad_lines)`` from a posture file; ``rows`` is ``(n, len(columns))``.

    CSV files need a header naming the columns (any order, extra columns ignored; posture
    columns may be named ``<joint>_deg``); a recording directory reads its ``recording.csv``.
    ``.npy`` files are memory-mapped ``(N, 24)`` arrays; ``.npz`` files hold ``q_deg``.
    ``on_error="skip"`` reports malformed rows (wrong column count, text, NaN) with their
    line number and goes on; ``"stop"`` raises ``RecordingError`` at the first one.
    ``progress`` (optional) is called with the number of bytes or rows consumed. With
    ``positions``, each chunk also gives the source position of every row it returns
    (``(n,)``: the file line of a CSV row, header = 1, or the index of an array row), so
    an output can say which input row each of its rows came from. ``nan_ok`` names
    columns where an empty cell or NaN is a missing value (an occluded marker), not an
    error. This is the one reader of jaxhand's own CSV tables (recordings included).
    """
    if on_error not in ("skip", "stop"):
        raise ValueError(f"on_error must be 'skip' or 'stop', got {on_error!r}")
    path = posture_source(path)
    suffix = path.suffix.lower()
    if suffix in (".npy", ".npz"):
        if suffix == ".npy":
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        else:
            with np.load(path, allow_pickle=False) as z:
                if "q_deg" not in z:
                    raise RecordingError(f"{path}: no array named q_deg")
                arr = z["q_deg"]
        if arr.ndim != 2 or arr.shape[1] != len(columns):
            raise RecordingError(f"{path}: expected an (N, {len(columns)}) array, got {arr.shape}")
        for start in range(0, len(arr), chunk_rows):
            block = np.asarray(arr[start:start + chunk_rows], dtype=float)
            ok = np.all(np.isfinite(block), axis=1)
            bad = [BadLine(start + int(i), "NaN or inf") for i in np.flatnonzero(~ok)]
            if bad and on_error == "stop":
                raise RecordingError(f"{path}: row {bad[0].line}: {bad[0].reason}")
            if progress:
                progress(len(block))
            yield (block[ok], bad, start + np.flatnonzero(ok)) if positions else (block[ok], bad)
        return
    with open(path, "rb") as fh:
        header_line = fh.readline()
        if not header_line.strip():
            raise RecordingError(f"{path}:1: empty file (no header)")
        header, cols = _parse_header(path, header_line, columns)
        ncol = len(header)
        missing_ok = np.array([c in set(nan_ok) for c in columns], bool)
        line_no = 1
        while True:
            lines = list(islice(fh, chunk_rows))
            if not lines:
                break
            first = line_no + 1
            line_no += len(lines)
            try:
                block = np.loadtxt(io.BytesIO(b"".join(lines)), delimiter=",", ndmin=2, dtype=float)
                if block.shape != (len(lines), ncol):
                    raise ValueError
                rows = block[:, cols]
                if not np.all(np.isfinite(rows) | (np.isnan(rows) & missing_ok[None, :])):
                    raise ValueError
                bad: list[BadLine] = []
                where = first + np.arange(len(lines))
            except ValueError:
                rows_list, bad, where_list = [], [], []
                for k, raw in enumerate(lines):
                    text = raw.decode("utf-8", "replace").strip()
                    if not text:
                        continue
                    parts = text.split(",")
                    if len(parts) != ncol:
                        bad.append(BadLine(first + k, f"expected {ncol} values, got {len(parts)} (truncated or "
                                                      "corrupted)"))
                    else:
                        try:
                            vals = np.array([float(parts[c]) if parts[c].strip() or not m else np.nan
                                             for c, m in zip(cols, missing_ok)])
                        except ValueError:
                            vals = None
                            bad.append(BadLine(first + k, "not a number"))
                        if vals is not None:
                            okv = np.isfinite(vals) | (np.isnan(vals) & missing_ok)
                            if not okv.all():
                                bad.append(BadLine(first + k, f"NaN or inf in {columns[int(np.argmin(okv))]}"))
                            else:
                                rows_list.append(vals)
                                where_list.append(first + k)
                    if bad and on_error == "stop":  # every kind of bad row stops the run
                        raise RecordingError(f"{path}:{bad[0].line}: {bad[0].reason}") from None
                rows = np.array(rows_list, dtype=float).reshape(-1, len(columns))
                where = np.array(where_list, dtype=np.int64)
            if progress:
                progress(sum(len(x) for x in lines))
            yield (rows, bad, where) if positions else (rows, bad)


def read_postures(path, on_error: OnBadRow = "stop") -> np.ndarray:
    """Whole posture file -> ``(N, 24)`` radians."""
    blocks = [rows for rows, _ in iter_posture_chunks(path, on_error=on_error)]
    return np.radians(np.concatenate(blocks) if blocks else np.zeros((0, len(JOINT_NAMES))))


def write_postures_csv(path, q, extra: dict[str, np.ndarray] | None = None) -> None:
    """Write ``q (N, 24)`` radians as a CSV in degrees, atomically; ``extra`` columns first."""
    q = np.asarray(q, dtype=float).reshape(-1, len(JOINT_NAMES))
    extra = extra or {}
    header = [*extra, *JOINT_NAMES]
    data = np.column_stack([*(np.asarray(v, float) for v in extra.values()), np.degrees(q)]) if extra else np.degrees(q)
    with atomic_output(path) as fh:
        fh.write(",".join(header) + "\n")
        np.savetxt(fh, data, delimiter=",", fmt="%.10g")
