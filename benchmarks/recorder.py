"""Highest sustained recording rate: the recorder against the pty emulator.

Run: python benchmarks/recorder.py [--seconds 5]
For each requested rate the emulator streams for a few seconds; the table shows frames
sent, frames kept and dropped, side by side with a plain read loop (driver only, no disk)
as the baseline.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

from data_synth import GloveEmulator
from jaxhand.glove import CyberGlove, load_glove_session, record


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[100, 500, 1000, 2000, 4000])
    args = ap.parse_args(argv)
    print(f"{'rate Hz':>8s} {'sent':>7s} {'recorded':>9s} {'lost':>5s} {'rec Hz':>8s} {'driver-only Hz':>15s} {'ratio':>6s}")
    for rate in args.rates:
        with tempfile.TemporaryDirectory() as d:
            emu = GloveEmulator(n_sensors=22, speed=1.0).start()
            stop = threading.Event()
            threading.Timer(args.seconds, stop.set).start()
            s = record(emu.port, f"{d}/s", rate=rate, stop_event=stop, status_line=False)
            time.sleep(0.1)
            emu.stop()
            sent = sum(1 for x in emu.sent if x.data[:1] == b"S")
            kept = len(load_glove_session(s.path).raw)
            # baseline: the driver alone, no disk
            emu = GloveEmulator(n_sensors=22, speed=1.0).start()
            with CyberGlove(emu.port) as g:
                g.set_rate(rate)
                t = time.perf_counter()
                n = sum(1 for _ in g.stream(int(rate * min(args.seconds, 2))))
                drv = n / (time.perf_counter() - t)
            emu.stop()
            rec_hz = kept / s.elapsed_s
            lost = max(sent - kept, 0)
            print(f"{rate:8.0f} {sent:7d} {kept:9d} {lost:5d} {rec_hz:8.1f} {drv:15.1f} {rec_hz / drv:6.2f}")


if __name__ == "__main__":
    main()
