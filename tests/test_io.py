"""jaxhand.io: importers of other tools' joint-angle files, layouts, sessions, description files."""

import json

import numpy as np
import pytest
import scipy.io

import jaxhand
import jaxhand.glove
from jaxhand.io import Layout, RecordingError, get_layout, import_angles, load_session, read_angles

WH = get_layout("west-hogan-23")


def _wh_table(rng, n=300):
    """A (n, 23) table in the west-hogan-23 convention: radians, flexion negative."""
    t = np.linspace(0, 6 * np.pi, n)
    x = np.zeros((n, 23))
    for j, c in enumerate(WH.columns):
        amp = 0.05 if ("ABD" in c or c.startswith("W")) else 0.4
        x[:, j] = amp * np.sin(t * (1 + 0.1 * j) + j) + rng.normal(0, 0.01, n)
        if c.endswith(("MCP", "PIP", "DIP")) or c in ("T Rot", "PA"):
            x[:, j] -= 0.6  # flexed: negative in this convention
    return x


def test_west_hogan_mapping_signs_and_fill_rules(rng):
    x = _wh_table(rng)
    M, b, E, e = WH.matrix(WH.columns)
    q = x @ M.T + b
    col = {c: i for i, c in enumerate(WH.columns)}
    j = jaxhand.joint_index
    np.testing.assert_allclose(q[:, j("index_pip_flex")], -x[:, col["I PIP"]])
    np.testing.assert_allclose(q[:, j("thumb_tmc_flex")], -x[:, col["T Rot"]])
    np.testing.assert_allclose(q[:, j("ring_mcp_abd")], x[:, col["R ABD"]])
    # the palm arch reaches the CMC joints in proportion to the glove's arch weights
    w = jaxhand.glove.ARCH_WEIGHTS
    ratio = q[:, j("little_cmc_flex")] / q[:, j("ring_cmc_flex")]
    np.testing.assert_allclose(ratio, w["little_cmc_flex"] / w["ring_cmc_flex"])
    # and, through the glove's own joint->sensor map, back to the palm arch reading
    arch = sum(wt * q[:, j(n)] for n, wt in w.items())
    np.testing.assert_allclose(arch, -x[:, col["PA"]], atol=1e-12)
    assert set(WH.filled) == {f"{f}_cmc_flex" for f in ("index", "middle", "ring", "little")}
    assert list(WH.extra) == ["wrist_pitch", "wrist_yaw"]


def test_cyberglove_22_layout_inverts_the_glove_model(rng):
    """Sensor angles made by the glove's joint->sensor map come back to the joints it measures."""
    lay = get_layout("cyberglove-22")
    S = jaxhand.glove.joint_to_sensor_matrix(22)  # (22, 26)
    q = rng.uniform(-0.3, 0.6, (50, 24))
    q[:, jaxhand.joint_index("middle_mcp_abd")] = 0.0  # the reference finger
    for n, w in jaxhand.glove.ARCH_WEIGHTS.items():  # CMC joints in the arch rule's proportions
        q[:, jaxhand.joint_index(n)] = w * 0.2
    sensors_deg = np.degrees(np.hstack([q, np.zeros((50, 2))]) @ S.T)
    M, b, _, _ = lay.matrix(lay.columns)
    np.testing.assert_allclose(sensors_deg @ M.T + b, q, atol=1e-10)
    assert "middle_mcp_abd" in lay.filled


@pytest.mark.parametrize("fmt", ["csv", "tsv", "npy", "npz", "mat", "mat73"])
def test_every_format_imports_to_the_same_session(tmp_path, rng, fmt):
    x = _wh_table(rng, 200)
    path = tmp_path / f"angles.{fmt.replace('73', '')}"
    if fmt in ("csv", "tsv"):
        sep = "," if fmt == "csv" else "\t"
        path.write_text(sep.join(WH.columns) + "\n" + "\n".join(sep.join(f"{v:.17g}" for v in r) for r in x) + "\n")
    elif fmt == "npy":
        np.save(path, x)
    elif fmt == "npz":
        np.savez(path, angles=x)
    elif fmt == "mat":
        scipy.io.savemat(path, {"angles": x})
    else:  # MATLAB v7.3 is HDF5 with column-major arrays
        h5py = pytest.importorskip("h5py")
        with h5py.File(path, "w", userblock_size=512) as f:
            f.create_dataset("angles", data=x.T)
            f["angles"].attrs["MATLAB_class"] = np.bytes_("double")
        with open(path, "r+b") as fh:  # the text header MATLAB writes into the user block
            fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Dec 14 10:00:00 2026 HDF5 schema 1.00 .")
    summary = import_angles(path, tmp_path / "out", "west-hogan-23", rate_hz=50)
    rec = load_session(tmp_path / "out")["recording-1"]
    M, b, _, _ = WH.matrix(WH.columns)
    np.testing.assert_allclose(rec.q, x @ M.T + b, atol=1e-12)
    np.testing.assert_allclose(rec.time, np.arange(200) / 50)
    np.testing.assert_allclose(rec.extra["wrist_pitch"], x[:, WH.columns.index("W Pitch")], atol=1e-12)
    assert rec.meta["filled_joints"] == WH.filled and summary.frames == 200


