"""Reliability: outputs that never destroy anything, one-line errors, per-element status.

A table of bad inputs to the command line and to the API, each with the one-line message
(or the per-element status) it must give, then the output policy (devices, symlinks, the
input itself, umask, stale part files, SIGTERM), and the recorder (two at once, a full
disk, SIGKILL at random moments). Device outputs are tested with a character device made
in the test's own folder (``os.mknod``), never with ``/dev/null`` or ``/dev/full``.
"""

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import data_synth as ds
import jaxhand
from jaxhand.cli import main
from jaxhand.glove import load_glove_session, record

ROOT = Path(__file__).resolve().parents[1]


def run_cli(argv, capsys):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's own errors (one line: see cli._Parser)
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Small inputs shared by the table: postures, fingertips, a hand, a recording, a glove session."""
    d = tmp_path_factory.mktemp("inputs")
    q = np.zeros((3, 24))
    q[:, 7] = 0.4
    jaxhand.io.write_postures_csv(d / "q.csv", q)
    tips = np.asarray(jaxhand.fingertip_positions(jaxhand.HandGeometry.default(), q)).reshape(3, 15) * 1000
    cols = [f"{f}_{a}_mm" for f in jaxhand.FINGERS for a in "xyz"]
    (d / "tips.csv").write_text(",".join(cols) + "\n" + "\n".join(",".join(f"{v:.4f}" for v in r) for r in tips) + "\n")
    (d / "hand.json").write_text(json.dumps(jaxhand.HandGeometry.default().to_dict()))
    (d / "list.json").write_text("[1, 2, 3]")
    metres = jaxhand.HandGeometry.default().to_dict()
    metres["lengths_mm"] = {f: [x / 1000 for x in v] for f, v in metres["lengths_mm"].items()}
    (d / "metres.json").write_text(json.dumps(metres))
    (d / "existing.csv").write_text("precious\n")
    (d / "folder").mkdir()
    user = ds.sample_users(1, 0)[0]
    ds.synthesize_recording(d / "rec", user, "circular", 40, seed=1)
    return d


def _recording_with_meta(tmp_path, files, change):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(files / "rec", rec)
    meta = json.loads((rec / "meta.json").read_text())
    new = change(meta)
    (rec / "meta.json").write_bytes(new if isinstance(new, bytes) else json.dumps(new).encode())
    return rec


# (argv, expected substring of the one-line error); {d} is the shared inputs folder, {t} the test's own
CLI_CASES = [
    (["fk", "1", "2", "3"], "expected 24 angles"),
    (["fk", "--csv", "{d}/folder"], "a directory, but not a recording"),
    (["fk", "--csv", "{d}/q.csv", "-o", "/proc/jaxhand-x.csv"], "cannot write in /proc"),
    (["fk", "--csv", "{d}/q.csv", "-o", "{d}/folder"], "is a directory"),
    (["fk", "--hand", "{d}/list.json"], "a hand file holds a JSON object"),
    (["fk", "--hand", "{d}/metres.json"], "look like metres"),
    (["fk", "--hand", "{t}/missing.json"], "cannot read hand file"),
    (["fk", "--hand-length", "0"], "must be a positive length in mm"),
    (["fk", "--hand-length", "0.19"], "looks like metres; give the hand length in millimetres"),
    (["fk", "--hand-length", "1900"], "is not a human hand length"),
    (["fk", "--csv", "{d}/q.csv", "-o", "{d}/existing.csv"], "exists (use --force to overwrite it)"),
    (["fk", "--csv", "{d}/q.csv", "-o", "{d}/q.csv", "--force"], "is the input"),
    (["export", "{d}/list.json", "--format", "mjcf", "-o", "{t}/h.xml"], "a hand file holds a JSON object"),
    (["export", "{d}/hand.json", "--format", "mjcf", "-o", "{d}/folder"], "is a directory"),
    (["export", "{d}/hand.json", "--format", "mjcf", "-o", "{d}/existing.csv"], "exists (use --force"),
    (["export", "{d}/hand.json", "--format", "mjcf", "-o", "{t}/h.xml", "--description", "circular-7"],
     "unknown description"),
    (["reconstruct", "{d}/folder"], "a directory, but not a recording"),
    (["reconstruct", "{d}/q.csv", "{d}/q.csv", "--force"], "is the input"),
    (["reconstruct", "{d}/q.csv", "{d}/existing.csv"], "exists (use --force"),
    (["reconstruct", "{d}/q.csv", "--chunk", "0"], "argument --chunk: 0 is out of range"),
    (["reconstruct", "{d}/q.csv", "--chunk", "-5"], "argument --chunk: -5 is out of range"),
    (["reconstruct", "{d}/q.csv", "--description", "{t}/nope.json"], "cannot read description"),
    (["ik", "{d}/tips.csv", "{d}/tips.csv", "--force"], "is the input"),
    (["ik", "{d}/tips.csv", "{d}/existing.csv"], "exists (use --force"),
    (["ik", "{d}/tips.csv", "{t}/o.csv", "--chunk", "0"], "argument --chunk: 0 is out of range"),
    (["ik", "{d}/tips.csv", "{t}/o.csv", "--iterations", "0"], "argument --iterations"),
    (["ik", "{d}/q.csv", "{t}/o.csv"], "missing columns thumb_x_mm"),
    (["synth", "{d}/existing.csv"], "exists and is not a directory"),
    (["synth", "/proc/jaxhand-xx"], "/proc/jaxhand-xx"),
    (["synth", "{t}/s", "--marker-noise", "-1"], "argument --marker-noise: -1 is out of range"),
    (["synth", "{t}/s", "--frames", "0"], "argument --frames: 0 is out of range"),
    (["synth", "{t}/s", "--rate", "nan"], "argument --rate"),
    (["calibrate", "{d}/rec", "-o", "{t}/u.json", "--holdout", "1.5"], "argument --holdout: 1.5 is out of range"),
    (["calibrate", "{d}/rec", "-o", "{d}/existing.csv"], "exists (use --force"),
    (["calibrate", "{d}/folder", "-o", "{t}/u.json"], "neither a recording nor a session"),
    (["calibrate", "{d}/rec", "-o", "{t}/u.json", "--fit-sensors"], "--glove-calibration"),
    (["record", "--port", "/nonexistent", "--out", "{t}/s", "--max-frames", "0"], "argument --max-frames: 0"),
    (["record", "--port", "/nonexistent", "--out", "{t}/s", "--max-frames", "-1"], "argument --max-frames: -1"),
    (["record", "--port", "/nonexistent", "--out", "{t}/s", "--minutes", "0"], "argument --minutes: 0"),
    (["record", "--port", "/nonexistent", "--out", "{t}/s", "--rate", "1e6"], "cannot make it within 1 %"),
    (["record", "--port", "/nonexistent", "--out", "{t}/s", "--baud", "5"], "argument --baud"),
    (["record", "--port", "/nonexistent", "--out", "/proc/jaxhand-sess"], "/proc/jaxhand-sess"),
    (["emulate-glove", "--speed", "0"], "argument --speed: 0 is out of range"),
    (["emulate-glove", "--speed", "-1"], "argument --speed: -1 is out of range"),
    (["emulate-glove", "--link", "{d}/existing.csv", "--seconds", "0.1"], "exists and is not a symlink"),
    (["import", "{d}/q.csv", "{t}/o", "--layout", "nope"], "unknown layout 'nope'"),
    (["import", "{d}/q.csv", "{t}/o", "--layout", "jaxhand", "--rate-hz", "0"], "argument --rate-hz"),
    (["import", "{d}/folder", "{t}/o", "--layout", "jaxhand"], "is a directory"),
    (["fit-description", "{d}/rec", "-k", "0", "-o", "{t}/d.json"], "argument -k: 0 is out of range"),
    (["fit-couplings", "{d}/rec", "-o", "{t}/c.json", "--walkers", "2"], "argument --walkers: 2 is out of range"),
    (["fit-couplings", "{d}/rec", "-o", "{d}/existing.csv"], "exists (use --force"),
    (["fit-couplings", "{d}/rec", "-o", "{t}/c.json", "--by", "subject"], "has no label 'subject'"),
    (["plot", "--posture", "wave", "-o", "{t}/p.png"], "unknown posture"),
    (["plot", "-o", "{t}/p.gif"], "a figure is .png, .pdf, .svg or .jpg"),
    (["report", "table-vi", "--k-max", "0"], "argument --k-max"),
]


@pytest.mark.parametrize("argv, expect", CLI_CASES, ids=[f"{c[0][0]}-{i}" for i, c in enumerate(CLI_CASES)])
def test_cli_bad_input_is_one_line(argv, expect, files, tmp_path, capsys):
    before = (files / "existing.csv").read_text()
    code, out, err = run_cli([a.format(d=files, t=tmp_path) for a in argv], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and expect in lines[0], err
    assert "Traceback" not in err and lines[0].startswith("jaxhand")
    assert (files / "existing.csv").read_text() == before  # never destroyed
    assert not list(files.glob("*.part")) and not list(tmp_path.glob("*.part"))


META_CASES = [
    (lambda m: [1, 2], "expected a JSON object, got list"),
    (lambda m: {**m, "frames": "40"}, "'frames' must be an integer, got '40'"),
    (lambda m: {**m, "columns": "time_s"}, "'columns' must be a list of column names"),
    (lambda m: {**m, "version": 2}, "unknown format version 2"),
    (lambda m: b"\xff\xfe{not utf-8", "meta.json: not UTF-8 text"),
    (lambda m: b"{\n  \"format\": ", "meta.json:2: not valid JSON"),
]


@pytest.mark.parametrize("change, expect", META_CASES)
def test_damaged_recording_meta_is_named(change, expect, files, tmp_path, capsys):
    rec = _recording_with_meta(tmp_path, files, change)
    with pytest.raises(jaxhand.RecordingError, match=expect):
        jaxhand.load_recording(rec)
    code, _, err = run_cli(["fit-couplings", rec, "-o", tmp_path / "c.json"], capsys)  # the CLI: one line
    assert code == 2 and len(err.strip().splitlines()) == 1 and expect.split("'")[0].split(":")[0] in err


def test_a_utf8_bom_in_a_header_is_read(files, tmp_path):
    text = (files / "q.csv").read_text()
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbf" + text.encode())
    np.testing.assert_allclose(jaxhand.read_postures(tmp_path / "bom.csv"), jaxhand.read_postures(files / "q.csv"))


def _session(tmp_path, frames_text, header=None):
    s = tmp_path / "sess"
    s.mkdir()
    (s / "header.json").write_text(json.dumps(header or {"format": "jaxhand-glove-session", "version": 1}))
    (s / "frames.csv").write_bytes(frames_text if isinstance(frames_text, bytes) else frames_text.encode())
    return s


HEAD18 = "frame,host_time_s,segment,glove_timestamp,status,errors," + ",".join(f"raw_{i:02d}" for i in range(18))
ROW = "0,0.01,0,,,," + ",".join(["100"] * 18)
GLOVE_CASES = [
    (HEAD18 + "\n" + ROW.replace(",100", ",999", 1) + "\n", r"frames.csv:2: raw value 999 outside the glove's 1..254"),
    (HEAD18 + "\n" + ROW + "\n" + ROW.replace(",100", ",-5", 1) + "\n", r"frames.csv:3: raw value -5"),
    (HEAD18 + "\n" + ROW.replace("0.01", "nan") + "\n", r"frames.csv:2: host time 'nan'"),
    ("frame,host_time_s,segment\n0,0.1,0\n", r"frames.csv:1: expected the columns"),
    (HEAD18.encode() + b"\n" + ROW.encode() + b"\n\xff\n", r"frames.csv:3: not UTF-8 text"),
    (HEAD18 + "\n" + ROW + ",7\n", r"frames.csv:2: expected 24 values, got 25"),
    (HEAD18 + "\n" + ROW.replace("0.01", "soon") + "\n", r"frames.csv:2: not a number"),
    (HEAD18 + "\n" + ROW + "\n" + ROW.replace("0.01", "0.005") + "\n", r"frames.csv:3: host time goes back"),
]


def _edit_csv(tmp_path, files, row, col, value):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(files / "rec", rec)
    lines = (rec / "recording.csv").read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(col)] = value
    lines[row] = ",".join(cells)
    (rec / "recording.csv").write_text("\n".join(lines) + "\n")
    return rec


@pytest.mark.parametrize("row, col, value, expect", [
    (5, "raw_03", "999", r"recording.csv:6: raw value 999 is not a glove count"),  # lines[5] is file line 6
    (7, "raw_00", "-5", r"recording.csv:8: raw value -5"),
    (4, "time_s", "nan", r"recording.csv:5: NaN or inf in time_s"),
    (6, "time_s", "-1", r"recording.csv:7: time_s goes back"),
    (3, "index_pip_flex_deg", "abc", r"recording.csv:4: not a number"),
])
def test_damaged_recording_rows_are_named_with_file_and_line(row, col, value, expect, files, tmp_path):
    with pytest.raises(jaxhand.RecordingError, match=expect):
        jaxhand.load_recording(_edit_csv(tmp_path, files, row, col, value))


@pytest.mark.parametrize("text, expect", GLOVE_CASES)
def test_damaged_glove_sessions_are_named_with_file_and_line(text, expect, tmp_path):
    with pytest.raises(jaxhand.RecordingError, match=expect):
        load_glove_session(_session(tmp_path, text))


def test_damaged_glove_session_header(tmp_path):
    s = _session(tmp_path, HEAD18 + "\n")
    (s / "header.json").write_text("{\n\n  oops")
    with pytest.raises(jaxhand.RecordingError, match=r"header.json:3: not valid JSON"):
        load_glove_session(s)
    (s / "header.json").unlink()
    with pytest.raises(jaxhand.RecordingError, match="header.json: missing"):
        load_glove_session(s)


# --- the API: the same inputs give a clear error or a per-element status ------------------

G = jaxhand.HandGeometry.default()
API_ERRORS = [
    (lambda: jaxhand.fingertip_positions(G, np.zeros(23)), ValueError, r"shape \(\.\.\., 24\)"),
    (lambda: jaxhand.fingertip_positions(G, np.full(24, 40.0)), ValueError, "look like degrees"),
    (lambda: jaxhand.fingertip_positions(G, np.zeros(24) + 0j), TypeError, "must be real"),
    (lambda: jaxhand.fingertip_positions(G, np.array(["a"] * 24)), TypeError, "numeric"),
    (lambda: jaxhand.fingertip_positions("hand", np.zeros(24)), TypeError, "HandGeometry"),
    (lambda: jaxhand.solve_ik(G, np.full((5, 3), 0.12 * 1000)), ValueError, "millimetres"),
    (lambda: jaxhand.solve_ik(G, np.full((5, 3), np.inf)), ValueError, "inf"),
    (lambda: jaxhand.HandGeometry.from_hand_size(190, 85), ValueError, "looks like millimetres"),
    (lambda: jaxhand.HandGeometry.from_hand_size(0, 0.08), ValueError, "positive"),
    (lambda: jaxhand.HandGeometry.from_dict([1, 2]), ValueError, "mapping with lengths_mm"),
    (lambda: jaxhand.HandGeometry.from_dict({"lengths_mm": {"thumb": [0.04, 0.03, 0.03]}}), ValueError,
     "look like metres"),
    (lambda: jaxhand.reduced_description("circular-7"), ValueError, "unknown description"),
    (lambda: jaxhand.coupling_table("pinch"), ValueError, "unknown grasp"),
    (lambda: jaxhand.joint_index("pinky_mcp_flex"), ValueError, "unknown joint name"),
    (lambda: jaxhand.reconstruct(G, "circular-9", np.full((2, 24), np.inf)), ValueError, "inf"),
    (lambda: jaxhand.ReducedDescription.fit(np.full((50, 24), np.nan), ("index_dip_flex",)), ValueError, "frames"),
    (lambda: __import__("fitting").fit_couplings(np.full((200, 24), 30.0)), ValueError, "degrees"),
    (lambda: __import__("fitting").sample_couplings(np.zeros((200, 24)), walkers=2), ValueError, "walkers"),
    (lambda: ds.GloveEmulator(n_sensors=22, speed=0), ValueError, "speed must be a positive"),
    (lambda: jaxhand.glove.RecordParser(20), ValueError, "18 or 22 sensors"),
]


@pytest.mark.parametrize("call, exc, expect", API_ERRORS, ids=[str(i) for i in range(len(API_ERRORS))])
def test_api_bad_input_is_a_clear_error(call, exc, expect):
    with pytest.raises(exc, match=expect) as e:
        call()
    assert "\n" not in str(e.value)


def _nan_at(i, j):
    q = np.zeros((3, 24))
    q[i, j] = np.nan
    return q


def _degrees_at(i, j):
    q = np.zeros((3, 24))
    q[i, j] = 40.0
    return q


MARKERS = jaxhand.MarkerSet(("index_tip",), ("index_L7",), np.zeros((1, 3)))
# (public function of q, bad q, the message): NaN is an error where it is not a missing value
JIT_CHECKS = [
    (lambda q: jaxhand.fingertip_poses(G, q), _nan_at(1, 5), "q contains NaN or inf"),
    (lambda q: jaxhand.fingertip_poses(G.astype(np.float32), q.astype(np.float32)), _degrees_at(2, 3), "look like degrees"),
    (lambda q: jaxhand.fingertip_positions(G, q), _degrees_at(0, 0), "look like degrees"),
    (lambda q: jaxhand.keypoints(G, q), _nan_at(2, 23), "q contains NaN or inf"),
    (lambda q: jaxhand.skeleton_points(G, q), _degrees_at(1, 7), "look like degrees"),
    (lambda q: jaxhand.marker_positions(G, q, MARKERS), _nan_at(0, 6), "q contains NaN or inf"),
    (lambda q: jaxhand.marker_jacobian(G, q, MARKERS), _degrees_at(2, 6), "look like degrees"),
    (lambda q: jaxhand.reconstruct(G, "circular-9", q).q, _degrees_at(1, 1), "look like degrees"),
    (lambda q: jaxhand.reconstruct(G, "circular-9", q).q, np.where(_nan_at(0, 0) != 0, np.inf, 0.0), "contains inf"),
]


@pytest.mark.parametrize("f, q, message", JIT_CHECKS, ids=[str(i) for i in range(len(JIT_CHECKS))])
def test_the_same_bad_input_gives_the_same_error_eagerly_and_under_jit_unless_checks_are_off(f, q, message):
    with pytest.raises(ValueError, match=message):
        f(q)
    with pytest.raises(Exception, match=message):  # raised when the compiled program runs
        jax.block_until_ready(jax.jit(f)(q))
    good = jax.block_until_ready(jax.jit(f)(np.zeros_like(q)))  # the checked program, on good input
    np.testing.assert_array_equal(np.asarray(good), np.asarray(f(np.zeros_like(q))))
    with jaxhand.value_checks(False):  # off: no error either way, and the bad values flow through
        eager = np.asarray(f(q))
        # a new function: jax.jit(f) would reuse f's trace, made with the checks on
        jitted = np.asarray(jax.block_until_ready(jax.jit(lambda x: f(x))(q)))
    np.testing.assert_array_equal(eager, jitted)
    assert not np.isfinite(eager).all() or "degrees" in message


@pytest.mark.parametrize("bad, message", [(np.inf, "contains inf"), (120.0, "look like millimetres")])
def test_solve_ik_target_checks_are_the_same_under_jit(bad, message):
    """solve_ik's checks of its targets (NaN missing, inf and millimetres errors) through
    the same path as the angles', on a cheap function instead of the solver's compile."""
    from jaxhand._validate import check_positions

    t = np.full((2, 5, 3), 0.05)
    t[1, 2, 0] = bad
    f = lambda x: check_positions(jnp.asarray(x), "targets") * 2  # noqa: E731
    with pytest.raises(ValueError, match=message):
        f(t)
    with pytest.raises(Exception, match=message):
        jax.block_until_ready(jax.jit(f)(t))
    t[1, 2, 0] = np.nan  # a missing fingertip: no error either way
    np.testing.assert_array_equal(np.asarray(jax.jit(f)(t)), np.asarray(f(t)))
    with pytest.raises(ValueError, match=message):
        jaxhand.solve_ik(G, np.where(np.isnan(t), bad, t))  # and the solver says it, eagerly


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([0.0, -0.3, 3.1, -3.2, 7.5, 180.0, np.nan, np.inf, -np.inf]), min_size=24, max_size=96),
       st.sampled_from([np.float32, np.float64]))
def test_the_value_checks_from_a_steps_largest_angles_say_what_the_pass_over_q_says(values, dtype):
    """reconstruct's eager checks read each posture's largest |angle| off its compiled
    step (``largest_abs_angle``, ``check_angle_maxima``): the same outcome, message and
    largest angle included, as ``check_angle_values`` on ``q`` for any mix of NaN, inf,
    degrees and radians."""
    from jaxhand._validate import check_angle_maxima, check_angle_values, largest_abs_angle

    q = np.asarray(values[:len(values) // 24 * 24], dtype).reshape(-1, 24)

    def outcome(check):
        try:
            check()
        except ValueError as e:
            return str(e)
        return None

    rows = [jnp.asarray(q[:, j]) for j in range(24)]
    folded = outcome(lambda: check_angle_maxima(jax.jit(largest_abs_angle)(rows)))
    assert folded == outcome(lambda: check_angle_values(q, allow_missing=True))
    assert folded == outcome(lambda: jaxhand.reconstruct(G, "circular-9", q))


def test_missing_postures_stay_per_element_under_jit():
    r = jax.jit(lambda q: jaxhand.reconstruct(G, "circular-9", q))(_nan_at(1, 4))
    assert np.asarray(r.valid).tolist() == [True, False, True]


def test_api_per_element_status_for_missing_values():
    q = np.zeros((3, 24))
    q[1] = np.nan
    r = jaxhand.reconstruct(G, "circular-9", q)
    assert np.asarray(r.valid).tolist() == [True, False, True]
    assert np.isnan(np.asarray(r.error.mean_mm)[1]) and np.isfinite(np.asarray(r.error.mean_mm)[[0, 2]]).all()
    t = np.array(jaxhand.fingertip_positions(G, np.zeros((2, 24))))
    t[1] = np.nan
    assert np.asarray(jaxhand.solve_ik(G, t).result).tolist() == [0, 3]
    assert jaxhand.solve_ik(G, np.zeros((0, 5, 3))).q.shape == (0, 24)


def test_ik_file_with_an_occluded_fingertip_solves_the_rest(files, tmp_path, capsys):
    rows = (files / "tips.csv").read_text().splitlines()
    cells = rows[2].split(",")
    cells[3:6] = ["", "", ""]  # the index fingertip occluded in the second frame
    rows[2] = ",".join(cells)
    rows[3] = ",".join([""] * 15)  # every fingertip occluded in the third
    (tmp_path / "t.csv").write_text("\n".join(rows) + "\n")
    code, out, err = run_cli(["ik", tmp_path / "t.csv", tmp_path / "q.csv", "--json"], capsys)
    assert code == 1, err  # not every frame converged: the third is invalid input
    s = json.loads(out)
    assert s["status_counts"] == {"converged": 2, "max_steps_reached": 0, "unreachable": 0, "invalid_input": 1}
    status = np.loadtxt(tmp_path / "q.csv", delimiter=",", skiprows=1)[:, 24]
    assert status.tolist() == [0, 0, 3]


# --- the output policy --------------------------------------------------------------------

def test_a_device_output_stays_a_device(files, tmp_path, capsys):
    dev = tmp_path / "dev-null-copy"
    os.mknod(dev, 0o666 | stat.S_IFCHR, os.makedev(1, 3))  # /dev/null's numbers, in our own folder
    code, _, err = run_cli(["ik", files / "tips.csv", dev, "--force"], capsys)
    assert code == 2 and "not a regular file" in err
    assert stat.S_ISCHR(os.stat(dev).st_mode)  # still the device, not a regular file


def test_a_symlinked_output_replaces_its_target_and_keeps_the_link(files, tmp_path, capsys):
    target = tmp_path / "real" / "out.csv"
    target.parent.mkdir()
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    code, _, err = run_cli(["fk", "--csv", files / "q.csv", "-o", link, "--force"], capsys)
    assert code == 0, err
    assert link.is_symlink() and target.read_text().startswith("thumb_x_mm")


def test_outputs_honour_the_umask_and_keep_a_replaced_files_mode(files, tmp_path, capsys):
    old = os.umask(0o027)
    try:
        assert run_cli(["fk", "--csv", files / "q.csv", "-o", tmp_path / "a.csv"], capsys)[0] == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "a.csv").st_mode) == 0o640
    os.chmod(tmp_path / "a.csv", 0o604)
    assert run_cli(["fk", "--csv", files / "q.csv", "-o", tmp_path / "a.csv", "--force"], capsys)[0] == 0
    assert stat.S_IMODE(os.stat(tmp_path / "a.csv").st_mode) == 0o604


def test_stale_part_files_of_a_killed_writer_are_removed(files, tmp_path, capsys):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f"out.csv.{int(dead.stdout)}-abc123.part"
    stale.write_text("half a file")
    live = tmp_path / f"out.csv.{os.getppid()}-def456.part"  # a writer that still runs: left alone
    live.write_text("in progress")
    assert run_cli(["fk", "--csv", files / "q.csv", "-o", tmp_path / "out.csv"], capsys)[0] == 0
    assert not stale.exists() and live.exists()


def test_plot_reports_the_file_it_wrote(tmp_path, capsys):
    code, out, _ = run_cli(["plot", "-o", tmp_path / "plotout"], capsys)
    assert code == 0 and (tmp_path / "plotout.png").stat().st_size > 5000
    assert f"wrote {tmp_path / 'plotout.png'}" in out


def test_reconstruct_npy_with_the_progress_bar(tmp_path, capsys):
    """A documented input that crashed the progress bar (a total of None)."""
    from jaxhand import reconstruct_file

    np.save(tmp_path / "q.npy", np.zeros((50, 24)))
    np.savez(tmp_path / "q.npz", q_deg=np.zeros((50, 24)))
    for src in ("q.npy", "q.npz"):
        s = reconstruct_file(G, "circular-9", tmp_path / src, None, progress=True)
        assert s.frames == 50
    code, out, err = run_cli(["reconstruct", tmp_path / "q.npy"], capsys)
    assert code == 0 and "50 frames" in out, err


def test_a_reader_that_goes_away_is_no_traceback(tmp_path):
    """``jaxhand synth --json | head``: the pipe closes before the summary is printed."""
    code = f"from jaxhand.cli import console; console(['synth', {str(tmp_path / 's')!r}, '--frames', '50', '--json'])"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    err = p.stderr.read()
    p.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert p.returncode == 141 and jaxhand.load_recording(tmp_path / "s").frames == 50


def test_sigterm_stops_reconstruct_without_leaving_a_part_file(tmp_path):
    n = 400_000
    q = np.zeros((n, 24))
    q[:, 7] = np.linspace(0, 1, n)
    jaxhand.io.write_postures_csv(tmp_path / "big.csv", q)
    code = ("from jaxhand.cli import console; "  # what the jaxhand command runs
            f"console(['reconstruct', {str(tmp_path / 'big.csv')!r}, {str(tmp_path / 'o.csv')!r}, "
            "'--chunk', '256', '--no-progress'])")
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not list(tmp_path.glob("o.csv.*.part")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    # at once: the handler is installed before the command starts writing, and on a loaded
    # machine a pause here let the whole run finish first (a CI run returned 0, not 130)
    assert proc.poll() is None, "the run ended before its part file was seen"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err
    assert not (tmp_path / "o.csv").exists() and not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_handled_during_a_garbage_collection_still_stops_the_command(sig):
    """Python runs a signal's handler wherever the main thread is, a garbage collector's
    callback included (JAX registers one), and drops an exception raised there: a SIGTERM
    sent to ``jaxhand reconstruct`` was lost about half the time, the command ending 0.
    Here a callback registered before the CLI's (as JAX's is) sends the signal from inside
    a collection: the command's handler sends it again once the collection is over, so it
    still raises ``KeyboardInterrupt`` in the main thread (once)."""
    code = f"""
