"""The main job on real recordings by other groups (../shared/data), with default options.

West and Hogan's CyberGlove angles of 7 people: import, coupling fits, a fitted 9-DoF
description held out by subject, and reconstruction with it, through the command line a
user types; then the same commands, unchanged, on the same data stored as a MATLAB cell
array of subjects x objects. Skipped, saying why, where the shared data are absent.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from jaxhand.cli import main

ROOT = Path(__file__).resolve().parents[1]
GLOVE = ROOT.parent / "shared" / "data" / "glove-west-hogan" / "X_Manipulation_bySubject.mat"

pytestmark = pytest.mark.skipif(not GLOVE.exists(), reason=f"shared glove data not found at {GLOVE}")


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "wh"
    assert main(["import", str(GLOVE), str(out), "--layout", "west-hogan-23", "--groups", "subject", "--json"]) == 0
    return out


def _pipeline(capsys, session, tmp):
    c = json.loads(_run(capsys, "fit-couplings", session, "--grasp", "circular", "-o", tmp / "c.json", "--json"))
    d = json.loads(_run(capsys, "fit-description", session, "-k", "9", "--cross-validate", "subject", "-o",
                        tmp / "d.json", "--json"))
    rec = sorted(p for p in Path(session).iterdir() if p.is_dir())[0]
    r = json.loads(_run(capsys, "reconstruct", rec, "--description", tmp / "d.json", "--json"))
    return c, d, r


@pytest.mark.slow
def test_glove_set_end_to_end_with_defaults(session, tmp_path, capsys):
    meta = json.loads((session / "session.json").read_text())
    assert meta["frames"] == 35000 and [r["name"] for r in meta["recordings"]] == [f"subject-{k}" for k in range(1, 8)]
    c, d, r = _pipeline(capsys, session, tmp_path)
    # fit-couplings: today's schema, converged by default, undetermined relations listed, not fatal
    assert c["converged"] is True
    rels = {(x["dependent"], x["independent"]): x for x in c["relations"]}
    for x in c["relations"]:
        assert {"dependent", "independent", "mean", "sd", "interval95", "paper", "contradicts_paper"} <= set(x)
    cmc = rels[("index_cmc_flex", "middle_cmc_flex")]
    assert cmc["determined"] is False and "not measured" in cmc["reason"]
    little = rels[("little_pip_flex", "little_dip_flex")]
    # the data contradict the paper's DIP = 2/3 PIP: PIP is 3-8 times DIP on a glove
    assert little["determined"] and little["mean"] > 3 and little["contradicts_paper"] is True
    assert (tmp_path / "c.tables.md").read_text().count("| ") > 40
    assert (tmp_path / "c.relations.png").stat().st_size > 10_000
    # fit-description: nine joints from the data beat the paper's nine on held-out subjects
    assert len(d["names"]) == 9 and len(d["folds"]) == 7
    assert d["fitted_percent"] < 12 < d["paper_percent"]
    assert d["fitted_percent"] < d["paper_lstsq_percent"]
    assert (tmp_path / "d.error-vs-k.png").stat().st_size > 10_000
    assert r["frames"] == 5000 and r["description"].startswith("fitted-9")


def test_same_commands_on_a_cell_array_of_subjects_by_objects(tmp_path, capsys):
    x = scipy.io.loadmat(GLOVE)["X_Manipulation_bySubject"]
    cells = np.empty((7, 5), dtype=object)
    for s in range(7):
        for o in range(5):
            cells[s, o] = x[o * 1000:(o + 1) * 1000, :, s]
    cells[2, 4] = np.zeros((0, 0))  # a subject who skipped an object
    scipy.io.savemat(tmp_path / "cells.mat", {"trials": cells})
    out = tmp_path / "wh"
    _run(capsys, "import", tmp_path / "cells.mat", out, "--layout", "west-hogan-23", "--groups", "subject")
    assert len([p for p in out.iterdir() if p.is_dir()]) == 34
    c, d, r = _pipeline(capsys, out, tmp_path)
    assert c["converged"] is True
    assert len(d["folds"]) == 7 and d["fitted_percent"] < d["paper_percent"]


def test_pooling_across_subjects_is_hierarchical(session, tmp_path, capsys):
    c = json.loads(_run(capsys, "fit-couplings", session, "-o", tmp_path / "c.json", "--by", "subject", "--json"))
    assert c["converged"] is True and c["pooling"] == "hierarchical" and len(c["groups"]) == 7
    rel = next(x for x in c["relations"] if x["dependent"] == "little_pip_flex")
    assert set(rel["groups"]) == {str(k) for k in range(1, 8)}
    lo, hi = rel["interval95"]
    own = [g["least_squares"]["ratio"] for g in rel["groups"].values()]
    assert lo < np.mean(own) < hi and rel["between_groups_sd"] > 0.5  # people differ


def test_real_data_bad_input_is_one_line(tmp_path, capsys):
    code = main(["import", str(GLOVE), str(tmp_path / "o"), "--layout", "west-hogan-23"])
    err = capsys.readouterr().err
    assert code == 2 and "name them with --groups" in err and err.count("\n") == 1
    code = main(["import", str(GLOVE), str(tmp_path / "o"), "--layout", "west-hogan-23", "--groups", "subject",
                 "--variable", "X_Reach"])
    err = capsys.readouterr().err
    assert code == 2 and "no variable named 'X_Reach' (it has X_Manipulation_bySubject)" in err


LEAP = ROOT.parent / "shared" / "data" / "leap-motion" / "leap-recordings.csv.gz"
MEDIAPIPE = ROOT.parent / "shared" / "data" / "mediapipe"


@pytest.mark.slow
@pytest.mark.skipif(not LEAP.exists(), reason=f"shared Leap Motion data not found at {LEAP}")
def test_leap_hands_calibrate_to_their_bone_lengths():
    """Leap's skeleton has nearly constant bones: calibrated, the fit must find them (within
    1 mm) and follow the points (median residual under 2 mm), hand by hand. Three hands of
    different recordings (both sides) keep the suite short; docs/keypoints.md reports all."""
    import warnings

    import fitting
    from jaxhand.io import read_keypoints

    seqs = read_keypoints(LEAP)
    assert len(seqs) == 22 and {s.side for s in seqs} == {"left", "right"}
    picked = [s for s in seqs if s.label in ("Waiting-110fps", "grab", "three-claps hand 23")]
    assert len(picked) == 3 and {s.side for s in picked} == {"left", "right"}
    for seq in picked:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # identifiability notes on weakly seen bases
            fit = fitting.fit_keypoints(seq.points, side=seq.side, calibrate=True)
        bones = fitting.bone_length_table(seq.points)
        for name in fitting.CALIBRATED_LINKS:
            assert abs(fit.calibration["values_mm"][name] - 1000 * bones[name]) < 1.0, (seq.label, name)
        assert np.nanmedian(fit.residual_mm) < 2.0, seq.label
        assert (fit.status != 3).all()


@pytest.mark.slow
@pytest.mark.skipif(not MEDIAPIPE.exists(), reason=f"shared MediaPipe data not found at {MEDIAPIPE}")
def test_mediapipe_frames_fit_within_limits(tmp_path, capsys):
    import jaxhand

    files = sorted(MEDIAPIPE.glob("*_landmarks.pbtxt"))
    assert len(files) == 4
    for path in files:
        out = tmp_path / f"{path.stem}.csv"
        _run(capsys, "fit-keypoints", path, out, "--calibrate", "--no-plots")
        report = json.loads(out.with_suffix(".json").read_text())
        (seq,) = report["sequences"]
        assert seq["status"] == {"converged": 1} and seq["side_from"] == "file"
        assert seq["residual_median_mm"] < 6.0
        q = jaxhand.read_postures(out)
        lim = jaxhand.joint_limits("active")
        assert ((q >= lim.lower - 1e-6) & (q <= lim.upper + 1e-6)).all()


QUALISYS = ROOT.parent / "shared" / "data" / "mocap-qualisys" / "recording.tsv"


@pytest.mark.slow
@pytest.mark.skipif(not QUALISYS.exists(), reason=f"shared Qualisys data not found at {QUALISYS}")
def test_qualisys_glove_markers_fit_with_defaults():
    """A glove's markers (two per finger, three on the back of the hand) off the joint
    centres: offsets once per session, then every frame (every 6th of the 6,000, to keep the
    suite short; docs/keypoints.md reports the whole recording)."""
    import warnings

    import fitting
    import jaxhand
    from jaxhand.io import read_qualisys_tsv

    rec = read_qualisys_tsv(QUALISYS)
    assert rec.points.shape == (6000, 21, 3) and rec.rate_hz == 100
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # identifiability notes: the fingers move little
        fit = fitting.fit_markers(rec.points[::6], names=rec.names)
    assert len(fit.markers) == 13 and any("right_elbow" in n for n in fit.notes)  # arm and object markers left out
    assert len(fit.status) == 1000 and (fit.status != 3).all() and (fit.status == 0).mean() > 0.95
    assert np.nanmedian(fit.residual_mm) < 2.0
    lim = jaxhand.joint_limits("active")
    assert ((fit.q >= lim.lower - 1e-9) & (fit.q <= lim.upper + 1e-9)).all()
    palm = np.asarray(fit.markers.offsets)[:3]
    assert (palm[:, 1] < 0).all()  # the back-of-hand markers sit on the back of the hand (y is palmar)
    assert np.isfinite(fit.q_stderr).all()
