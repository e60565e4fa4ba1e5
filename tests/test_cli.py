import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import jaxhand
from jaxhand import JOINT_NAMES
from jaxhand.cli import main


def test_fk_prints_mm_for_named_angles(capsys):
    assert main(["fk", "index_mcp_flex=30", "index_pip_flex=45"]) == 0
    out = capsys.readouterr().out
    assert "x (mm)" in out and "index" in out


def test_fk_json_matches_library(capsys, geometry):
    import jaxhand

    assert main(["fk", "--json", *["10"] * 24]) == 0
    data = json.loads(capsys.readouterr().out)
    want = np.asarray(jaxhand.fingertip_positions(geometry, np.radians(np.full(24, 10.0)))) * 1000
    np.testing.assert_allclose(data["fingertips"][0]["ring"], want[3], atol=1e-3)


def test_fk_csv_in_and_out(tmp_path, geometry):
    import jaxhand

    q = np.degrees(np.stack([jaxhand.named_posture("fist"), jaxhand.named_posture("pinch")]))
    src = tmp_path / "angles.csv"
    with open(src, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", *JOINT_NAMES])
        for i, row in enumerate(q):
            w.writerow([i * 0.01, *row])
    dst = tmp_path / "tips.csv"
    assert main(["fk", "--csv", str(src), "-o", str(dst)]) == 0
    rows = list(csv.reader(open(dst)))
    assert rows[0][0] == "thumb_x_mm" and len(rows) == 3
    want = np.asarray(jaxhand.fingertip_positions(geometry, np.radians(q))).reshape(2, -1) * 1000
    np.testing.assert_allclose(np.array(rows[1:], float), want, atol=1e-5)


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["fk", "1", "2", "3"], "expected 24 angles"),
        (["fk", "pinky_mcp_flex=3"], "unknown joint"),
        (["fk", "index_mcp_flex=abc"], "not a number"),
        (["fk", "--csv", "/nonexistent.csv"], "cannot read"),
        (["plot", "--posture", "wave"], "unknown posture"),
    ],
)
def test_cli_errors_are_one_line(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1


def test_fk_csv_bad_row_names_line(tmp_path, capsys):
    src = tmp_path / "bad.csv"
    src.write_text(",".join(JOINT_NAMES) + "\n" + ",".join(["0"] * 24) + "\n" + ",".join(["x"] * 24) + "\n")
    assert main(["fk", "--csv", str(src)]) == 2
    assert "bad.csv:3" in capsys.readouterr().err


def test_plot_writes_a_real_png(tmp_path):
    import matplotlib.image as mpimg

    out = tmp_path / "hands.png"
    assert main(["plot", "--posture", "flat", "--posture", "fist", "-o", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.shape[0] > 200 and img.shape[1] > 600
    # something other than background was drawn in colour: the finger lines
    rgb = img[..., :3]
    coloured = (rgb.max(-1) - rgb.min(-1)) > 0.3
    assert coloured.mean() > 0.002


def test_info_reports_the_native_kernel(capsys):
    import jaxhand

    assert main(["info", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    status = jaxhand.native_kernel_status()
    assert data["jaxhand"] == jaxhand.__version__
    assert data["native_fk_kernel"] == {"available": status.available, "reason": status.reason,
                                        "library": status.library, "variant": status.variant}
    assert main(["info"]) == 0
    assert "native float32 FK kernel: " in capsys.readouterr().out


def test_console_script_help(capsys):
    r = subprocess.run([sys.executable, "-m", "jaxhand.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    from jaxhand.cli import build_parser

    parser = build_parser()
    for cmd in ("demo", "fk", "plot", "ik", "reconstruct", "report", "synth", "record", "emulate-glove", "calibrate",
                "import", "fit-couplings", "fit-description", "fit-keypoints", "export", "info"):
        assert cmd in r.stdout
        with pytest.raises(SystemExit) as e:  # the parser in process: one interpreter, not fifteen
            parser.parse_args([cmd, "--help"])
        assert e.value.code == 0 and "usage:" in capsys.readouterr().out


@pytest.mark.slow
def test_fit_commands_on_a_synthetic_session(tmp_path, capsys):
    """import -> fit-couplings -> fit-description -> reconstruct with the fitted file, on data
    whose truth is known (the real-data twin is tests/test_real_data.py)."""
    import data_synth as ds

    sess = ds.synthesize_session(tmp_path / "s", user_seed=2, grasps=("circular", "prismatic"), frames=1500)
    assert main(["fit-couplings", str(sess), "--grasp", "circular", "-o", str(tmp_path / "c.json"), "--json"]) == 0
    c = json.loads(capsys.readouterr().out)
    assert c["converged"] and len(c["relations"]) == 15
    truth = json.loads((sess / "circular" / "meta.json").read_text())["ground_truth"]["couplings"]["relations"]
    want = {(r["dependent"], r["independent"]): r["ratio"] for r in truth}
    for r in c["relations"]:
        if r["determined"] and r["dependent"].endswith("pip_flex"):
            assert r["interval95"][0] - 0.1 < want[(r["dependent"], r["independent"])] < r["interval95"][1] + 0.1
    assert main(["fit-description", str(sess), "-k", "9", "-o", str(tmp_path / "d.json"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert len(d["names"]) == 9 and d["cross_validated_by"].startswith("5 contiguous")
    assert main(["reconstruct", str(sess / "circular"), "--description", str(tmp_path / "d.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 1500
    assert main(["reconstruct", str(sess / "circular"), "--description", str(tmp_path / "c.json"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["description"] == "circular-posterior"
    # a posture CSV written by another tool, through the jaxhand layout
    q = jaxhand.load_recording(sess / "prismatic").q
    csv_path = tmp_path / "other.csv"
    csv_path.write_text(",".join(jaxhand.JOINT_NAMES) + "\n" + "\n".join(",".join(f"{v:.9f}" for v in r)
                                                                      for r in np.degrees(q)) + "\n")
    assert main(["import", str(csv_path), str(tmp_path / "imp"), "--layout", "jaxhand", "--rate-hz", "100",
                 "--grasp", "prismatic", "--json"]) == 0
    imp = json.loads(capsys.readouterr().out)
    assert imp["frames"] == 1500 and imp["filled_joints"] == {} and not imp["rate_assumed"]
    assert main(["fit-couplings", str(tmp_path / "imp"), "--grasp", "prismatic", "-o", str(tmp_path / "p.json"),
                 "--no-plots", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["converged"]
    assert main(["import", str(csv_path), str(tmp_path / "imp"), "--layout", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown layout 'nope'" in err and len(err.strip().splitlines()) == 1


def test_calibrate_with_glove_sensors_and_posterior(tmp_path, capsys):
    import data_synth as ds
    from jaxhand.glove import calibration_from_gains

    sess = ds.synthesize_session(tmp_path / "s", user_seed=3, grasps=("free",), frames=700)
    truth = json.loads((sess / "session.json").read_text())["ground_truth"]["glove_model"]
    g, o = np.array(truth["gains_deg_per_count"]), np.array(truth["offsets_counts"])
    start = calibration_from_gains(truth["n_sensors"], g * 1.03, o + 1.0, truth["thumb_cross"], truth["side"])
    start.save(tmp_path / "start.json")
    assert main(["calibrate", str(sess), "-o", str(tmp_path / "u.json"), "--glove-calibration",
                 str(tmp_path / "start.json"), "--fit-sensors"]) == 0
    text = capsys.readouterr().out
    assert "gain (deg/count)" in text and "u.glove.json" in text
    out = json.loads((tmp_path / "u.json").read_text())
    assert out["fit"]["sensors"]["calibration_file"] == "u.glove.json"
    # the hand and sensors reported are one optimum (the undetermined sensor parameters held at
    # their start while the rest is refitted), not fitted values mixed with reset ones (10 mm)
    assert out["fit"]["residual_rms_mm"]["markers"] < 5.0
    from jaxhand.glove import SensorCalibration

    fitted = SensorCalibration.load(tmp_path / "u.glove.json")
    # the fitted gains moved back towards the truth from the 3 % error they started with
    i = fitted.sensor_names.index("index_mcp")
    assert abs(fitted.gains_deg[i] / g[i] - 1) < 0.03
    assert main(["calibrate", str(sess), "-o", str(tmp_path / "p.json"), "--posterior-steps", "150", "--json"]) == 0
    post = json.loads((tmp_path / "p.json").read_text())["posterior"]
    assert post["steps"] == 150 and len(post["parameters"]) == 19 and (tmp_path / "p.chain.npz").exists()
    assert main(["calibrate", str(sess), "-o", str(tmp_path / "x.json"), "--fit-sensors"]) == 2
    assert "--glove-calibration" in capsys.readouterr().err


def test_the_command_keeps_compiled_programs_between_processes(tmp_path):
    """`jaxhand` (an application) uses JAX's persistent compilation cache; the library and
    in-process `main()` calls do not touch global flags."""
    env = {**__import__("os").environ, "JAXHAND_XLA_CACHE": str(tmp_path / "xla")}
    # a command whose programs take over the cache's 0.1 s to compile (fk's native kernel call does not)
    np.save(tmp_path / "q.npy", np.zeros((3, 24)))
    code = f"from jaxhand.cli import console; console(['reconstruct', {str(tmp_path / 'q.npy')!r}, '--json'])"
    for _ in range(2):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
    assert any((tmp_path / "xla").iterdir())
    import jax

    before = jax.config.jax_compilation_cache_dir  # the test run's own cache (conftest)
    assert main(["fk", "index_mcp_flex=30", "--json"]) == 0
    assert jax.config.jax_compilation_cache_dir == before  # untouched by main() in this process
