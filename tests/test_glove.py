import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from data_synth import CyberGloveModel, GloveEmulator
from jaxhand.glove import (
    CyberGlove,
    Dropped,
    GloveDisconnected,
    GloveError,
    GloveTimeout,
    Record,
    RecordParser,
    SensorCalibration,
    calibration_from_gains,
    with_gains,
    encode_record,
    encode_timestamp,
    load_glove_session,
    record,
)
from jaxhand.glove._protocol import GloveErrorEvent


def _parse_all(parser, data, splits=()):
    out, last = [], 0
    for s in sorted(splits) + [len(data)]:
        out += parser.feed(data[last:s])
        last = s
    return out


# --- the pure parser ------------------------------------------------------------------

def test_record_lengths_match_the_protocol():
    assert len(encode_record([100] * 18)) == 20
    assert len(encode_record([100] * 22)) == 24
    assert len(encode_record([100] * 22, timestamp=5, status=1)) == 24 + 6


@given(st.integers(0, 2**32 - 1))
def test_timestamp_zero_escaping_round_trip(ticks):
    ts = encode_timestamp(ticks)
    assert 0 not in ts
    p = RecordParser(18, timestamp=True)
    (rec,) = p.feed(encode_record([7] * 18, timestamp=ticks))
    assert rec.timestamp == ticks


def test_error_pairs_and_replies():
    p = RecordParser(22, status=True)
    evs = p.feed(encode_record([9] * 22, "S", status=0, errors=("glove_unplugged",)) + b"e?\x00")
    assert isinstance(evs[0], Record) and evs[0].errors == ("glove_unplugged",) and evs[0].plugged is False
    assert isinstance(evs[1], GloveErrorEvent) and evs[1].code == "unknown_command"


def test_zero_inside_record_dropped_and_resynchronised():
    good = encode_record(list(range(1, 19)))
    bad = bytearray(encode_record([5] * 18))
    bad[4] = 0
    evs = RecordParser(18).feed(good + bytes(bad) + good)
    kinds = [type(e).__name__ for e in evs]
    assert kinds.count("Record") == 2 and any(isinstance(e, Dropped) and e.reason == "zero inside record" for e in evs)


_valid_records = st.lists(st.lists(st.integers(1, 254), min_size=18, max_size=18), min_size=1, max_size=6)


@given(records=_valid_records, garbage=st.lists(st.binary(max_size=30), min_size=7, max_size=7),
       splits=st.lists(st.integers(0, 400), max_size=8))
def test_fuzz_parser_recovers_valid_records_around_garbage(records, garbage, splits):
    """Arbitrary bytes never make the parser raise, yield out-of-range bytes, or lose the
    valid records that follow a terminator."""
    stream = bytearray()
    expected = []
    for i, r in enumerate(records):
        # garbage is terminated by 0x00 so the next record head starts clean
        stream += garbage[i] + b"\x00"
        stream += encode_record(r)
        expected.append(tuple(r))
    stream += garbage[-1]
    p = RecordParser(18)
    evs = _parse_all(p, bytes(stream), [s for s in splits if s <= len(stream)])
    recs = [e for e in evs if isinstance(e, Record)]
    for r in recs:
        assert all(1 <= v <= 254 for v in r.raw)
    got = [r.raw for r in recs]
    # every valid record appears, in order (garbage may add records of its own only if it
    # happens to encode one, which is itself a valid record)
    it = iter(got)
    assert all(any(g == e for g in it) for e in expected)


@given(st.binary(max_size=600), st.lists(st.integers(0, 600), max_size=10))
def test_fuzz_parser_on_arbitrary_bytes(data, splits):
    p = RecordParser(22, timestamp=True, status=True)
    a = _parse_all(p, data, [s for s in splits if s <= len(data)])
    b = RecordParser(22, timestamp=True, status=True).feed(data)
    # split points never change the records or errors, nor how many bytes are discarded
    # (only how a run of garbage is grouped into Dropped events)
    keep = lambda evs: [(type(e), getattr(e, "data", None)) for e in evs if not isinstance(e, Dropped)]  # noqa: E731
    assert keep(a) == keep(b)
    dropped = lambda evs: sum(len(e.data) for e in evs if isinstance(e, Dropped))  # noqa: E731
    assert dropped(a) == dropped(b)
    for e in a:
        assert isinstance(e, (Record, Dropped, GloveErrorEvent))
        if isinstance(e, Record):
            assert all(1 <= v <= 254 for v in e.raw)


