"""The recording format: a directory with ``recording.csv`` and ``meta.json``.

Files hold degrees and millimetres, with the unit in each column name; arrays in the API
are radians and metres. Both files are written atomically; the loader names file and
line for anything it cannot read.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._names import FINGERS, JOINT_NAMES
from ._atomic import atomic_output
from ._calibration import apply_calibration
from ._errors import RecordingError
from ._postures import iter_posture_chunks

FORMAT_NAME = "jaxhand-recording"
FORMAT_VERSION = 1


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
        labels: integer columns (frame number in the source, phase, pinch finger...).
        extra: float angle columns the model has no joint for (``wrist_pitch``...),
            radians, stored as ``<name>_deg`` columns.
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
    extra: dict | None = None  # other measured angles the model has no joint for (wrist...), radians, by name

    @property
    def frames(self) -> int:
        return len(self.time)


def raw_columns(n: int) -> list[str]:
    return [f"raw_{i:02d}" for i in range(n)]


def marker_columns() -> list[str]:
    return [f"{f}_marker_{a}_mm" for f in FINGERS for a in "xyz"]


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
    for name, v in (rec.extra or {}).items():
        cols.append(f"{name}_deg")
        data.append(np.degrees(np.asarray(v, float))[:, None])
        fmts.append("%.17g")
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
    except UnicodeDecodeError:
        raise RecordingError(f"{meta_path}: not UTF-8 text") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT_NAME:
        raise RecordingError(f"{meta_path}: not a {FORMAT_NAME} file (format={meta.get('format')!r})")
    if meta.get("version") != FORMAT_VERSION:
        raise RecordingError(f"{meta_path}: unknown format version {meta.get('version')!r} (this jaxhand reads {FORMAT_VERSION})")
    if not csv_path.exists():
        raise RecordingError(f"{csv_path}: missing")
    with open(csv_path, "rb") as fh:
        header = [h.strip() for h in fh.readline().decode("utf-8", "replace").lstrip("\ufeff").strip().split(",")]
    expected = meta.get("columns", header)
    if not isinstance(expected, list) or not all(isinstance(c, str) for c in expected):
        raise RecordingError(f"{meta_path}: 'columns' must be a list of column names")
    missing = [c for c in expected if c not in header]
    if missing:
        raise RecordingError(f"{csv_path}:1: missing columns {', '.join(missing[:4])}")
    if "time_s" not in header:
        raise RecordingError(f"{csv_path}:1: missing column time_s")
    # the one reader of jaxhand's CSV tables; NaN (or an empty cell) only where a marker was occluded
    blocks = [rows for rows, _ in iter_posture_chunks(csv_path, on_error="stop", columns=tuple(header),
                                                      nan_ok=marker_columns())]
    rows = np.concatenate(blocks) if blocks else np.zeros((0, len(header)))
    n_expected = meta.get("frames")
    if n_expected is not None and (isinstance(n_expected, bool) or not isinstance(n_expected, int)):
        raise RecordingError(f"{meta_path}: 'frames' must be an integer, got {n_expected!r}")
    if n_expected is not None and len(rows) != n_expected:
        raise RecordingError(f"{csv_path}:{len(rows) + 1}: file ends after {len(rows)} of {n_expected} frames (truncated)")
    table = np.array(rows).reshape(-1, len(header))
    col = {h: i for i, h in enumerate(header)}
    time = table[:, col["time_s"]]
    qcols = [f"{n}_deg" for n in JOINT_NAMES]
    q = np.radians(table[:, [col[c] for c in qcols]]) if all(c in col for c in qcols) else None
    rcols = [h for h in header if h.startswith("raw_")]
    raw = table[:, [col[c] for c in rcols]] if rcols else None
    if raw is not None and raw.size:
        bad = np.flatnonzero(np.any((raw < 1) | (raw > 254) | (raw != np.round(raw)), axis=1))
        if bad.size:
            v = raw[bad[0]][(raw[bad[0]] < 1) | (raw[bad[0]] > 254) | (raw[bad[0]] != np.round(raw[bad[0]]))][0]
            raise RecordingError(f"{csv_path}:{bad[0] + 2}: raw value {v:g} is not a glove count (1..254)")
        raw = raw.astype(np.int64)
    back = np.flatnonzero(np.diff(time) < 0)
    if back.size:
        raise RecordingError(f"{csv_path}:{back[0] + 3}: time_s goes back ({time[back[0]]:g} s, then "
                             f"{time[back[0] + 1]:g} s)")
    mcols = marker_columns()
    markers = table[:, [col[c] for c in mcols]].reshape(-1, 5, 3) / 1000.0 if all(c in col for c in mcols) else None
    extra_cols = [h for h in header if h.endswith("_deg") and h not in qcols]
    extra = {h[:-4]: np.radians(table[:, col[h]]) for h in extra_cols}
    known = {"time_s", *qcols, *rcols, *mcols, *extra_cols}
    labels = {h: table[:, col[h]].astype(np.int64) for h in header if h not in known}
    q_source = "file" if q is not None else ""
    calibration, q_cal = apply_calibration(calibration, raw, path, csv_path)
    if q is None and q_cal is not None:
        q, q_source = q_cal, "calibration"
    return Recording(time, q, raw, markers, meta, path, labels or None, calibration, q_source, extra or None)


def load_session(path, calibration=None) -> dict:
    """A recording directory, or a session directory of recordings -> ``{name: Recording}``
    (sorted by name). Raises ``RecordingError`` naming the path when it is neither."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such directory")
    if (path / "meta.json").exists():
        return {path.name: load_recording(path, calibration)}
    subs = sorted(p for p in path.iterdir() if (p / "meta.json").exists()) if path.is_dir() else []
    if not subs:
        raise RecordingError(f"{path}: neither a recording nor a session of recordings")
    return {p.name: load_recording(p, calibration) for p in subs}


