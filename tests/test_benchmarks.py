"""benchmarks/run.py runs its scripts and gathers their figures (no timings are checked)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_runner_gathers_the_figures_of_its_scripts_with_targets(tmp_path):
    out = tmp_path / "results.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--only", "pipeline",
                           "reconstruct", "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["quick"] and not res["failed"] and res["machine"]["cores"] >= 1
    keys = {f["key"]: f for f in res["figures"]}
    assert set(keys) == {"pipeline.glove.1", "pipeline.glove.public.1", "reconstruct.float32.1e3"}
    glove = keys["pipeline.glove.1"]
    assert glove["unit"] == "us" and glove["value"] > 0 and glove["peer_value"] > 0
    assert glove["target"] == "<= 100" and glove["met"] in ("met", "NOT met")
    assert keys["reconstruct.float32.1e3"]["met"] is None  # no target at that size
    assert keys["pipeline.glove.public.1"]["met"] is None and keys["pipeline.glove.public.1"]["value"] > 0
    assert "figure" in proc.stdout and "glove record" in proc.stdout


def test_first_calls_are_timed_each_in_a_fresh_process(tmp_path):
    """benchmarks/first_calls.py: one row per entry point and case, its first call (s) and
    the call again (ms), from a child process of its own."""
    out = tmp_path / "first.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "first_calls.py"), "--only", "bone_lengths",
                           "expand", "--cases", "float32:1", "float64:3", "--json", str(out)], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads(out.read_text())
    assert [(r["key"], r["dtype"], r["batch"]) for r in rows] == [
        ("first.bone_lengths.float32.1", "float32", 1), ("first.bone_lengths.float64.3", "float64", 3),
        ("first.expand.float32.1", "float32", 1), ("first.expand.float64.3", "float64", 3)]
    assert all(r["first_s"] > 0 and r["value"] > 0 and r["unit"] == "ms" for r in rows)
