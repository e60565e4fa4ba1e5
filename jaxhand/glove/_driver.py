"""``CyberGlove``: a pyserial driver for CyberGlove I/II interface units.

``port`` is a device name (``/dev/ttyUSB0``, ``COM3``) or any pyserial URL. Commands use
the binary form (``G``, ``S``, ``?S``...) and, for numeric arguments, the ASCII form
(``t 1152 1\\r``), whose replies are the same.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np

from ._protocol import ERROR_CODES, Dropped, GloveErrorEvent, Record, RecordParser

try:  # a vanished pty or USB adapter raises termios.error (not an OSError) from tcflush/ioctl
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - Windows
    class _TermiosError(Exception):
        pass

_PORT_ERRORS = (OSError, TypeError, _TermiosError)

STOP_STREAM = b"\x03"
BASE_CLOCK_HZ = 115200


class GloveError(Exception):
    """Base class of the glove's errors."""


class GloveTimeout(GloveError):
    """The glove went silent: no reply within the timeout."""


class GloveDisconnected(GloveError):
    """The serial port went away (cable pulled, adapter unplugged)."""


class GloveUnplugged(GloveError):
    """The glove reported ``eg``: the glove is unplugged from its interface unit."""


class SampleRateTooFast(GloveError):
    """The glove reported ``es``: the sample period is shorter than it can sustain."""


class UnknownCommand(GloveError):
    """The glove answered ``e?`` to a command."""


class BadNumber(GloveError):
    """The glove answered ``en``: a numeric argument it does not accept."""


_ERRORS = {"glove_unplugged": GloveUnplugged, "sample_rate_too_fast": SampleRateTooFast,
           "unknown_command": UnknownCommand, "bad_number": BadNumber}


def sample_period(hz: float) -> int:
    """``w1`` of the glove's sample period ``w1 / 115200`` s nearest ``hz``. A rate the
    period cannot make within 1 % (above 115200 Hz, below 1.76 Hz, or between two periods
    at high rates) is refused, not silently changed."""
    if not (np.isfinite(hz) and hz > 0):
        raise ValueError(f"rate must be a positive number of Hz, got {hz!r}")
    w1 = round(BASE_CLOCK_HZ / hz)
    if not 1 <= w1 <= 65535 or abs(BASE_CLOCK_HZ / w1 - hz) > 0.01 * hz:
        near = BASE_CLOCK_HZ / min(max(w1, 1), 65535)
        raise ValueError(f"rate {hz:g} Hz: the glove's sample period (w1/115200 s) cannot make it within 1 % "
                         f"(nearest {near:.4g} Hz)")
    return w1


def error_for(code: str) -> GloveError:
    return _ERRORS.get(code, GloveError)(code)


