"""Every file the project reads or writes: posture tables (CSV/NPY/NPZ) and recordings.

Files hold degrees and millimetres, with the unit in each column name; arrays in the API
are radians and metres. Nothing is loaded with pickle. Writers write to a temporary file
and rename, so no output is left half-written.
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import islice
from pathlib import Path

import numpy as np

from ._names import JOINT_NAMES


class RecordingError(ValueError):
    """A file that cannot be read as what it claims to be; the message names file and line."""


@dataclass
class BadLine:
    line: int
    reason: str


@contextmanager
def atomic_output(path, mode: str = "w", newline: str | None = ""):
    """Open ``path.part`` for writing; rename onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent)
    os.close(fd)
    kwargs = {} if "b" in mode else {"newline": newline}
    try:
        with open(tmp, mode, **kwargs) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _parse_header(path, header_line: bytes, required=JOINT_NAMES):
    header = [h.strip() for h in header_line.decode("utf-8", "replace").strip().split(",")]
    missing = [n for n in required if n not in header]
    if missing:
        more = "..." if len(missing) > 4 else ""
        raise RecordingError(f"{path}:1: missing columns {', '.join(missing[:4])}{more}")
    return header


def iter_posture_chunks(path, chunk_rows: int = 65536, on_error: str = "skip", columns=JOINT_NAMES,
                        progress=None) -> Iterator[tuple[np.ndarray, list[BadLine]]]:
    """Stream ``(rows, bad_lines)`` from a posture file; ``rows`` is ``(n, len(columns))``.

    CSV files need a header naming the columns (any order, extra columns ignored).
    ``.npy`` files are memory-mapped ``(N, 24)`` arrays; ``.npz`` files hold ``q_deg``.
    ``on_error="skip"`` reports malformed rows (wrong column count, text, NaN) with their
    line number and goes on; ``"stop"`` raises ``RecordingError`` at the first one.
    ``progress`` (optional) is called with the number of bytes or rows consumed.
    """
    if on_error not in ("skip", "stop"):
        raise ValueError(f"on_error must be 'skip' or 'stop', got {on_error!r}")
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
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
            yield block[ok], bad
        return
    with open(path, "rb") as fh:
        header_line = fh.readline()
        if not header_line.strip():
            raise RecordingError(f"{path}:1: empty file (no header)")
        header = _parse_header(path, header_line, columns)
        cols = [header.index(n) for n in columns]
        ncol = len(header)
        line_no = 1
        while True:
            lines = list(islice(fh, chunk_rows))
            if not lines:
                break
            first = line_no + 1
            line_no += len(lines)
            try:
                block = np.loadtxt(io.BytesIO(b"".join(lines)), delimiter=",", ndmin=2, dtype=float)
                if block.shape != (len(lines), ncol) or not np.all(np.isfinite(block)):
                    raise ValueError
                bad: list[BadLine] = []
                rows = block[:, cols]
            except ValueError:
                rows_list, bad = [], []
                for k, raw in enumerate(lines):
                    text = raw.decode("utf-8", "replace").strip()
                    if not text:
                        continue
                    parts = text.split(",")
                    if len(parts) != ncol:
                        bad.append(BadLine(first + k, f"expected {ncol} values, got {len(parts)}"))
                    else:
                        try:
                            vals = [float(parts[c]) for c in cols]
                        except ValueError:
                            vals = None
                            bad.append(BadLine(first + k, "not a number"))
                        if vals is not None:
                            if not np.all(np.isfinite(vals)):
                                bad.append(BadLine(first + k, "NaN or inf"))
                            else:
                                rows_list.append(vals)
                    if bad and on_error == "stop":  # every kind of bad row stops the run
                        raise RecordingError(f"{path}:{bad[0].line}: {bad[0].reason}") from None
                rows = np.array(rows_list, dtype=float).reshape(-1, len(columns))
            if progress:
                progress(sum(len(x) for x in lines))
            yield rows, bad


