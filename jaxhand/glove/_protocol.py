"""The CyberGlove serial protocol as a pure, incremental parser: bytes in, events out.

No I/O here: the driver, the emulator and the fuzz tests share it. Facts from
``../shared/docs/cyberglove-protocol.md``:

* record: head ``G`` (single read) or ``S`` (streaming), one byte per sensor (1..254),
  the 5-byte time stamp if enabled (flag byte, then 4 bytes least significant first; a
  byte that would be 0 is sent as 1 with bit i of the flag set), the status byte if
  enabled (bit 7 always set), optional error pairs (``es``, ``eg``), then 0x00;
* a record holding a 0 before its end is corrupt: it is dropped and the reader
  resynchronises on the next record head;
* error replies outside records: ``e?`` (unknown command), ``en`` (bad number).

Assumption (not in the notes): the time-stamp flag byte carries its four flags in bits
0-3 with bit 7 set, so it is never 0. The encoder here writes it that way.
"""

from __future__ import annotations

from dataclasses import dataclass, field

HEADS = (ord("G"), ord("S"))
ERROR_CODES = {ord("s"): "sample_rate_too_fast", ord("g"): "glove_unplugged", ord("?"): "unknown_command",
               ord("n"): "bad_number"}
STATUS_PLUGGED, STATUS_WRIST_SWITCH, STATUS_LIGHT, STATUS_ALWAYS = 0x01, 0x02, 0x04, 0x80


class ProtocolError(ValueError):
    """Bytes that cannot be encoded (or a parser used with impossible settings)."""


@dataclass(frozen=True)
class Record:
    """One glove record.

    Attributes:
        raw: sensor values, one per sensor in glove order, each 1..254.
        timestamp: glove time stamp (ticks) or None when disabled.
        status: status byte or None when disabled.
        errors: error codes carried by the record (``"glove_unplugged"``...).
        head: ``"G"`` or ``"S"``.
        data: the record's bytes as received (terminator included).
    """

    raw: tuple[int, ...]
    timestamp: int | None
    status: int | None
    errors: tuple[str, ...]
    head: str
    data: bytes

    @property
    def plugged(self) -> bool | None:
        return None if self.status is None else bool(self.status & STATUS_PLUGGED)


@dataclass(frozen=True)
class GloveErrorEvent:
    """An error reply outside a record (``e?``, ``en``, or a bare ``eg``/``es``)."""

    code: str
    data: bytes


@dataclass(frozen=True)
class Dropped:
    """Bytes discarded: a corrupt record (``reason``) or garbage between records."""

    reason: str
    data: bytes


@dataclass
class RecordParser:
    """Incremental parser: ``feed(chunk)`` returns the events completed by that chunk.

    The split points of the input never matter for the records and errors it yields, nor
    for the number of bytes it discards: feeding bytes one at a time gives the same
    records as feeding them all at once (tested by a property test); only the grouping
    of a run of garbage into ``Dropped`` events may differ.
    """

    n_sensors: int
    timestamp: bool = False
    status: bool = False
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def __post_init__(self):
        if self.n_sensors not in (18, 22):
            raise ProtocolError(f"a CyberGlove has 18 or 22 sensors, got {self.n_sensors}")

    @property
    def body_length(self) -> int:
        """Bytes after the head and before optional error pairs and the terminator."""
        return self.n_sensors + (5 if self.timestamp else 0) + (1 if self.status else 0)

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, chunk: bytes) -> list:
        self._buf.extend(chunk)
        events = []
        while True:
            ev, used = self._next()
            if used == 0:
                break
            del self._buf[:used]
            if ev is not None:
                events.append(ev)
        return events

    def flush(self) -> list:
        """Drop whatever incomplete bytes are buffered (e.g. after a stream stops)."""
        if not self._buf:
            return []
        ev = Dropped("incomplete record", bytes(self._buf))
        self._buf.clear()
        return [ev]

    def _next(self):
        buf = self._buf
        if not buf:
            return None, 0
        b0 = buf[0]
        if b0 == ord("e"):
            if len(buf) < 2:
                return None, 0
            if len(buf) >= 3 and buf[2] == 0:
                code = ERROR_CODES.get(buf[1], f"unknown_error_{buf[1]:02x}")
                return GloveErrorEvent(code, bytes(buf[:3])), 3
            if buf[1] in ERROR_CODES and len(buf) >= 3:
                return GloveErrorEvent(ERROR_CODES[buf[1]], bytes(buf[:2])), 2
            if len(buf) < 3:
                return None, 0
        if b0 not in HEADS:
            # garbage: skip to the next possible head (or error reply)
            k = 1
            while k < len(buf) and buf[k] not in HEADS and buf[k] != ord("e"):
                k += 1
            return Dropped("garbage between records", bytes(buf[:k])), k
        n = 1 + self.body_length
        # a 0 inside the fixed-length part: corrupt record, resynchronise after that 0
        for i in range(1, min(len(buf), n)):
            if buf[i] == 0:
                return Dropped("zero inside record", bytes(buf[: i + 1])), i + 1
        if len(buf) < n + 1:
            return None, 0
        # optional error pairs, then the terminator
        i = n
        errors = []
        while True:
            if i >= len(buf):
                return None, 0
            if buf[i] == 0:
                break
            if buf[i] == ord("e"):
                if i + 1 >= len(buf):
                    return None, 0
                if buf[i + 1] in ERROR_CODES:
                    errors.append(ERROR_CODES[buf[i + 1]])
                    i += 2
                    continue
            # anything else where the terminator belongs: the record is corrupt
            return Dropped("missing terminator", bytes(buf[: i])), i
        data = bytes(buf[: i + 1])
        sensors = data[1:1 + self.n_sensors]
        if any(v == 255 for v in sensors):
            return Dropped("sensor byte out of range", data), i + 1
        o = 1 + self.n_sensors
        ts = None
        if self.timestamp:
            flags = data[o]
            vals = [data[o + 1 + k] ^ ((flags >> k) & 1) for k in range(4)]
            ts = vals[0] | vals[1] << 8 | vals[2] << 16 | vals[3] << 24
            o += 5
        st = None
        if self.status:
            st = data[o]
            if not st & STATUS_ALWAYS:
                return Dropped("status byte without bit 7", data), i + 1
        return Record(tuple(sensors), ts, st, tuple(errors), chr(data[0]), data), i + 1


def encode_timestamp(ticks: int) -> bytes:
    """5 bytes: flag byte then 4 bytes LSB first, zeros escaped as 1 with the flag bit set."""
    ticks &= 0xFFFFFFFF
    flags = 0x80
    out = []
    for k in range(4):
        b = (ticks >> (8 * k)) & 0xFF
        if b == 0:
            flags |= 1 << k
            b = 1
        out.append(b)
    return bytes([flags, *out])


def encode_record(raw, head: str = "G", timestamp: int | None = None, status: int | None = None,
                  errors: tuple[str, ...] = ()) -> bytes:
    """The bytes the glove sends for one record."""
    raw = bytes(int(v) for v in raw)
    if any(v < 1 or v > 254 for v in raw):
        raise ProtocolError("sensor values must be 1..254")
    if head not in ("G", "S"):
        raise ProtocolError("head must be 'G' or 'S'")
    out = bytearray(head.encode())
    out += raw
    if timestamp is not None:
        out += encode_timestamp(timestamp)
    if status is not None:
        out.append(status | STATUS_ALWAYS)
    codes = {v: k for k, v in ERROR_CODES.items()}
    for e in errors:
        out += bytes([ord("e"), codes[e]])
    out.append(0)
    return bytes(out)
