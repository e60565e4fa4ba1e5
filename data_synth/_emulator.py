"""``GloveEmulator``: a CyberGlove on a real pseudo-terminal.

Opens a pty pair (``os.openpty``), puts the slave in raw mode (so 0x03 is a byte, not
Ctrl-C) and answers the glove's command set from a thread, streaming records at the set
rate from a raw array (a recording, or a ``CyberGloveModel``'s output). Faults are
injected on demand: garbage bytes, a zero inside a record, a sensor byte of 255, the
glove unplugged (``eg``), a stall, a disconnect (the pty goes away; with ``link`` a
stable symlink goes with it and then points at a new one, as udev's by-id links do).

Emulated time can run faster than wall time (``speed``), so a minute at 100 Hz takes
seconds in a test; time stamps count emulated milliseconds.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

from jaxhand.glove import STATUS_ALWAYS, STATUS_LIGHT, STATUS_PLUGGED, encode_record

BASE_CLOCK_HZ = 115200
FAULTS = ("garbage", "zero", "bad_byte", "unplug", "replug", "stall", "disconnect")


@dataclass
class SentRecord:
    data: bytes
    index: int  # which source frame
    fault: str | None = None


@dataclass
class _Settings:
    period_w1: int = 1152
    period_w2: int = 1
    timestamp: bool = False
    status: bool = False
    filter: bool = True
    light: bool = False


class GloveEmulator:
    """An emulated CyberGlove on a pseudo-terminal. Use ``.port`` as the driver's port."""

    def __init__(self, raw=None, n_sensors: int = 22, right_handed: bool = True, speed: float = 1.0,
                 link: str | None = None, seed: int = 0, version: str = "CyberGlove emulator 1.0 (jaxhand)"):
        if n_sensors not in (18, 22):
            raise ValueError("n_sensors must be 18 or 22")
        if raw is None:
            rng = np.random.default_rng(seed)
            raw = np.clip(rng.normal(128, 30, (1000, n_sensors)), 1, 254).astype(np.uint8)
        raw = np.asarray(raw)
        if raw.ndim != 2 or raw.shape[1] != n_sensors or raw.min() < 1 or raw.max() > 254:
            raise ValueError(f"raw must be (N, {n_sensors}) values in 1..254")
        self.raw = raw.astype(np.uint8)
        self.n_sensors = n_sensors
        self.right_handed = right_handed
        self.speed = float(speed)
        if not (np.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a positive factor of emulated time per wall second, got {speed!r}")
        self.link = link
        self.version = version
        self.settings = _Settings()
        self.sent: list[SentRecord] = []
        self.commands: list[bytes] = []
        self._rng = np.random.default_rng(seed + 1)
        self._frame = 0
        self._streaming = False
        self._plugged = True
        self._pending: list[str] = []
        self._stall_until = 0.0
        self._emul_t = 0.0  # emulated seconds
        self._next_wall = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = None
        self._open_pty()

    # -- pty ------------------------------------------------------------------------------
    def _open_pty(self):
        # a symlink at the link path (ours, from a previous start) is replaced; anything else is refused
        if self.link and os.path.lexists(self.link) and not os.path.islink(self.link):
            raise ValueError(f"{self.link}: exists and is not a symlink; refusing to replace it with the "
                             "emulator's port link")
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.slave_name = os.ttyname(self._slave)
        if self.link:
            tmp = f"{self.link}.{os.getpid()}-{id(self):x}.tmp"
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link)

    def _close_pty(self):
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    @property
    def port(self) -> str:
        return self.link or self.slave_name

    @property
    def period_s(self) -> float:
        return self.settings.period_w1 * self.settings.period_w2 / BASE_CLOCK_HZ

    # -- control --------------------------------------------------------------------------
    def start(self) -> "GloveEmulator":
        self._thread = threading.Thread(target=self._run, name="glove-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        self._close_pty()
        self._remove_link()

    def _remove_link(self) -> None:
        if self.link and os.path.islink(self.link):
            os.unlink(self.link)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def inject(self, fault: str, seconds: float = 0.5) -> None:
        """Inject a fault: ``garbage``, ``zero``, ``bad_byte`` (next record), ``unplug`` /
        ``replug``, ``stall`` (silence for ``seconds`` of wall time), ``disconnect`` (the
        pty goes away for ``seconds``; with ``link`` a new one appears behind it)."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; expected one of {', '.join(FAULTS)}")
        with self._lock:
            if fault == "unplug":
                self._plugged = False
            elif fault == "replug":
                self._plugged = True
            elif fault == "stall":
                self._stall_until = time.monotonic() + seconds
            elif fault == "disconnect":
                self._pending.append(f"disconnect:{seconds}")
            else:
                self._pending.append(fault)

    @property
    def valid_sent(self) -> list[SentRecord]:
        """Records sent intact (what a correct reader must deliver)."""
        return [r for r in self.sent if r.fault in (None, "unplug")]

    # -- the glove --------------------------------------------------------------------------
    def _status_byte(self) -> int:
        return STATUS_ALWAYS | (STATUS_PLUGGED if self._plugged else 0) | (STATUS_LIGHT if self.settings.light else 0)

    def _make_record(self, head: str) -> bytes:
        i = self._frame % len(self.raw)
        self._frame += 1
        s = self.settings
        ts = int(round(self._emul_t * 1000)) if s.timestamp else None
        st = self._status_byte() if s.status else None
        errors = () if self._plugged else ("glove_unplugged",)
        data = encode_record(self.raw[i], head, ts, st, errors)
        fault = None if self._plugged else "unplug"
        if self._pending and self._pending[0] in ("zero", "bad_byte", "garbage"):
            fault = self._pending.pop(0)
            if fault == "zero":
                k = 1 + int(self._rng.integers(self.n_sensors))
                data = data[:k] + b"\x00" + data[k + 1:]
            elif fault == "bad_byte":
                k = 1 + int(self._rng.integers(self.n_sensors))
                data = data[:k] + b"\xff" + data[k + 1:]
            else:  # garbage before an intact record
                junk = bytes(int(v) for v in self._rng.integers(1, 255, 7) if v not in (ord("G"), ord("S"), ord("e")))
                self.sent.append(SentRecord(junk, -1, "garbage-bytes"))
                self._write(junk)
                fault = None
        self.sent.append(SentRecord(data, i, fault))
        return data

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            os.write(self._master, data)
        except OSError:
            pass

    def _reply(self, data: bytes) -> None:
        self._write(data + b"\x00")

    def _handle_commands(self, buf: bytearray) -> None:
        while buf:
            c = buf[0]
            if c == 0x03:
                self._streaming = False
                del buf[:1]
            elif c in (0x09, 0x12):  # re-initialise / reboot
                self.settings = _Settings()
                self._streaming = False
                del buf[:1]
            elif c == ord("G"):
                del buf[:1]
                self._write(self._make_record("G"))
            elif c == ord("S"):
                del buf[:1]
                self._streaming = True
                self._next_wall = time.monotonic()
            elif c == ord("?"):
                if len(buf) < 2:
                    return
                q = buf[1]
                del buf[:2]
                if q == ord("S"):
                    self._reply(b"?S" + bytes([self.n_sensors]))
                elif q == ord("R"):
                    self._reply(b"?R" + bytes([1 if self.right_handed else 0]))
                elif q == ord("G"):
                    self._reply(b"?G" + bytes([0x01 | (0x02 if self._plugged else 0)]))
                else:
                    self._reply(b"e?")
            elif c == ord("V"):
                del buf[:1]
                self._reply(b"V" + self.version.encode())
            elif c == ord("i"):
                del buf[:1]
                self._reply(b"i" + f"{self.n_sensors}-sensor {'right' if self.right_handed else 'left'}".encode())
            elif c in (ord("D"), ord("U"), ord("F"), ord("L")):
                if len(buf) < 2:
                    return
                v = bool(buf[1])
                name = chr(c)
                del buf[:2]
                self._set(name.lower(), [int(v)])
                self._reply(name.encode())
            elif chr(c) in "tdufl":
                end = buf.find(b"\r")
                if end < 0:
                    return
                text = bytes(buf[:end]).decode("ascii", "replace")
                del buf[: end + 1]
                try:
                    args = [int(x) for x in text[1:].split()]
                except ValueError:
                    self._reply(b"en")
                    continue
                if self._set(text[0], args):
                    self._reply(text[0].encode())
                else:
                    self._reply(b"en")
            else:
                del buf[:1]
                self._reply(b"e?")

    def _set(self, name: str, args: list[int]) -> bool:
        s = self.settings
        if name == "t":
            if len(args) != 2 or not all(1 <= a <= 65535 for a in args):
                return False
            s.period_w1, s.period_w2 = args
            return True
        if len(args) != 1 or args[0] not in (0, 1):
            return False
        setattr(s, {"d": "timestamp", "u": "status", "f": "filter", "l": "light"}[name], bool(args[0]))
        return True

    def _run(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            with self._lock:
                pending_disconnect = next((p for p in self._pending if p.startswith("disconnect")), None)
                if pending_disconnect:
                    self._pending.remove(pending_disconnect)
            if pending_disconnect:
                self._streaming = False
                self._close_pty()
                # the link goes too, as udev removes a by-id link: a stale one would point at a
                # pts number the kernel hands to the next pty opened, another program's
                self._remove_link()
                time.sleep(float(pending_disconnect.split(":")[1]))
                if self._stop.is_set():
                    return
                self._open_pty()
                buf.clear()
                continue
            timeout = 0.005
            if self._streaming:
                timeout = max(0.0, min(timeout, self._next_wall - time.monotonic()))
            try:
                r, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                return
            if r:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
                if data:
                    self.commands.append(data)
                    buf += data
                    with self._lock:
                        self._handle_commands(buf)
            now = time.monotonic()
            if self._streaming and now >= self._next_wall and now >= self._stall_until:
                with self._lock:
                    # catch up without bursts larger than a few records
                    for _ in range(4):
                        if now < self._next_wall:
                            break
                        self._emul_t += self.period_s
                        self._write(self._make_record("S"))
                        self._next_wall += self.period_s / self.speed
                    if now - self._next_wall > 1.0:
                        self._next_wall = now
            elif self._streaming and now < self._stall_until:
                self._next_wall = self._stall_until
