"""Crash-safe recording of a CyberGlove session.

A session is a directory holding ``header.json`` (glove identity and settings, written
first), ``frames.csv`` (one line a record, appended and flushed at least every 0.25 s,
fsynced every 2 s), ``events.csv`` (start, disconnects, reconnects, stop), with a sensor
calibration ``calibration.json`` (copied in at the start, so the session carries the map
it was recorded with and ``load_glove_session`` applies it), and, after a clean stop,
``summary.json``. SIGKILL loses at most the last quarter second; SIGINT
and SIGTERM lose nothing that was received. A disconnect is survived by reopening the
port (the same session goes on, the ``segment`` column counts reconnections); a glove
that answers there with another sensor count, hand or version is not the one recorded
(a device name the system gave to another adapter): its frames are refused, an
``other_glove`` event says so, and the recorder waits for its own. An existing session
is never overwritten: a new name is chosen.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import atomic_output
from ._driver import CyberGlove, GloveDisconnected, GloveError, GloveTimeout, sample_period

FLUSH_EVERY_S = 0.25
FSYNC_EVERY_S = 2.0
SESSION_FORMAT = "jaxhand-glove-session"


CLAIM = ".jaxhand-session"  # created with O_EXCL: whoever creates it owns the directory


def new_session_dir(out) -> Path:
    """A new session directory: ``out`` if it does not exist or is empty, else ``out-2``,
    ``out-3``... Claimed atomically (a marker file created with ``O_EXCL``), so two
    recorders started together on one ``out`` always get two sessions."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    k = 1
    while True:
        cand = out if k == 1 else out.with_name(f"{out.name}-{k}")
        k += 1
        try:
            cand.mkdir()
        except FileExistsError:
            if not cand.is_dir():
                continue
        try:
            fd = os.open(cand / CLAIM, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            continue  # another recorder owns it
        os.close(fd)
        if any(p.name != CLAIM for p in cand.iterdir()):  # someone's files: not ours to write into
            os.unlink(cand / CLAIM)
            continue
        return cand


class _OtherGlove(GloveError):
    """A glove at the port that is not the one this session records."""


_SAME_GLOVE = ("sensors", "right_handed", "version")


def _check_same_glove(first: dict, now: dict) -> None:
    diff = [f"{k} {now.get(k)!r} (recorded: {first.get(k)!r})" for k in _SAME_GLOVE if now.get(k) != first.get(k)]
    if diff:
        raise _OtherGlove("another glove at the port: " + "; ".join(diff))


def _release_if_empty(path: Path) -> None:
    """Remove a claimed session directory that holds nothing but the claim (a failed start)."""
    try:
        if [p.name for p in path.iterdir()] == [CLAIM]:
            os.unlink(path / CLAIM)
            path.rmdir()
    except OSError:
        pass


@dataclass
class RecordingSummary:
    path: Path
    frames: int = 0
    dropped: int = 0
    garbage_bytes: int = 0
    segments: int = 1
    errors: dict = field(default_factory=dict)
    elapsed_s: float = 0.0
    stopped_by: str = ""

    def to_dict(self):
        return {"path": str(self.path), "frames": self.frames, "dropped_records": self.dropped,
                "garbage_bytes": self.garbage_bytes, "segments": self.segments, "errors": self.errors,
                "elapsed_s": round(self.elapsed_s, 3), "stopped_by": self.stopped_by}

    def line(self) -> str:
        rate = self.frames / self.elapsed_s if self.elapsed_s > 0 else 0.0
        return (f"kept {self.frames} frames in {self.path} ({rate:.1f} Hz over {self.elapsed_s:.1f} s, "
                f"{self.dropped} corrupt records dropped, {self.segments - 1} reconnections; stopped by {self.stopped_by})")


class _Writer:
    def __init__(self, path: Path, n_sensors: int):
        self.path = path
        self.fh = open(path / "frames.csv", "a", newline="")
        self.ev = open(path / "events.csv", "a", newline="")
        if self.fh.tell() == 0:
            cols = ["frame", "host_time_s", "segment", "glove_timestamp", "status", "errors"]
            cols += [f"raw_{i:02d}" for i in range(n_sensors)]
            self.fh.write(",".join(cols) + "\n")
        if self.ev.tell() == 0:
            self.ev.write("host_time_s,event,detail\n")
        self.last_flush = self.last_sync = time.monotonic()
        self.failed = False

    def frame(self, line: str) -> None:
        self.fh.write(line)
        now = time.monotonic()
        if now - self.last_flush >= FLUSH_EVERY_S:
            self.flush(now)

    def event(self, t: float, name: str, detail: str = "") -> None:
        self.ev.write(f"{t:.6f},{name},{detail.replace(',', ';')}\n")
        self.ev.flush()
        self.flush()

    def flush(self, now: float | None = None) -> None:
        now = now or time.monotonic()
        self.fh.flush()
        self.last_flush = now
        if now - self.last_sync >= FSYNC_EVERY_S:
            os.fsync(self.fh.fileno())
            self.last_sync = now

    def close(self) -> None:
        for f in (self.fh, self.ev):
            try:
                f.flush()
                os.fsync(f.fileno())
            except (OSError, ValueError):
                pass
            try:
                f.close()  # after a failed flush the buffer cannot be written: it is let go
            except (OSError, ValueError):
                pass


def record(port: str, out, rate: float = 100.0, minutes: float | None = None, max_frames: int | None = None,
           timestamp: bool = True, status: bool = True, reconnect: bool = True, reconnect_timeout: float = 30.0,
           baudrate: int = 115200, timeout: float = 1.0, status_line: bool = True, stop_event=None,
           calibration=None, on_frame=None) -> RecordingSummary:
    """Record from the glove on ``port`` into a new session directory under ``out``.

    ``calibration`` (a ``SensorCalibration`` or the path of its JSON file) is checked
    against the glove's sensor count and saved into the session as ``calibration.json``.

    ``on_frame(record) -> str | None``, if given, sees each ``Record`` after it is written
    (a live display: ``jaxhand record --live`` shows the fingertips); what it returns is
    appended to the status line. Recording never waits for it to fail twice: an exception
    in it is reported once and the callback is dropped, the recording goes on.

    Stops after ``minutes`` or ``max_frames``, on SIGINT/SIGTERM (when called from the
    main thread), when ``stop_event`` is set, or when the glove stays away longer than
    ``reconnect_timeout``. Returns what was kept.
    """
    from ..io import SensorCalibration

    for name, v, lo in (("rate", rate, 0.0), ("minutes", minutes, 0.0), ("max_frames", max_frames, 0),
                        ("timeout", timeout, 0.0), ("reconnect_timeout", reconnect_timeout, 0.0)):
        if v is not None and not (np.isfinite(v) and v > lo):
            raise ValueError(f"{name} must be positive, got {v!r}")
    sample_period(rate)  # a rate the glove cannot make fails before anything is created
    if calibration is not None and not isinstance(calibration, SensorCalibration):
        calibration = SensorCalibration.load(calibration)  # a bad file fails before anything is created
    path = new_session_dir(out)
    stop = stop_event or threading.Event()
    why = {"by": ""}
    old_handlers = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum, _frame):
            why["by"] = signal.Signals(signum).name
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            old_handlers[sig] = signal.signal(sig, on_signal)
    summary = RecordingSummary(path)
    writer = None
    t0 = time.monotonic()
    gone_since = t0  # when the glove last went away (reconnect_timeout counts from here)
    segment = 0
    frame = 0
    last_status = -1.0  # the status line's first write is the first frame's
    live = ""
    other_glove = ""

    def given_up(e) -> bool:
        """Whether to stop waiting for the glove (away too long, or no reconnecting); else wait a little."""
        if not reconnect or time.monotonic() - gone_since > reconnect_timeout:
            why["by"] = why["by"] or f"glove gone for {reconnect_timeout} s ({e})"
            return True
        time.sleep(0.1)
        return False

    try:
        while not stop.is_set():
            try:
                glove = CyberGlove(port, baudrate=baudrate, timeout=timeout)
            except GloveError as e:
                if writer is None:
                    raise
                if given_up(e):
                    break
                continue
            try:
                with glove:
                    n = glove._n_sensors
                    if writer is None:
                        if calibration is not None and calibration.n_sensors != n:
                            raise GloveError(f"the calibration is for a {calibration.n_sensors}-sensor glove; "
                                             f"this glove has {n} sensors")
                        identity = glove.identity()
                        actual = glove.set_rate(rate)
                        glove.set_timestamp(timestamp)
                        glove.set_status_byte(status)
                        header = {"format": SESSION_FORMAT, "version": 1, "glove": identity,
                                  "settings": {"rate_hz": actual, "timestamp": timestamp, "status_byte": status,
                                               "baudrate": baudrate},
                                  "started_unix": time.time(), "units": {"host_time": "s", "raw": "counts"}}
                        if calibration is not None:
                            calibration.save(path / "calibration.json")
                            header["calibration"] = "calibration.json"
                        with atomic_output(path / "header.json") as fh:
                            json.dump(header, fh, indent=2)
                        writer = _Writer(path, n)
                        writer.event(0.0, "start", f"{n} sensors at {actual:.2f} Hz")
                    else:
                        _check_same_glove(identity, glove.identity())
                        glove.set_rate(rate)
                        glove.set_timestamp(timestamp)
                        glove.set_status_byte(status)
                        segment += 1
                        other_glove = ""
                        writer.event(time.monotonic() - t0, "reconnect", f"segment {segment}")
                    for rec in glove.stream():
                        t = time.monotonic() - t0
                        ts = "" if rec.timestamp is None else str(rec.timestamp)
                        st = "" if rec.status is None else str(rec.status)
                        try:
                            writer.frame(f"{frame},{t:.6f},{segment},{ts},{st},{'|'.join(rec.errors)},"
                                         + ",".join(map(str, rec.raw)) + "\n")
                        except OSError as e:  # disk full, file too large, device gone: stop, keep what is there
                            why["by"] = f"write failed ({e.strerror or e}); frames up to the last flush are kept"
                            writer.failed = True
                            stop.set()
                            break
                        frame += 1
                        for e in rec.errors:
                            summary.errors[e] = summary.errors.get(e, 0) + 1
                        if on_frame is not None:
                            try:
                                live = on_frame(rec) or ""
                            except Exception as e:  # a display must never cost the recording
                                sys.stderr.write(f"\nlive display stopped: {type(e).__name__}: {e}\n")
                                on_frame, live = None, ""
                        if status_line and t - last_status >= 0.5:
                            last_status = t
                            sys.stderr.write(f"\rrecording: {frame} frames, {frame / max(t, 1e-9):7.1f} Hz, "
                                             f"{glove.dropped + summary.dropped} dropped, {t:7.1f} s"
                                             + (f"; {live}" if live else "") + "   ")
                            sys.stderr.flush()
                        if stop.is_set() or (minutes is not None and t >= minutes * 60) or (
                                max_frames is not None and frame >= max_frames):
                            why["by"] = why["by"] or ("time limit" if minutes is not None and t >= minutes * 60 else
                                                      "frame limit" if max_frames and frame >= max_frames else "stop")
                            stop.set()
                            break
                    summary.dropped += glove.dropped
                    summary.garbage_bytes += glove.garbage_bytes
            except _OtherGlove as e:
                if str(e) != other_glove:  # said once, not at every try
                    other_glove = str(e)
                    writer.event(time.monotonic() - t0, "other_glove", other_glove)
                if given_up(e):
                    break
            except (GloveDisconnected, GloveTimeout) as e:
                summary.dropped += glove.dropped
                summary.garbage_bytes += glove.garbage_bytes
                if writer is None:
                    raise
                writer.event(time.monotonic() - t0, "disconnect", str(e))
                if not reconnect:
                    why["by"] = f"disconnect ({e})"
                    break
                gone_since = time.monotonic()
    finally:
        summary.frames = frame
        summary.segments = segment + 1
        summary.elapsed_s = time.monotonic() - t0
        summary.stopped_by = why["by"] or "stop"
        if writer is not None:
            try:  # on a full disk these may fail too: the summary still comes back to the caller
                writer.event(summary.elapsed_s, "stop", summary.stopped_by)
            except OSError:
                pass
            writer.close()
            summary.frames = _frames_on_disk(path) if writer.failed else frame
            try:
                with atomic_output(path / "summary.json") as fh:
                    json.dump(summary.to_dict(), fh, indent=2)
            except OSError:
                pass
        else:
            _release_if_empty(path)
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if status_line:
            sys.stderr.write("\n")
    return summary


