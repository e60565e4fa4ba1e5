import json
import subprocess
import sysconfig
from pathlib import Path

import numpy as np
import pytest


def _jaxhand(*args):
    """The installed ``jaxhand`` command, the README's main job, in a fresh process: float32
    (JAX's default; the suite's float64 is this process's flag only), as users run it. Its
    compiled programs go to the suite's cache folder (``JAXHAND_XLA_CACHE``, conftest)."""
    exe = Path(sysconfig.get_path("scripts")) / "jaxhand"
    assert exe.exists(), f"the jaxhand command is not installed at {exe}"
    r = subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


@pytest.mark.slow
def test_demo_end_to_end_recovers_the_synthetic_truth(tmp_path):
    out = tmp_path / "demo"
    text = _jaxhand("demo", "--out", str(out), "--frames", "2000", "--steps", "1500")
    for heading in ("Hand model", "Table IV", "Table V", "Table VI", "Time per step"):
        assert heading in text
    rep = json.loads((out / "report.json").read_text())
    # link lengths: within 1.5 mm of the truth (synthetic user, 1 mm marker noise)
    assert rep["max_length_error_mm"] < 1.5
    assert rep["held_out"]["improvement_mm"] > 0
    assert rep["glove_calibration"]["max_gain_error_percent"] < 2.0
    assert rep["glove_calibration"]["max_offset_error_counts"] < 1.0
    # the session was generated with the paper's ratios: every interval covers them for most relations
    for grasp in ("circular", "prismatic"):
        rels = rep["couplings"][grasp]["relations"]
        cover = np.mean([r["interval95"][0] <= r["paper"] <= r["interval95"][1] for r in rels])
        assert cover >= 0.8
    for f in rep["figures"]:
        assert (out / f.split("/")[-1]).stat().st_size > 10_000
    # --session runs the same pipeline on an existing session (a short chain: only the
    # lengths are checked here, and sampling continues until converged anyway)
    again = json.loads(_jaxhand("demo", "--out", str(tmp_path / "again"), "--session", str(out / "session"),
                                "--steps", "200", "--json"))
    assert again["max_length_error_mm"] < 1.5