# --- driver against the emulator on a real pseudo-terminal ----------------------------

@pytest.mark.parametrize("n", [18, 22])
@pytest.mark.parametrize("ts, status", [(False, False), (True, True)])
def test_driver_single_records_and_identity(n, ts, status):
    with GloveEmulator(n_sensors=n, seed=n) as emu, CyberGlove(emu.port, timeout=1.0) as g:
        assert g.sensor_count() == n and g.is_right_handed() and "emulator" in g.version()
        g.set_timestamp(ts)
        g.set_status_byte(status)
        got = []
        for _ in range(3):
            r = g.read_record()
            assert len(r.raw) == n and (r.timestamp is not None) == ts and (r.status is not None) == status
            got.append(r)
        assert [r.data for r in got] == [s.data for s in emu.sent[-3:]]  # byte for byte
        assert [r.raw for r in got] == [tuple(emu.raw[i]) for i in range(3)]


@pytest.mark.slow
@pytest.mark.parametrize("n, ts", [(18, False), (22, True)])
def test_stream_a_minute_at_100hz_byte_for_byte(n, ts):
    # what is checked is the bytes, not the silence detection (test_every_fault_...): a
    # timeout of 5 s, since on an overloaded 2-core run the emulator's thread went
    # unscheduled for over 1 s (a fresh-clone run of this session failed so)
    with GloveEmulator(n_sensors=n, speed=12.0, seed=3) as emu, CyberGlove(emu.port, timeout=5.0) as g:
        g.set_rate(100)
        g.set_timestamp(ts)
        g.set_status_byte(ts)
        recs = list(g.stream(6000))
    sent = [s.data for s in emu.sent if s.data[:1] == b"S"][: len(recs)]
    assert len(recs) == 6000
    assert [r.data for r in recs] == sent  # byte for byte
    if ts:
        stamps = np.array([r.timestamp for r in recs])
        assert np.all(np.diff(stamps) == 10)  # 100 Hz in emulated ms
        assert stamps[-1] - stamps[0] == 59990


def test_every_fault_is_detected_and_handled():
    with GloveEmulator(n_sensors=22, speed=5.0, seed=5) as emu, CyberGlove(emu.port, timeout=0.4) as g:
        g.set_status_byte(True)
        got = []
        it = g.stream()
        for k, rec in enumerate(it):
            got.append(rec)
            if k == 20:
                emu.inject("zero")
                emu.inject("bad_byte")
                emu.inject("garbage")
            if k == 40:
                emu.inject("unplug")
            if k == 60:
                emu.inject("replug")
            if k == 80:
                emu.inject("stall", 1.0)
                break
        # the records still in the port's buffer when the stall begins count too: on a
        # loaded machine the reader can lag the emulator by more than 20 records
        with pytest.raises(GloveTimeout):
            for rec in g.stream():
                got.append(rec)
        assert g.dropped >= 2 and g.garbage_bytes > 0
        assert any("glove_unplugged" in r.errors and r.plugged is False for r in got)
        valid = [s.data for s in emu.valid_sent if s.data[:1] == b"S"]
        assert all(r.data in valid for r in got)  # nothing corrupt delivered
    with GloveEmulator(n_sensors=18, speed=5.0) as emu, CyberGlove(emu.port, timeout=0.5) as g:
        emu.inject("disconnect", 5.0)
        with pytest.raises((GloveDisconnected, GloveTimeout)):
            for _ in g.stream():
                pass


def test_bad_command_reply_and_unopenable_port(tmp_path):
    with GloveEmulator(n_sensors=18) as emu, CyberGlove(emu.port) as g:
        g._write(b"Z")
        with pytest.raises(Exception, match="unknown_command"):
            g._reply(b"Z")
    with pytest.raises(GloveDisconnected, match="cannot open"):
        CyberGlove(str(tmp_path / "nope"))