def read_postures(path, on_error: str = "stop") -> np.ndarray:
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


# --- recordings: a directory with recording.csv and meta.json -------------------------

import json  # noqa: E402

FORMAT_NAME = "jaxhand-recording"
FORMAT_VERSION = 1
_FINGERS = ("thumb", "index", "middle", "ring", "little")


@dataclass
class Recording:
    """One session. Arrays in radians and metres (converted from the file's deg/mm).

    Attributes:
        time: ``(N,)`` seconds.
        q: ``(N, 24)`` joint angles (radians) or None if the file has none.
        raw: ``(N, n_sensors)`` raw glove values (int) or None.
        markers: ``(N, 5, 3)`` fingertip markers in metres (NaN where occluded) or None.
        meta: the JSON sidecar (format, version, rate, ground truth, glove identity...).
        path: where it was read from.
    """

    time: np.ndarray
    q: np.ndarray | None
    raw: np.ndarray | None
    markers: np.ndarray | None
    meta: dict
    path: Path | None = None
    labels: dict | None = None  # extra integer columns (phase, pinch finger...)
    calibration: object = None  # the glove SensorCalibration found or given when loading, or None
    q_source: str = ""  # "file" (angle columns), "calibration" (raw counts through it) or "" (no angles)

    @property
    def frames(self) -> int:
        return len(self.time)


def raw_columns(n: int) -> list[str]:
    return [f"raw_{i:02d}" for i in range(n)]


def marker_columns() -> list[str]:
    return [f"{f}_marker_{a}_mm" for f in _FINGERS for a in "xyz"]