def test_groups_of_a_numeric_array_and_of_a_cell_array(tmp_path, rng):
    x = np.stack([_wh_table(rng, 120) for _ in range(3)], axis=2)  # frames x columns x subject
    scipy.io.savemat(tmp_path / "array.mat", {"X": x})
    import_angles(tmp_path / "array.mat", tmp_path / "a", "west-hogan-23", groups="subject")
    a = load_session(tmp_path / "a")
    assert sorted(a) == ["subject-1", "subject-2", "subject-3"]
    assert a["subject-2"].meta["labels"] == {"subject": 2}
    # the same data as a MATLAB cell array of subjects x objects
    cells = np.empty((3, 2), dtype=object)
    for s in range(3):
        for o in range(2):
            cells[s, o] = x[o * 60:(o + 1) * 60, :, s]
    scipy.io.savemat(tmp_path / "cells.mat", {"data": cells})
    import_angles(tmp_path / "cells.mat", tmp_path / "c", "west-hogan-23", groups="subject,object")
    c = load_session(tmp_path / "c")
    assert len(c) == 6 and c["subject-3_object-2"].meta["labels"] == {"subject": 3, "object": 2}
    np.testing.assert_allclose(c["subject-3_object-2"].q, a["subject-3"].q[60:], atol=1e-12)
    # the same cell array in a MATLAB v7.3 (HDF5) file: column-major, cells as object references
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "cells73.mat", "w") as f:
        refs = np.empty((2, 3), dtype=h5py.ref_dtype)
        grp = f.create_group("#refs#")
        for s in range(3):
            for o in range(2):
                refs[o, s] = grp.create_dataset(f"c{s}{o}", data=cells[s, o].T).ref
        f.create_dataset("data", data=refs, dtype=h5py.ref_dtype)
        f.create_dataset("rate", data=np.array([[100.0]]))  # not a table: the table is picked
    import_angles(tmp_path / "cells73.mat", tmp_path / "c73", "west-hogan-23", groups="subject,object")
    c73 = load_session(tmp_path / "c73")
    np.testing.assert_allclose(c73["subject-3_object-2"].q, c["subject-3_object-2"].q, atol=1e-12)
    # a cell of cells (data{subject}{object}) beside variables that are not tables
    nested = np.empty((1, 3), dtype=object)
    for s in range(3):
        inner = np.empty((1, 2), dtype=object)
        inner[0, 0], inner[0, 1] = cells[s, 0], cells[s, 1]
        nested[0, s] = inner
    names = np.empty((1, 3), dtype=object)
    names[0, :] = ["ann", "bob", "cy"]
    scipy.io.savemat(tmp_path / "nested.mat", {"trials": nested, "subject_names": names, "rate": 100.0})
    import_angles(tmp_path / "nested.mat", tmp_path / "n", "west-hogan-23", groups="subject,object")
    n = load_session(tmp_path / "n")
    assert sorted(n) == sorted(c)
    np.testing.assert_allclose(n["subject-2_object-1"].q, c["subject-2_object-1"].q, atol=1e-12)
    assert n["subject-2_object-1"].meta["variable"] is None  # chosen as the only table in the file
    # two tables in one file (reach and manipulation): both imported, labelled by variable
    scipy.io.savemat(tmp_path / "two.mat", {"X_Reach": x[:60], "X_Manip": x, "rate": 100.0})
    import_angles(tmp_path / "two.mat", tmp_path / "two", "west-hogan-23", groups="subject")
    two = load_session(tmp_path / "two")
    assert len(two) == 6 and two["variable-X_Manip_subject-2"].meta["labels"] == {"variable": "X_Manip", "subject": 2}
    np.testing.assert_allclose(two["variable-X_Manip_subject-2"].q, a["subject-2"].q, atol=1e-12)
    # one name for two cell axes: the unnamed axis gets a default name, nothing is lost
    summary = import_angles(tmp_path / "cells.mat", tmp_path / "c1", "west-hogan-23", groups="subject")
    assert summary.frames == 360 and load_session(tmp_path / "c1")["subject-1_group2-2"].meta["labels"]["subject"] == 1
    # a plain 2-D array named as one subject: its table is labelled subject 1
    scipy.io.savemat(tmp_path / "one.mat", {"X": x[:, :, 0]})
    import_angles(tmp_path / "one.mat", tmp_path / "one", "west-hogan-23", groups="subject")
    assert load_session(tmp_path / "one")["subject-1"].meta["labels"] == {"subject": 1}
    # a 1 x 3 cell array (MATLAB's row of cells) squeezes to one axis
    row = np.empty((1, 3), dtype=object)
    for s in range(3):
        row[0, s] = x[:, :, s].T  # stored (columns, frames): transposed back
    scipy.io.savemat(tmp_path / "row.mat", {"data": row})
    import_angles(tmp_path / "row.mat", tmp_path / "r", "west-hogan-23", groups="subject")
    np.testing.assert_allclose(load_session(tmp_path / "r")["subject-3"].q, a["subject-3"].q, atol=1e-12)