def _wait_for(cond, seconds):
    """Poll ``cond`` until it holds or ``seconds`` pass (the caller asserts what it needs)."""
    deadline = time.monotonic() + seconds
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_emulated_disconnect_removes_the_link_while_the_glove_is_away(tmp_path):
    # udev removes a by-id link when its device goes; a stale link would point at a pts
    # number the kernel hands to the next pty opened (another test's emulator, in another
    # worker), and a reconnecting reader would record that glove's frames
    link = str(tmp_path / "glove")
    with GloveEmulator(n_sensors=22, link=link) as emu:
        assert os.path.realpath(link) == emu.slave_name
        emu.inject("disconnect", 0.6)
        _wait_for(lambda: not os.path.lexists(link), 2.0)
        assert not os.path.lexists(link)
        _wait_for(lambda: os.path.lexists(link), 2.0)
        assert os.path.realpath(link) == emu.slave_name
    assert not os.path.lexists(link)


# --- the recorder -------------------------------------------------------------------------

def _record_during(emu, out, faults):
    """Record from ``emu`` while ``faults(stop)`` runs in a thread (it sets ``stop`` to end)."""
    stop = threading.Event()
    threading.Thread(target=faults, args=(stop,), daemon=True).start()
    try:
        return record(emu.port, out, stop_event=stop, status_line=False, timeout=0.3)
    finally:
        emu.stop()


def _assert_sent_intact_in_order(sess, emu):
    """Every recorded frame is one the emulator streamed intact, in the order it sent them."""
    sent = [tuple(x.data[1:1 + emu.n_sensors]) for x in emu.valid_sent if x.data[:1] == b"S"]
    pos = 0
    for got in (tuple(r) for r in sess.raw):
        pos = sent.index(got, pos) + 1


def test_recorder_survives_disconnect_and_never_overwrites(tmp_path):
    emu = GloveEmulator(n_sensors=22, speed=1.0, link=str(tmp_path / "glove"), seed=2).start()

    def faults(stop):
        time.sleep(0.5)
        emu.inject("disconnect", 0.4)
        time.sleep(1.2)
        stop.set()

    s = _record_during(emu, tmp_path / "sess", faults)
    sess = load_glove_session(s.path)
    # the injected unplugging gives at least one reconnection; on a loaded machine a read
    # can also pass the 0.3 s timeout and count as another, so the segments are 0..k, k >= 1,
    # one reconnect event each, numbered in order
    k = s.segments - 1
    assert s.frames == len(sess.raw) > 50 and k >= 1 and set(sess.segment) == set(range(k + 1))
    assert np.all(np.diff(sess.segment) >= 0)
    events = (s.path / "events.csv").read_text()
    assert "disconnect" in events and events.count(",reconnect,") == k
    _assert_sent_intact_in_order(sess, emu)
    # a second session goes to a new directory
    emu2 = GloveEmulator(n_sensors=22, speed=5.0).start()
    try:
        s2 = record(emu2.port, tmp_path / "sess", max_frames=20, status_line=False)
    finally:
        emu2.stop()
    assert s2.path != s.path and s2.path.name == "sess-2" and len(load_glove_session(s.path).raw) == s.frames


def test_recorder_refuses_another_glove_at_its_port(tmp_path):
    # while this glove is away, a left-handed one answers at the same port: its frames are
    # not this session's
    link = str(tmp_path / "glove")
    emu = GloveEmulator(n_sensors=22, speed=1.0, link=link, seed=2).start()
    other = []

    def session_events():
        sessions = list(tmp_path.glob("sess*/events.csv"))
        return sessions[0].read_text() if sessions else ""

    def faults(stop):
        time.sleep(0.5)
        emu.inject("disconnect", 4.0)
        _wait_for(lambda: not os.path.lexists(link), 2.0)
        other.append(GloveEmulator(n_sensors=22, right_handed=False, speed=1.0, link=link, seed=5).start())
        _wait_for(lambda: ",other_glove," in session_events(), 3.0)  # the recorder has met it
        other[0].stop()
        _wait_for(lambda: ",reconnect," in session_events(), 10.0)  # and found its own glove again
        time.sleep(0.5)
        stop.set()

    try:
        s = _record_during(emu, tmp_path / "sess", faults)
    finally:
        for o in other:
            o.stop()
    events = (s.path / "events.csv").read_text()
    assert events.count(",other_glove,") >= 1 and "right_handed False (recorded: True)" in events
    assert other[0].commands and not any(x.data[:1] == b"S" for x in other[0].sent)  # asked, never streamed
    sess = load_glove_session(s.path)
    _assert_sent_intact_in_order(sess, emu)
    assert s.segments >= 2 and sess.segment[-1] == s.segments - 1


