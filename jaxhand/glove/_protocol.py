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
0-3 with bit 7 set and bits 4-6 clear, so it is never 0. The encoder here writes it that
way and the parser rejects any other flag byte (and an escaped byte that is not 1).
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

    ``heads`` are the record heads it accepts: ``"S"`` while streaming, ``"G"`` for the
    answer to a single read (``expect``); a head the mode does not expect is garbage.
    Every candidate (an accepted head, or ``e`` for an error reply) is checked byte by
    byte as bytes arrive: sensor bytes 1..254, the time-stamp flag byte (bit 7 set,
    bits 4-6 clear, an escaped byte reads 1), the status byte (bit 7 set), error pairs,
    then the 0 terminator. A candidate that fails drops only the bytes up to the next
    possible head, where parsing restarts: garbage never costs a valid record that it
    does not overlap.

    Decisions are taken only once the bytes that decide them have arrived, so the split
    points of the input never matter for the records and errors it yields: feeding bytes
    one at a time gives the same records as feeding them all at once (tested by a
    property test); only the grouping of a run of garbage into ``Dropped`` events may
    differ.
    """

    n_sensors: int
    timestamp: bool = False
    status: bool = False
    heads: str = "GS"
    _buf: bytearray = field(default_factory=bytearray, repr=False)

    def __post_init__(self):
        if self.n_sensors not in (18, 22):
            raise ProtocolError(f"a CyberGlove has 18 or 22 sensors, got {self.n_sensors}")
        self.expect(self.heads)

    def expect(self, heads: str) -> None:
        """Accept records with these heads only: ``"S"`` while streaming, ``"G"`` for a single read."""
        if not heads or any(h not in "GS" for h in heads):
            raise ProtocolError(f"heads must be made of 'G' and 'S', got {heads!r}")
        self.heads = heads
        self._starts = frozenset(ord(h) for h in heads) | {ord("e")}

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

    def _skip(self, reason: str):
        """Drop from the failed candidate at 0 up to the next possible head (at least 1 byte)."""
        buf, k = self._buf, 1
        while k < len(buf) and buf[k] not in self._starts:
            k += 1
        return Dropped(reason, bytes(buf[:k])), k

    def _next(self):
        buf = self._buf
        if not buf:
            return None, 0
        b0 = buf[0]
        if b0 not in self._starts:
            return self._skip("garbage between records")
        if b0 == ord("e"):
            if len(buf) < 3:
                return None, 0
            if buf[2] == 0:
                code = ERROR_CODES.get(buf[1], f"unknown_error_{buf[1]:02x}")
                return GloveErrorEvent(code, bytes(buf[:3])), 3
            if buf[1] in ERROR_CODES:  # a bare error pair (``eg``, ``es``) outside a record
                return GloveErrorEvent(ERROR_CODES[buf[1]], bytes(buf[:2])), 2
            return self._skip("garbage between records")
        return self._record()

    def _record(self):
        buf = self._buf
        ns = self.n_sensors
        end = min(len(buf), 1 + ns)
        for i in range(1, end):  # sensor bytes: 1..254 (0 ends records, 255 is never sent)
            if buf[i] == 0:
                return self._skip("zero inside record")
            if buf[i] == 255:
                return self._skip("sensor byte out of range")
        o = 1 + ns
        if self.timestamp:
            if len(buf) > o:
                flags = buf[o]
                if not flags & 0x80 or flags & 0x70:
                    return self._skip("bad time-stamp flag byte")
                for k in range(4):
                    if len(buf) > o + 1 + k:
                        b = buf[o + 1 + k]
                        if b == 0 or ((flags >> k) & 1 and b != 1):
                            return self._skip("bad time-stamp byte")
            o += 5
        if self.status:
            if len(buf) > o:
                if buf[o] == 0:
                    return self._skip("zero inside record")
                if not buf[o] & STATUS_ALWAYS:
                    return self._skip("status byte without bit 7")
            o += 1
        if len(buf) <= o:
            return None, 0
        i, errors = o, []
        while True:  # optional error pairs, then the terminator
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
            return self._skip("missing terminator")
        data = bytes(buf[: i + 1])
        o = 1 + ns
        ts = None
        if self.timestamp:
            flags = data[o]
            vals = [data[o + 1 + k] ^ ((flags >> k) & 1) for k in range(4)]
            ts = vals[0] | vals[1] << 8 | vals[2] << 16 | vals[3] << 24
            o += 5
        st = data[o] if self.status else None
        return Record(tuple(data[1:1 + ns]), ts, st, tuple(errors), chr(data[0]), data), i + 1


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