def test_missing_values_are_dropped_and_counted_and_out_of_range_reported(tmp_path, rng):
    x = _wh_table(rng, 100)
    x[5, 3] = np.nan
    x[7, 4] = -3.0  # I MCP: 172 deg of flexion, past Table III
    np.save(tmp_path / "x.npy", x)
    s = import_angles(tmp_path / "x.npy", tmp_path / "o", "west-hogan-23")
    rec = load_session(tmp_path / "o")["recording-1"]
    assert s.recordings[0].dropped == 1 and len(rec.q) == 99
    assert 5 not in rec.labels["frame"] and rec.labels["frame"][6] == 7
    assert s.out_of_range_total()["index_mcp_flex"] >= 1
    assert "index_mcp_flex" in s.report()


def test_user_layout_json_and_jaxhand_layout(tmp_path, rng):
    lay = {"name": "mine", "unit": "deg", "columns": ["a", "b"],
           "joints": {"index_pip_flex": {"column": "a", "sign": -1, "scale": 2.0, "offset": 5.0},
                      "index_dip_flex": {"terms": {"a": 0.5, "b": 0.5}}}}
    (tmp_path / "mine.json").write_text(json.dumps(lay))
    (tmp_path / "x.csv").write_text("b,a\n10,20\n30,40\n")
    _, recs, _ = read_angles(tmp_path / "x.csv", tmp_path / "mine.json")
    q = recs[0].q
    np.testing.assert_allclose(np.degrees(q[:, jaxhand.joint_index("index_pip_flex")]), [-35, -75])
    np.testing.assert_allclose(np.degrees(q[:, jaxhand.joint_index("index_dip_flex")]), [15, 35])
    assert Layout.load(tmp_path / "mine.json").filled["thumb_tmc_abd"].startswith("not in the source")
    # the jaxhand layout reads JOINT_NAMES columns in degrees
    deg = rng.uniform(-10, 40, (4, 24))
    (tmp_path / "p.csv").write_text(",".join(jaxhand.JOINT_NAMES) + "\n"
                                   + "\n".join(",".join(map(str, r)) for r in deg))
    _, recs, _ = read_angles(tmp_path / "p.csv", "jaxhand")
    np.testing.assert_allclose(recs[0].q, np.radians(deg))