def _recorder_process(port, out):
    code = ("import sys; from jaxhand.cli import main; "
            f"sys.exit(main(['record', '--port', {port!r}, '--out', {str(out)!r}, '--json']))")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT, signal.SIGTERM])
def test_killed_recorder_leaves_a_loadable_file(tmp_path, sig):
    rng = np.random.default_rng(int(sig))
    with GloveEmulator(n_sensors=18, speed=1.0, seed=int(sig)) as emu:
        proc = _recorder_process(emu.port, tmp_path / "s")
        deadline = time.time() + 60
        while not (tmp_path / "s" / "frames.csv").exists() and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(1.5 + rng.uniform(0, 1.0))
        n_sent_at_signal = sum(1 for x in emu.sent if x.data[:1] == b"S")
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    sess = load_glove_session(tmp_path / "s")
    sent = [tuple(x.data[1:19]) for x in emu.sent if x.data[:1] == b"S"]
    got = [tuple(r) for r in sess.raw]
    assert got == sent[: len(got)]  # a prefix of what was sent, byte for byte
    if sig == signal.SIGKILL:
        # flushed at least every 0.25 s: at most ~0.35 s of frames (100 Hz) lost
        assert len(got) >= n_sent_at_signal - 40
    else:
        assert proc.returncode == 0, err
        assert len(got) >= n_sent_at_signal - 5  # only what was still in flight
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["frames"] == len(got) and summary["stopped_by"] in ("SIGINT", "SIGTERM")


# --- raw -> angles ------------------------------------------------------------------------

def test_sensor_calibration_applies_the_true_inverse(tmp_path):
    model = CyberGloveModel(22, seed=4, noise_counts=0)
    K, b = model.affine_inverse()
    cal = SensorCalibration(K[:24], b[:24], model.sensor_names)
    rng = np.random.default_rng(0)
    q = rng.uniform(0, 0.5, (50, 24))
    raw = model.to_raw(q)
    np.testing.assert_allclose(cal.apply(raw), model.to_angles(raw)[0])
    cal.save(tmp_path / "cal.json")
    cal2 = SensorCalibration.load(tmp_path / "cal.json")
    np.testing.assert_allclose(cal2.apply(raw), cal.apply(raw), atol=1e-12)
    with pytest.raises(ValueError, match="sensor values"):
        cal.apply(raw[:, :18])


def test_recorder_saves_the_calibration_and_loaders_apply_it(tmp_path):
    model = CyberGloveModel(22, seed=4, noise_counts=0)
    cal = calibration_from_gains(22, model.gains, model.offsets, model.thumb_cross)
    cal.save(tmp_path / "cal.json")
    with GloveEmulator(n_sensors=22, speed=5.0, seed=3) as emu:
        with pytest.raises(GloveError, match="18-sensor"):
            record(emu.port, tmp_path / "wrong", max_frames=5, status_line=False,
                   calibration=calibration_from_gains(18, model.gains[:18], model.offsets[:18]))
        s = record(emu.port, tmp_path / "sess", max_frames=40, status_line=False, calibration=tmp_path / "cal.json")
    sess = load_glove_session(s.path)
    assert json.loads((s.path / "header.json").read_text())["calibration"] == "calibration.json"
    np.testing.assert_allclose(sess.q, cal.apply(sess.raw), atol=1e-12)
    assert sess.q.shape == (s.frames, 24) and sess.calibration.rules == cal.rules
    # an explicit calibration overrides the session's own; a mismatched one is refused
    other = calibration_from_gains(22, 2 * model.gains, model.offsets, model.thumb_cross)
    np.testing.assert_allclose(load_glove_session(s.path, calibration=other).q, other.apply(sess.raw))
    with pytest.raises(ValueError, match="18 sensors"):
        load_glove_session(s.path, calibration=calibration_from_gains(18, model.gains[:18], model.offsets[:18]))
    # recordings: raw-only files get their angles from calibration.json beside them
    from jaxhand import Recording, load_recording, write_recording

    raw = model.to_raw(np.random.default_rng(0).uniform(0, 0.5, (30, 24)))
    write_recording(tmp_path / "rec", Recording(np.arange(30) / 100.0, None, raw, None, {}))
    assert load_recording(tmp_path / "rec").q is None
    cal.save(tmp_path / "rec" / "calibration.json")
    rec = load_recording(tmp_path / "rec")
    assert rec.q_source == "calibration"
    np.testing.assert_allclose(rec.q, cal.apply(raw))
    (tmp_path / "rec" / "calibration.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read calibration"):
        load_recording(tmp_path / "rec")