import gc, os, signal, time
armed = []
def callback(phase, info):  # the handler runs in here, inside the collection
    if phase == "start" and armed:
        armed.clear()
        os.kill(os.getpid(), signal.{sig})
        for _ in range(10000):
            pass
gc.callbacks.append(callback)
from jaxhand.cli import _sigterm_as_interrupt  # (imports collect garbage too: not armed yet)
_sigterm_as_interrupt()
armed.append(1)
try:
    gc.collect()
    time.sleep(5)
    print("not interrupted")
except KeyboardInterrupt:
    time.sleep(0.1)  # a second delivery would raise again here
    print("interrupted")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "interrupted" and "Exception ignored" not in out.stderr, out.stderr


def test_calibrate_takes_the_side_the_recording_stores(tmp_path, capsys):
    left = next(u for u in ds.sample_users(20, 5) if u.side == "left")
    ds.synthesize_recording(tmp_path / "rec", left, "free", 600, seed=2)
    code, out, err = run_cli(["calibrate", tmp_path / "rec", "-o", tmp_path / "u.json", "--json"], capsys)
    assert code == 0, err
    assert json.loads((tmp_path / "u.json").read_text())["geometry"]["side"] == "left"


# --- the recorder ---------------------------------------------------------------------------

def test_two_recorders_on_one_out_get_two_sessions(tmp_path):
    import threading

    out = tmp_path / "sess"
    results = []
    with ds.GloveEmulator(n_sensors=18, speed=4.0, seed=1) as a, ds.GloveEmulator(n_sensors=18, speed=4.0, seed=2) as b:
        threads = [threading.Thread(target=lambda p=p: results.append(record(p, out, max_frames=40, status_line=False)))
                   for p in (a.port, b.port)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    paths = {r.path for r in results}
    assert len(paths) == 2
    for r in results:
        s = load_glove_session(r.path)
        assert len(s.raw) == 40 and len(set(s.frame.tolist())) == 40


def test_a_failed_start_leaves_no_session_directory(tmp_path):
    with pytest.raises(jaxhand.glove.GloveError):
        record("/nonexistent-port", tmp_path / "sess", status_line=False)
    assert not (tmp_path / "sess").exists()


@pytest.mark.slow
def test_a_full_disk_stops_the_recorder_cleanly_with_a_summary(tmp_path):
    """A real write limit (RLIMIT_FSIZE, SIGXFSZ ignored: the kernel refuses the write, as on a
    full disk): the recorder stops, says so, and what it kept loads."""
    code = f"""
import json, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
from data_synth import GloveEmulator
from jaxhand.glove import record
with GloveEmulator(n_sensors=22, speed=20.0, seed=3) as emu:
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))
    s = record(emu.port, {str(tmp_path / 's')!r}, max_frames=100_000, status_line=False)
print(json.dumps(s.to_dict()))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["stopped_by"].startswith("write failed")
    sess = load_glove_session(tmp_path / "s")
    assert len(sess.raw) == summary["frames"] > 100


def _recorder_process(port, out):
    code = ("import sys; from jaxhand.cli import main; "
            f"sys.exit(main(['record', '--port', {port!r}, '--out', {str(out)!r}, '--json']))")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_sigkill_at_random_moments_loses_at_most_a_quarter_second(tmp_path):
    rng = np.random.default_rng(11)
    for k in range(6):  # six moments, each a fresh recorder process (3-4 s apiece to start)
        out = tmp_path / f"s{k}"
        with ds.GloveEmulator(n_sensors=18, speed=1.0, seed=100 + k) as emu:
            proc = _recorder_process(emu.port, out)
            deadline = time.time() + 60
            while not (out / "frames.csv").exists() and time.time() < deadline:
                time.sleep(0.02)
            time.sleep(rng.uniform(0.3, 1.5))
            sent_before = sum(1 for x in emu.sent if x.data[:1] == b"S")
            proc.send_signal(signal.SIGKILL)
            proc.communicate(timeout=30)
        sent = [tuple(x.data[1:19]) for x in emu.sent if x.data[:1] == b"S"]
        got = [tuple(r) for r in load_glove_session(out).raw]
        assert got == sent[:len(got)]  # a prefix of what was sent, byte for byte, and it loads
        # flushed at least every 0.25 s: at most 25 frames at 100 Hz (plus what was in flight)
        assert sent_before - len(got) <= 25 + 5, (k, sent_before, len(got))