def _frames_on_disk(path: Path) -> int:
    """Complete frame lines in ``frames.csv`` (what a write failure left): what was kept."""
    try:
        with open(path / "frames.csv", "rb") as fh:
            data = fh.read()
    except OSError:
        return 0
    return max(data.count(b"\n") - 1, 0)


@dataclass
class GloveSession:
    """A recorded session loaded from disk (see ``load_glove_session``)."""

    path: Path
    header: dict
    frame: np.ndarray
    host_time: np.ndarray
    segment: np.ndarray
    glove_timestamp: np.ndarray  # -1 where disabled
    status: np.ndarray  # -1 where disabled
    errors: list
    raw: np.ndarray  # (N, n_sensors) int
    truncated_tail: bool
    summary: dict | None
    calibration: object = None  # the SensorCalibration applied, or None
    q: np.ndarray | None = None  # (N, 24) joint angles, radians, when a calibration was applied


def load_glove_session(path, calibration=None) -> GloveSession:
    """Load a recorder session; a final line cut by a crash is dropped (and reported).

    Joint angles ``.q`` (radians) come from ``calibration`` (a ``SensorCalibration`` or
    its file) or, by default, from the session's own ``calibration.json``; without
    either, ``.q`` is None and only the raw counts are returned.
    """
    from ..io import RecordingError, apply_calibration, read_json

    path = Path(path)
    if not (path / "header.json").exists():
        raise RecordingError(f"{path / 'header.json'}: missing (not a glove session)")
    header = read_json(path / "header.json", "glove session header")
    if not isinstance(header, dict) or header.get("format") != SESSION_FORMAT or header.get("version") != 1:
        raise RecordingError(f"{path / 'header.json'}: not a version-1 {SESSION_FORMAT}")
    frames_path = path / "frames.csv"
    try:
        data = frames_path.read_bytes()
    except OSError as e:
        raise RecordingError(f"{frames_path}: cannot read ({e.strerror or e})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise RecordingError(f"{frames_path}:{line}: not UTF-8 text") from None
    lines = text.split("\n")
    truncated = bool(lines and lines[-1] != "")
    body = lines[1:-1] if truncated else lines[1:]
    cols = lines[0].split(",")
    fixed = ["frame", "host_time_s", "segment", "glove_timestamp", "status", "errors"]
    n = len([c for c in cols if c.startswith("raw_")])
    if cols[:6] != fixed or cols[6:] != [f"raw_{i:02d}" for i in range(n)] or n not in (18, 22):
        raise RecordingError(f"{frames_path}:1: expected the columns {', '.join(fixed)}, raw_00... (18 or 22 "
                             f"sensors), got {lines[0][:80]!r}")
    rows = []
    for k, line in enumerate(body, start=2):
        if not line:
            continue
        parts = line.split(",")
        if len(parts) != len(cols):
            raise RecordingError(f"{frames_path}:{k}: expected {len(cols)} values, got {len(parts)}")
        try:
            raw_k = [int(v) for v in parts[6:]]
            t_k = float(parts[1])
            ints = [int(parts[0]), int(parts[2] or 0), int(parts[3] or -1), int(parts[4] or -1)]
        except ValueError:
            raise RecordingError(f"{frames_path}:{k}: not a number where a count or time belongs") from None
        if not all(1 <= v <= 254 for v in raw_k):
            bad = next(v for v in raw_k if not 1 <= v <= 254)
            raise RecordingError(f"{frames_path}:{k}: raw value {bad} outside the glove's 1..254")
        if not np.isfinite(t_k):
            raise RecordingError(f"{frames_path}:{k}: host time {parts[1]!r} is not a finite number of seconds")
        if rows and t_k < rows[-1][1]:
            raise RecordingError(f"{frames_path}:{k}: host time goes back ({rows[-1][1]:g} s, then {t_k:g} s)")
        rows.append((ints, t_k, parts[5], raw_k))
    if rows:
        frame = np.array([r[0][0] for r in rows], int)
        segment = np.array([r[0][1] for r in rows], int)
        gts = np.array([r[0][2] for r in rows], np.int64)
        st = np.array([r[0][3] for r in rows], int)
        host_time = np.array([r[1] for r in rows])
        errors = [r[2].split("|") if r[2] else [] for r in rows]
        raw = np.array([r[3] for r in rows], np.int64)
    else:
        raw = np.zeros((0, n), int)
        frame = segment = gts = st = np.zeros(0, int)
        host_time = np.zeros(0)
        errors = []
    summary = read_json(path / "summary.json", "glove session summary") if (path / "summary.json").exists() else None
    calibration, q = apply_calibration(calibration, raw, path, path / "frames.csv")
    return GloveSession(path, header, frame, host_time, segment, gts, st, errors, raw, truncated, summary,
                        calibration, q)