def test_calibration_file_keeps_gains_and_rules(tmp_path):
    model = CyberGloveModel(18, seed=5)
    cal = calibration_from_gains(18, model.gains, model.offsets, 0.25, "left", 0.6)
    cal.save(tmp_path / "c.json")
    back = SensorCalibration.load(tmp_path / "c.json")
    assert back.rules == {"thumb_cross": 0.25, "side": "left", "dip_ratio": 0.6, "middle_abd_fraction": 0.0}
    np.testing.assert_allclose(with_gains(back, model.gains, model.offsets).K, cal.K, atol=1e-12)
    with pytest.raises(ValueError, match="affine"):
        with_gains(SensorCalibration(cal.K, cal.b, cal.sensor_names), model.gains, model.offsets)
    with pytest.raises(ValueError, match="rules"):
        SensorCalibration(cal.K, cal.b, cal.sensor_names, cal.gains_deg, cal.offsets, {"side": "up"})


# --- a parser that loses nothing it could have kept -------------------------------------

def test_a_stray_head_byte_costs_no_valid_record():
    good = [encode_record([k + 1] * 22, "S") for k in range(3)]
    evs = RecordParser(22, heads="S").feed(b"S" + good[0] + good[1] + b"\x07S\x01" + good[2])
    assert [e.raw[0] for e in evs if isinstance(e, Record)] == [1, 2, 3]
    assert sum(len(e.data) for e in evs if isinstance(e, Dropped)) == 4  # only the stray bytes


def test_heads_are_accepted_by_mode():
    g, s = encode_record([5] * 18, "G"), encode_record([6] * 18, "S")
    assert [e.head for e in RecordParser(18, heads="S").feed(g + s) if isinstance(e, Record)] == ["S"]
    assert [e.head for e in RecordParser(18, heads="G").feed(s + g) if isinstance(e, Record)] == ["G"]
    p = RecordParser(18)
    p.expect("S")
    assert [e.head for e in p.feed(s + g + s) if isinstance(e, Record)] == ["S", "S"]
    with pytest.raises(ValueError, match="heads"):
        p.expect("X")


@pytest.mark.parametrize("flag, byte0, ok", [(0x80, 0xD2, True), (0x81, 0x01, True), (0x0F, 0xD2, False),
                                             (0x90, 0xD2, False), (0x81, 0x05, False)])
def test_time_stamp_flag_byte_is_validated(flag, byte0, ok):
    rec = bytearray(encode_record([9] * 18, "S", timestamp=0x01020304))
    rec[19], rec[20] = flag, byte0
    evs = RecordParser(18, timestamp=True, heads="S").feed(bytes(rec))
    assert any(isinstance(e, Record) for e in evs) == ok
    if not ok:
        assert any(isinstance(e, Dropped) and "time-stamp" in e.reason for e in evs)


_NO_HEADS = st.binary(max_size=40).map(lambda b: bytes(x for x in b if x not in b"SGe"))


@given(records=st.lists(st.lists(st.integers(1, 254), min_size=22, max_size=22), min_size=1, max_size=5),
       garbage=st.lists(_NO_HEADS, min_size=6, max_size=6), splits=st.lists(st.integers(0, 300), max_size=6),
       ts=st.booleans())