@dataclass(frozen=True)
class SessionPostures:
    """The joint angles of several sessions, pooled (``session_postures``).

    ``q`` is ``(N, 24)`` radians; ``groups`` ``(N,)`` holds each frame's value of the
    label asked for (``None`` without one); ``unmeasured`` maps each joint a layout did
    not measure to how it was filled; ``used`` and ``skipped`` name the recordings.
    """

    q: np.ndarray
    groups: np.ndarray | None
    unmeasured: dict
    used: list
    skipped: list


def session_postures(sessions, grasp: str | None = None, label: str | None = None) -> SessionPostures:
    """The joint angles of every recording in ``sessions`` (recording or session
    directories), pooled in order; recordings without angles, or that declare a grasp
    other than ``grasp``, are skipped. ``label`` groups the frames by a label the
    recordings carry in their metadata (``meta["labels"]``, e.g. ``"subject"``), or by
    recording with ``"recording"``; a recording without that label is an error."""
    if isinstance(sessions, (str, Path)):
        sessions = [sessions]
    qs, groups, unmeasured, used, skipped = [], [], {}, [], []
    for s in sessions:
        for name, r in load_session(s).items():
            declared = r.meta.get("grasp")
            if r.q is None or (grasp and declared and declared != grasp):
                skipped.append(name)
                continue
            if label:
                labels = r.meta.get("labels") or {}
                if label == "recording":
                    value = f"{Path(s).name}/{name}"
                elif label in labels:
                    value = labels[label]
                else:
                    raise RecordingError(f"{r.path}: has no label {label!r} (its labels: "
                                         f"{', '.join(labels) or 'none'}; 'recording' groups by recording)")
                groups += [value] * len(r.q)
            qs.append(r.q)
            used.append(name)
            unmeasured.update(r.meta.get("filled_joints") or {})
    if not qs:
        raise RecordingError(f"no recording{' of the ' + grasp + ' grasp' if grasp else ''} with joint angles in "
                             f"{', '.join(str(s) for s in sessions)}")
    return SessionPostures(np.concatenate(qs), np.array(groups) if label else None, unmeasured, used, skipped)