class CyberGlove:
    """A CyberGlove on a serial port.

    Use as a context manager: streaming is always stopped and the port closed on exit.
    Counters ``dropped`` (corrupt records discarded) and ``garbage_bytes`` say what the
    parser threw away.
    """

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 1.0, query: bool = True):
        import serial

        self._serial_mod = serial
        try:
            self.ser = serial.serial_for_url(port, baudrate=baudrate, timeout=min(timeout, 0.05),
                                             bytesize=8, parity="N", stopbits=1, xonxoff=False, rtscts=False)
        except (serial.SerialException, OSError) as e:
            raise GloveDisconnected(f"cannot open {port}: {e}") from None
        self.port = port
        self.timeout = float(timeout)
        self.streaming = False
        self.timestamp_enabled = False
        self.status_enabled = False
        self.dropped = 0
        self.garbage_bytes = 0
        self.errors: list[str] = []
        self._n_sensors = None
        self._parser = None
        if query:
            self._n_sensors = self.sensor_count()
        self._parser = RecordParser(self._n_sensors or 22, False, False)

    # -- low level ----------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        try:
            self.ser.write(data)
            self.ser.flush()
        except (self._serial_mod.SerialException, *_PORT_ERRORS) as e:
            raise GloveDisconnected(f"{self.port}: {e}") from None

    def _read(self, n: int = 4096) -> bytes:
        try:
            return self.ser.read(max(1, min(n, self.ser.in_waiting or 1)))
        except (self._serial_mod.SerialException, *_PORT_ERRORS) as e:
            raise GloveDisconnected(f"{self.port}: {e}") from None

    def _reply(self, prefix: bytes) -> bytes:
        """Read bytes up to and including a 0x00 terminator; check the echo."""
        deadline = time.monotonic() + self.timeout
        buf = bytearray()
        while time.monotonic() < deadline:
            chunk = self._read(256)
            if not chunk:
                continue
            buf += chunk
            # skip anything before the echo (a stray 0x00 or the tail of a stopped stream)
            if buf[:1] == b"e" and len(buf) >= 3 and buf[2] == 0:
                raise error_for(ERROR_CODES.get(buf[1], "error"))
            k = buf.find(prefix)
            if k < 0:
                continue
            end = buf.find(b"\x00", k + len(prefix))
            if end >= 0:
                return bytes(buf[k + len(prefix):end])
        raise GloveTimeout(f"{self.port}: no reply to {prefix!r} within {self.timeout} s")

    def _command(self, cmd: bytes, echo: bytes | None = None) -> bytes:
        if self.streaming:
            self.stop_stream()
        self._write(cmd)
        return self._reply(echo if echo is not None else cmd[:1])

    # -- queries ------------------------------------------------------------------------
    def sensor_count(self) -> int:
        """18 or 22."""
        data = self._command(b"?S", b"?S")
        if len(data) != 1 or data[0] not in (18, 22):
            raise GloveError(f"unexpected sensor count reply {data!r}")
        self._n_sensors = data[0]
        if self._parser is not None:
            self._parser = RecordParser(self._n_sensors, self.timestamp_enabled, self.status_enabled)
        return self._n_sensors

    def is_right_handed(self) -> bool:
        data = self._command(b"?R", b"?R")
        return bool(data[:1] == b"\x01")

    def glove_status(self) -> int:
        """``?G``: bit0 initialised, bit1 plugged in."""
        data = self._command(b"?G", b"?G")
        return data[0] if data else 0

    def version(self) -> str:
        return self._command(b"V").decode("ascii", "replace").strip()

    def info(self) -> str:
        return self._command(b"i").decode("ascii", "replace").strip()

    def identity(self) -> dict:
        return {"port": self.port, "sensors": self._n_sensors, "right_handed": self.is_right_handed(),
                "version": self.version()}

    # -- settings -----------------------------------------------------------------------
    def set_sample_period(self, w1: int, w2: int = 1) -> float:
        """Sample period ``w1 * w2 / 115200`` s (``1152, 1`` is 100 Hz). Returns the rate in Hz."""
        if not (1 <= w1 <= 65535 and 1 <= w2 <= 65535):
            raise ValueError("w1 and w2 must be 1..65535")
        self._command(f"t {int(w1)} {int(w2)}\r".encode(), b"t")
        return BASE_CLOCK_HZ / (w1 * w2)

    def set_rate(self, hz: float) -> float:
        """The sample period nearest ``hz`` (Hz) with ``w2 = 1`` (``sample_period``); returns
        the rate it gives."""
        return self.set_sample_period(sample_period(hz), 1)

    def set_timestamp(self, on: bool) -> None:
        self._command(f"d {int(bool(on))}\r".encode(), b"d")
        self.timestamp_enabled = bool(on)
        self._parser = RecordParser(self._n_sensors, self.timestamp_enabled, self.status_enabled)

    def set_status_byte(self, on: bool) -> None:
        self._command(f"u {int(bool(on))}\r".encode(), b"u")
        self.status_enabled = bool(on)
        self._parser = RecordParser(self._n_sensors, self.timestamp_enabled, self.status_enabled)

    def set_filter(self, on: bool) -> None:
        self._command(f"f {int(bool(on))}\r".encode(), b"f")

    # -- records ------------------------------------------------------------------------
    def _handle(self, ev):
        if isinstance(ev, Record):
            self.errors.extend(ev.errors)
            return ev
        if isinstance(ev, Dropped):
            if ev.reason == "garbage between records":
                self.garbage_bytes += len(ev.data)
            else:
                self.dropped += 1
            return None
        if isinstance(ev, GloveErrorEvent):
            self.errors.append(ev.code)
            if ev.code in ("unknown_command", "bad_number"):
                raise error_for(ev.code)
        return None

    def read_record(self) -> Record:
        """One record (``G``). Corrupt replies are dropped and the read retried once."""
        if self.streaming:
            self.stop_stream()
        self._parser.expect("G")  # the answer to a single read; an S record here is garbage
        for _attempt in range(2):
            self._write(b"G")
            deadline = time.monotonic() + self.timeout
            while time.monotonic() < deadline:
                chunk = self._read()
                if not chunk:
                    continue
                for ev in self._parser.feed(chunk):
                    rec = self._handle(ev)
                    if rec is not None:
                        return rec
            self._parser.flush()
        raise GloveTimeout(f"{self.port}: no valid record within {self.timeout} s")

    def start_stream(self) -> None:
        self._parser.reset()
        self._parser.expect("S")  # a G record in the middle of a stream is garbage
        self._write(b"S")
        self.streaming = True

    def stop_stream(self) -> None:
        """Send 0x03 and discard the tail of the stream."""
        if not self.streaming:
            return
        self.streaming = False
        try:
            self._write(STOP_STREAM)
            end = time.monotonic() + 0.1
            while time.monotonic() < end:
                if not self._read():
                    break
            self.ser.reset_input_buffer()
        except (GloveDisconnected, self._serial_mod.SerialException, *_PORT_ERRORS):
            pass
        self._parser.reset()

    def stream(self, max_records: int | None = None) -> Iterator[Record]:
        """Yield records until ``max_records`` or until the caller stops iterating.

        Raises ``GloveTimeout`` when the glove is silent for ``timeout`` seconds and
        ``GloveDisconnected`` when the port goes away; streaming is stopped on exit.
        """
        self.start_stream()
        n = 0
        try:
            last = time.monotonic()
            while max_records is None or n < max_records:
                chunk = self._read()
                if not chunk:
                    if time.monotonic() - last > self.timeout:
                        raise GloveTimeout(f"{self.port}: glove silent for {self.timeout} s while streaming")
                    continue
                last = time.monotonic()
                for ev in self._parser.feed(chunk):
                    rec = self._handle(ev)
                    if rec is not None:
                        yield rec
                        n += 1
                        if max_records is not None and n >= max_records:
                            break
        finally:
            self.stop_stream()

    # -- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        try:
            self.stop_stream()
        finally:
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001 - closing a dead port must not raise
                pass

    def __enter__(self) -> "CyberGlove":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