def test_every_valid_record_after_garbage_is_recovered_exactly(records, garbage, splits, ts):
    """Garbage that holds no possible head (no 'S', 'G' or 'e'), zeros included, costs no
    record: the parser yields exactly the valid ones, whatever the split points."""
    stream, expected = bytearray(), []
    for k, r in enumerate(records):
        stream += garbage[k]
        stream += encode_record(r, "S", timestamp=k * 1000 if ts else None, status=1)
        expected.append(tuple(r))
    stream += garbage[-1]
    p = RecordParser(22, timestamp=ts, status=True, heads="S")
    got = [e.raw for e in _parse_all(p, bytes(stream), [s for s in splits if s <= len(stream)])
           if isinstance(e, Record)]
    assert got == expected


def test_random_bytes_never_yield_a_malformed_record():
    """A seeded run of 20,000 random strings (the million-string run is benchmarks/glove_parser.py)."""
    rng = np.random.default_rng(7)
    for mode in ("S", "G"):
        p = RecordParser(22, timestamp=True, status=True, heads=mode)
        for _ in range(10_000):
            for e in p.feed(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8).tobytes()):
                if isinstance(e, Record):
                    assert e.head == mode and len(e.data) >= 30 and 0 not in e.data[:-1] and e.data[-1] == 0
                    assert all(1 <= v <= 254 for v in e.raw) and e.status & 0x80


def test_live_fingertips_follow_the_glove_and_a_failing_display_costs_nothing(tmp_path, capsys):
    """``record(on_frame=...)`` sees every written record; ``jaxhand record --live`` shows the
    fingertips of the calibrated angles (a real pseudo-terminal glove); a display that
    raises is reported once and dropped while the recording goes on."""
    import jaxhand
    from jaxhand.cli import main

    model = CyberGloveModel(22, seed=6, noise_counts=0)
    cal = calibration_from_gains(22, model.gains, model.offsets, model.thumb_cross)
    cal.save(tmp_path / "cal.json")
    seen = []
    with GloveEmulator(n_sensors=22, speed=5.0, seed=6) as emu:
        # 5 s of silence before the glove counts as gone: a loaded 2-core CI run starved the
        # emulator's thread for over the default second at a connection (fresh clone, session 19)
        s = record(emu.port, tmp_path / "seen", max_frames=30, status_line=False, on_frame=seen.append, timeout=5.0)
        sess = load_glove_session(s.path)
        np.testing.assert_array_equal(np.stack([r.raw for r in seen]), sess.raw)  # each written record, in order

        calls = []

        def broken(rec):
            calls.append(rec)
            raise RuntimeError("display gone")

        s = record(emu.port, tmp_path / "broken", max_frames=30, status_line=False, on_frame=broken, timeout=5.0)
        assert s.frames == 30 and len(calls) == 1 and load_glove_session(s.path).raw.shape == (30, 22)
        assert "live display stopped: RuntimeError: display gone" in capsys.readouterr().err

        assert main(["record", "--port", emu.port, "--out", str(tmp_path / "live"), "--max-frames", "80",
                     "--calibration", str(tmp_path / "cal.json"), "--live", "--hand-length", "190",
                     "--timeout", "5"]) == 0
    err = capsys.readouterr().err
    line = [x for x in err.replace("\r", "\n").splitlines() if "index tip" in x][-1]
    shown = [float(v) for v in line.split("index tip (")[1].split(")")[0].split(",")]
    live = load_glove_session(next((tmp_path).glob("live*")))
    tips = np.asarray(jaxhand.fingertip_positions(jaxhand.HandGeometry.from_hand_size(0.19, 0.085),
                                                  np.clip(live.q, -np.pi, np.pi))) * 1000.0
    # the status line showed one of the recorded frames' index tip (rounded to 1 mm)
    assert np.min(np.max(np.abs(tips[:, 1] - np.asarray(shown)), -1)) <= 0.5 + 1e-3
    assert "us/frame" in line
    assert main(["record", "--port", "x", "--out", str(tmp_path / "no"), "--live"]) == 2
    assert "--live needs --calibration" in capsys.readouterr().err