@pytest.mark.parametrize("case, match", [
    ("unknown_layout", "unknown layout 'west-hogan-24'"),
    ("missing_column", "needs column 'I PIP', which the file lacks"),
    ("missing_variable", "no variable named 'nope'"),
    ("wrong_cell_width", r"data\{2,1\}: has 22 columns; layout 'west-hogan-23' needs 23"),
    ("ungrouped_axis", "name them with --groups"),
    ("degrees_as_radians", "look like degrees"),
    ("not_a_number", r"x.csv:3: 'T MCP' is not a number"),
    ("no_table_variable", "none of its 2 variables"),
    ("directory", "is a directory"),
    ("unknown_suffix", "unknown file type '.xlsx'"),
])
def test_bad_input_is_one_line_naming_it(tmp_path, rng, case, match):
    x = _wh_table(rng, 50)
    src, kw, layout = tmp_path / "x.mat", {}, "west-hogan-23"
    if case == "unknown_layout":
        scipy.io.savemat(src, {"X": x})
        layout = "west-hogan-24"
    elif case == "missing_column":
        src = tmp_path / "x.csv"
        cols = [c for c in WH.columns if c != "I PIP"]
        src.write_text(",".join(cols) + "\n" + ",".join("0" for _ in cols) + "\n")
    elif case == "missing_variable":
        scipy.io.savemat(src, {"X": x})
        kw["variable"] = "nope"
    elif case == "wrong_cell_width":
        cells = np.empty((2, 1), dtype=object)
        cells[0, 0], cells[1, 0] = x, x[:, :22]
        scipy.io.savemat(src, {"data": cells})
        kw["groups"] = "subject"
    elif case == "ungrouped_axis":
        scipy.io.savemat(src, {"X": np.stack([x, x], 2)})
    elif case == "degrees_as_radians":
        scipy.io.savemat(src, {"X": np.degrees(x)})
    elif case == "not_a_number":
        src = tmp_path / "x.csv"
        src.write_text(",".join(WH.columns) + "\n" + ",".join("0" for _ in WH.columns) + "\n"
                       + ",".join(["0", "abc"] + ["0"] * 21) + "\n")
    elif case == "no_table_variable":
        scipy.io.savemat(src, {"names": np.array(["a", "b"]), "rate": 100.0})
    elif case == "directory":
        src = tmp_path / "d.csv"
        src.mkdir()
    elif case == "unknown_suffix":
        src = tmp_path / "x.xlsx"
        src.write_bytes(b"PK")
    with pytest.raises(ValueError, match=match) as e:
        import_angles(src, tmp_path / "out", layout, **kw)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "out").exists()  # nothing half-made


def test_an_existing_session_is_not_overwritten_without_force(tmp_path, rng):
    np.save(tmp_path / "x.npy", _wh_table(rng, 40))
    import_angles(tmp_path / "x.npy", tmp_path / "o", "west-hogan-23")
    with pytest.raises(RecordingError, match="exists and is not empty"):
        import_angles(tmp_path / "x.npy", tmp_path / "o", "west-hogan-23")
    import_angles(tmp_path / "x.npy", tmp_path / "o", "west-hogan-23", rate_hz=10, force=True)
    assert load_session(tmp_path / "o")["recording-1"].meta["rate_hz"] == 10
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("years of work")
    with pytest.raises(RecordingError, match="not a jaxhand session"):
        import_angles(tmp_path / "x.npy", tmp_path / "precious", "west-hogan-23", force=True)
    assert (tmp_path / "precious" / "thesis.tex").read_text() == "years of work"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]


def test_description_files_round_trip_and_fit_couplings_outputs_load(tmp_path, rng):
    d = jaxhand.ReducedDescription.fit(np.asarray(jaxhand.reduced_description("circular-9").expand(
        rng.uniform(-0.3, 0.6, (200, 9)))), jaxhand.reduced_description("circular-9").names, name="mine")
    d.save(tmp_path / "d.json", {"fit": {"note": "kept beside the description"}})
    back = jaxhand.reduced_description(tmp_path / "d.json")
    np.testing.assert_allclose(np.asarray(back.matrix), np.asarray(d.matrix), atol=1e-12)
    np.testing.assert_allclose(np.asarray(back.offset), np.asarray(d.offset), atol=1e-12)
    assert back.names == d.names and back.name == "mine"
    table = jaxhand.coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 4.0})
    (tmp_path / "c.json").write_text(json.dumps({"table": table.to_dict(), "converged": True}))
    from_c = jaxhand.reduced_description(str(tmp_path / "c.json"))
    assert from_c.names == jaxhand.reduced_description("circular-9").names
    row = np.asarray(from_c.matrix)[jaxhand.joint_index("index_pip_flex")]
    assert row[from_c.names.index("index_dip_flex")] == pytest.approx(4.0)
    (tmp_path / "bad.json").write_text("{\"table\": 3}")
    with pytest.raises(ValueError, match="bad.json: neither"):
        jaxhand.reduced_description(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="unknown description"):
        jaxhand.reduced_description("circular-7")