def write_recording(path, rec: Recording) -> Path:
    """Write ``rec`` as ``path/recording.csv`` + ``path/meta.json`` (atomically, each)."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    cols, data = ["time_s"], [np.asarray(rec.time, float)[:, None]]
    fmts = ["%.17g"]
    if rec.q is not None:
        cols += [f"{n}_deg" for n in JOINT_NAMES]
        data.append(np.degrees(rec.q))
        fmts += ["%.17g"] * 24  # exact round trip: loading returns the same floats
    if rec.raw is not None:
        cols += raw_columns(rec.raw.shape[1])
        data.append(np.asarray(rec.raw, float))
        fmts += ["%d"] * rec.raw.shape[1]
    if rec.markers is not None:
        cols += marker_columns()
        data.append(np.asarray(rec.markers, float).reshape(len(rec.time), 15) * 1000.0)
        fmts += ["%.17g"] * 15
    for name, v in (rec.labels or {}).items():
        cols.append(name)
        data.append(np.asarray(v, float)[:, None])
        fmts.append("%d")
    table = np.hstack(data)
    meta = dict(rec.meta)
    meta.update({"format": FORMAT_NAME, "version": FORMAT_VERSION, "frames": int(len(rec.time)), "columns": cols,
                 "units": {"time": "s", "angles": "deg", "raw": "counts", "markers": "mm"}})
    with atomic_output(path / "recording.csv") as fh:
        fh.write(",".join(cols) + "\n")
        np.savetxt(fh, table, delimiter=",", fmt=fmts)
    with atomic_output(path / "meta.json") as fh:
        json.dump(meta, fh, indent=2, sort_keys=True)
    return path


def load_recording(path, calibration=None) -> Recording:
    """Read a recording directory; clear errors for unknown versions, missing columns, bad values.

    A glove calibration (``calibration``: a ``jaxhand.glove.SensorCalibration`` or its
    JSON file; by default the directory's own ``calibration.json``) is applied to the raw
    counts: a recording without angle columns gets ``q`` from it (``q_source`` says
    which), and one with both keeps the file's angles, the calibration kept beside them.
    """
    path = Path(path)
    meta_path, csv_path = path / "meta.json", path / "recording.csv"
    if not path.is_dir():
        raise RecordingError(f"{path}: not a recording directory")
    try:
        meta = json.loads(meta_path.read_text())
    except FileNotFoundError:
        raise RecordingError(f"{meta_path}: missing") from None
    except json.JSONDecodeError as e:
        raise RecordingError(f"{meta_path}:{e.lineno}: not valid JSON ({e.msg})") from None
    if meta.get("format") != FORMAT_NAME:
        raise RecordingError(f"{meta_path}: not a {FORMAT_NAME} file (format={meta.get('format')!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise RecordingError(f"{meta_path}: unknown format version {meta.get('version')!r} (this jaxhand reads {FORMAT_VERSION})")
    if not csv_path.exists():
        raise RecordingError(f"{csv_path}: missing")
    with open(csv_path, "rb") as fh:
        header = [h.strip() for h in fh.readline().decode("utf-8", "replace").strip().split(",")]
        expected = meta.get("columns", header)
        missing = [c for c in expected if c not in header]
        if missing:
            raise RecordingError(f"{csv_path}:1: missing columns {', '.join(missing[:4])}")
        if "time_s" not in header:
            raise RecordingError(f"{csv_path}:1: missing column time_s")
        rows = []
        marker_cols = set(marker_columns())
        nan_ok = np.array([h in marker_cols for h in header])
        for lineno, line in enumerate(fh, start=2):
            text = line.decode("utf-8", "replace").strip()
            if not text:
                continue
            parts = text.split(",")
            if len(parts) != len(header):
                raise RecordingError(f"{csv_path}:{lineno}: expected {len(header)} values, got {len(parts)} (truncated or corrupted)")
            try:
                vals = np.array([float(p) for p in parts])
            except ValueError:
                raise RecordingError(f"{csv_path}:{lineno}: not a number") from None
            bad = ~np.isfinite(vals) & ~(nan_ok & np.isnan(vals))
            if bad.any():
                raise RecordingError(f"{csv_path}:{lineno}: bad value in column {header[int(np.flatnonzero(bad)[0])]}")
            rows.append(vals)
    n_expected = meta.get("frames")
    if n_expected is not None and len(rows) != n_expected:
        raise RecordingError(f"{csv_path}:{len(rows) + 1}: file ends after {len(rows)} of {n_expected} frames (truncated)")
    table = np.array(rows).reshape(-1, len(header))
    col = {h: i for i, h in enumerate(header)}
    time = table[:, col["time_s"]]
    qcols = [f"{n}_deg" for n in JOINT_NAMES]
    q = np.radians(table[:, [col[c] for c in qcols]]) if all(c in col for c in qcols) else None
    rcols = [h for h in header if h.startswith("raw_")]
    raw = table[:, [col[c] for c in rcols]].astype(np.int64) if rcols else None
    if raw is not None and raw.size and (raw.min() < 0 or raw.max() > 255):
        raise RecordingError(f"{csv_path}: raw sensor values outside 0..255")
    mcols = marker_columns()
    markers = table[:, [col[c] for c in mcols]].reshape(-1, 5, 3) / 1000.0 if all(c in col for c in mcols) else None
    known = {"time_s", *qcols, *rcols, *mcols}
    labels = {h: table[:, col[h]].astype(np.int64) for h in header if h not in known}
    q_source = "file" if q is not None else ""
    from .glove._sensors import find_calibration

    calibration = find_calibration(calibration, path)
    if calibration is not None:
        if raw is None:
            raise RecordingError(f"{csv_path}: a glove calibration was given but the file has no raw_ columns")
        if calibration.n_sensors != raw.shape[1]:
            raise RecordingError(f"{csv_path}: the calibration is for {calibration.n_sensors} sensors, "
                                 f"the file has {raw.shape[1]}")
        if q is None:
            q, q_source = calibration.apply(raw), "calibration"
    return Recording(time, q, raw, markers, meta, path, labels or None, calibration, q_source)
