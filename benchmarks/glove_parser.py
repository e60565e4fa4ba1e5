"""The glove parser on a million random strings, and on valid records behind random bursts.

Run: python benchmarks/glove_parser.py [--strings 1000000] [--seed 0]

1. Random strings (lengths 0..63, uniform bytes) through a streaming parser (22 sensors),
   without and with the time-stamp and status bytes: exceptions (must be 0), malformed
   records (a 0 before the end, wrong length, a byte out of range: must be 0), and false
   accepts per MB (random bytes that happen to form a valid record: the protocol has no
   checksum, so only the record's structure rejects them).
2. Valid records each behind a random burst (0..31 bytes): the share recovered (the
   parser before this one, which dropped everything up to the next zero after a failed
   record, lost 14 % of them); a record is lost only where a burst's own false head
   reaches into it.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxhand.glove import Record, RecordParser, encode_record


def random_strings(args, timestamp, status):
    rng = np.random.default_rng(args.seed)
    p = RecordParser(22, timestamp=timestamp, status=status, heads="S")
    accepts = malformed = nbytes = 0
    length = 1 + 22 + (5 if timestamp else 0) + (1 if status else 0) + 1
    t = time.perf_counter()
    for _ in range(args.strings):
        s = rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8).tobytes()
        nbytes += len(s)
        for e in p.feed(s):
            if isinstance(e, Record):
                accepts += 1
                if (len(e.data) - length) % 2 or 0 in e.data[:-1] or e.data[-1] != 0 or e.head != "S" \
                        or not all(1 <= v <= 254 for v in e.raw):
                    malformed += 1
    return accepts, malformed, nbytes, time.perf_counter() - t


def recovery(args, timestamp, status):
    """Share of valid records recovered when each follows a random burst of 0..31 bytes."""
    rng = np.random.default_rng(args.seed + 1)
    stream = bytearray()
    n = 20_000
    expected = set()
    for k in range(n):
        stream += rng.integers(0, 256, rng.integers(0, 32), dtype=np.uint8).tobytes()
        raw = tuple(int(v) for v in rng.integers(1, 255, 22))
        expected.add(raw)
        stream += encode_record(raw, "S", timestamp=k + 1 if timestamp else None, status=1 if status else None)
    p = RecordParser(22, timestamp=timestamp, status=status, heads="S")
    got = {e.raw for e in p.feed(bytes(stream)) if isinstance(e, Record)}
    return len(got & expected) / n  # records the bursts made up themselves are not counted


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--strings", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    print(f"{'record options':26s} {'strings':>9s} {'MB':>6s} {'exceptions':>10s} {'malformed':>9s} "
          f"{'false accepts':>13s} {'per MB':>7s} {'s':>6s}")
    for ts, stt in ((False, False), (False, True), (True, True)):
        label = f"time stamp {'on' if ts else 'off'}, status {'on' if stt else 'off'}"
        try:
            acc, bad, nb, sec = random_strings(args, ts, stt)
            exc = 0
        except Exception as e:  # noqa: BLE001 - counted and reported, never expected
            acc = bad = nb = sec = 0
            exc = 1
            print(f"exception: {e!r}")
        print(f"{label:26s} {args.strings:9d} {nb / 1e6:6.1f} {exc:10d} {bad:9d} {acc:13d} {acc / max(nb / 1e6, 1e-9):7.2f} "
              f"{sec:6.1f}")
    print()
    print(f"{'record options':26s} {'records recovered after a random burst':>40s}")
    for ts, stt in ((False, False), (True, True)):
        label = f"time stamp {'on' if ts else 'off'}, status {'on' if stt else 'off'}"
        print(f"{label:26s} {100 * recovery(args, ts, stt):38.2f} %")


if __name__ == "__main__":
    main()
