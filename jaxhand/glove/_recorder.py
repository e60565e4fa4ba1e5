"""Crash-safe recording of a CyberGlove session.

A session is a directory holding ``header.json`` (glove identity and settings, written
first), ``frames.csv`` (one line a record, appended and flushed at least every 0.25 s,
fsynced every 2 s), ``events.csv`` (start, disconnects, reconnects, stop), with a sensor
calibration ``calibration.json`` (copied in at the start, so the session carries the map
it was recorded with and ``load_glove_session`` applies it), and, after a clean stop,
``summary.json``. SIGKILL loses at most the last quarter second; SIGINT
and SIGTERM lose nothing that was received. A disconnect is survived by reopening the
port (the same session goes on, the ``segment`` column counts reconnections). An
existing session is never overwritten: a new name is chosen.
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

from ._driver import CyberGlove, GloveDisconnected, GloveError, GloveTimeout

FLUSH_EVERY_S = 0.25
FSYNC_EVERY_S = 2.0
SESSION_FORMAT = "jaxhand-glove-session"


def new_session_dir(out) -> Path:
    """``out`` if it does not exist or is empty, else ``out-2``, ``out-3``..."""
    out = Path(out)
    cand, k = out, 1
    while cand.exists() and (not cand.is_dir() or any(cand.iterdir())):
        k += 1
        cand = out.with_name(f"{out.name}-{k}")
    cand.mkdir(parents=True, exist_ok=True)
    return cand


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
                f.close()
            except (OSError, ValueError):
                pass


def record(port: str, out, rate: float = 100.0, minutes: float | None = None, max_frames: int | None = None,
           timestamp: bool = True, status: bool = True, reconnect: bool = True, reconnect_timeout: float = 30.0,
           baudrate: int = 115200, timeout: float = 1.0, status_line: bool = True, stop_event=None,
           calibration=None) -> RecordingSummary:
    """Record from the glove on ``port`` into a new session directory under ``out``.

    ``calibration`` (a ``SensorCalibration`` or the path of its JSON file) is checked
    against the glove's sensor count and saved into the session as ``calibration.json``.

    Stops after ``minutes`` or ``max_frames``, on SIGINT/SIGTERM (when called from the
    main thread), when ``stop_event`` is set, or when the glove stays away longer than
    ``reconnect_timeout``. Returns what was kept.
    """
    from ..io import SensorCalibration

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
    last_status = 0.0
    try:
        while not stop.is_set():
            try:
                glove = CyberGlove(port, baudrate=baudrate, timeout=timeout)
            except GloveError as e:
                if writer is None:
                    raise
                if not reconnect or time.monotonic() - gone_since > reconnect_timeout:
                    why["by"] = why["by"] or f"glove gone for {reconnect_timeout} s ({e})"
                    break
                time.sleep(0.1)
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
                        tmp = path / "header.json.part"
                        tmp.write_text(json.dumps(header, indent=2))
                        os.replace(tmp, path / "header.json")
                        writer = _Writer(path, n)
                        writer.event(0.0, "start", f"{n} sensors at {actual:.2f} Hz")
                    else:
                        glove.set_rate(rate)
                        glove.set_timestamp(timestamp)
                        glove.set_status_byte(status)
                        segment += 1
                        writer.event(time.monotonic() - t0, "reconnect", f"segment {segment}")
                    for rec in glove.stream():
                        t = time.monotonic() - t0
                        ts = "" if rec.timestamp is None else str(rec.timestamp)
                        st = "" if rec.status is None else str(rec.status)
                        writer.frame(f"{frame},{t:.6f},{segment},{ts},{st},{'|'.join(rec.errors)},"
                                     + ",".join(map(str, rec.raw)) + "\n")
                        frame += 1
                        for e in rec.errors:
                            summary.errors[e] = summary.errors.get(e, 0) + 1
                        if status_line and t - last_status >= 0.5:
                            last_status = t
                            sys.stderr.write(f"\rrecording: {frame} frames, {frame / max(t, 1e-9):7.1f} Hz, "
                                             f"{glove.dropped + summary.dropped} dropped, {t:7.1f} s   ")
                            sys.stderr.flush()
                        if stop.is_set() or (minutes is not None and t >= minutes * 60) or (
                                max_frames is not None and frame >= max_frames):
                            why["by"] = why["by"] or ("time limit" if minutes is not None and t >= minutes * 60 else
                                                      "frame limit" if max_frames and frame >= max_frames else "stop")
                            stop.set()
                            break
                    summary.dropped += glove.dropped
                    summary.garbage_bytes += glove.garbage_bytes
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
            writer.event(summary.elapsed_s, "stop", summary.stopped_by)
            writer.close()
            tmp = path / "summary.json.part"
            tmp.write_text(json.dumps(summary.to_dict(), indent=2))
            os.replace(tmp, path / "summary.json")
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if status_line:
            sys.stderr.write("\n")
    return summary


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
    from ..io import RecordingError, apply_calibration

    path = Path(path)
    try:
        header = json.loads((path / "header.json").read_text())
    except FileNotFoundError:
        raise RecordingError(f"{path / 'header.json'}: missing (not a glove session)") from None
    if header.get("format") != SESSION_FORMAT or header.get("version") != 1:
        raise RecordingError(f"{path / 'header.json'}: not a version-1 {SESSION_FORMAT}")
    text = (path / "frames.csv").read_text()
    lines = text.split("\n")
    truncated = bool(lines and lines[-1] != "")
    body = lines[1:-1] if truncated else lines[1:]
    body = [b for b in body if b]
    cols = lines[0].split(",")
    n = len([c for c in cols if c.startswith("raw_")])
    rows = []
    for k, line in enumerate(body, start=2):
        parts = line.split(",")
        if len(parts) != len(cols):
            raise RecordingError(f"{path / 'frames.csv'}:{k}: expected {len(cols)} values, got {len(parts)}")
        rows.append(parts)
    if rows:
        arr = np.array(rows, dtype=object)
        num = lambda c, fill: np.array([float(v) if v != "" else fill for v in arr[:, c]])  # noqa: E731
        raw = arr[:, 6:6 + n].astype(np.int64)
        frame, host_time, segment = num(0, -1).astype(int), num(1, np.nan), num(2, 0).astype(int)
        gts, st = num(3, -1).astype(np.int64), num(4, -1).astype(int)
        errors = [e.split("|") if e else [] for e in arr[:, 5]]
    else:
        raw = np.zeros((0, n), int)
        frame = segment = gts = st = np.zeros(0, int)
        host_time = np.zeros(0)
        errors = []
    summary = None
    if (path / "summary.json").exists():
        summary = json.loads((path / "summary.json").read_text())
    calibration, q = apply_calibration(calibration, raw, path, path / "frames.csv")
    return GloveSession(path, header, frame, host_time, segment, gts, st, errors, raw, truncated, summary,
                        calibration, q)
