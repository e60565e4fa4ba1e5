import hashlib
import json

import numpy as np
import pytest

import data_synth as ds
import jaxhand
from jaxhand import coupling_table, joint_index, joint_limits


def test_same_seed_same_users_different_seeds_differ():
    a = ds.sample_users(5, 7)
    b = ds.sample_users(5, 7)
    c = ds.sample_users(5, 8)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(np.asarray(u.geometry.finger_lengths), np.asarray(v.geometry.finger_lengths))
    assert not np.allclose(np.asarray(a[0].geometry.finger_lengths), np.asarray(c[0].geometry.finger_lengths))
    assert {u.side for u in ds.sample_users(40, 1)} == {"left", "right"}


@pytest.mark.parametrize("pop", ["men", "women"])
def test_hand_sizes_match_ansur_within_sampling_error(pop):
    users = ds.sample_users(1500, 11, population=pop)
    L = np.array([u.hand_length for u in users]) * 1000
    B = np.array([u.hand_breadth for u in users]) * 1000
    mL, sL, mB, sB, r = ds.ANSUR[pop]
    n = len(users)
    assert abs(L.mean() - mL) < 4 * sL / np.sqrt(n)
    assert abs(B.mean() - mB) < 4 * sB / np.sqrt(n)
    assert abs(L.std() / sL - 1) < 4 / np.sqrt(2 * n)
    assert abs(np.corrcoef(L, B)[0, 1] - r) < 4 * (1 - r**2) / np.sqrt(n)


@pytest.fixture(scope="module")
def user():
    return ds.sample_users(1, 5)[0]


@pytest.mark.parametrize("grasp", ["circular", "prismatic", "free"])
def test_recordings_stay_within_ranges_and_are_reproducible(user, grasp):
    a = ds.grasp_recording(user.geometry, grasp, 1500, seed=3, deviation_deg=3.0)
    b = ds.grasp_recording(user.geometry, grasp, 1500, seed=3, deviation_deg=3.0)
    np.testing.assert_array_equal(a.q, b.q)
    assert joint_limits().contains(a.q).all()
    assert np.ptp(a.q, axis=0).max() > 0.5  # it moves
    # smooth: no frame-to-frame jump above 5 degrees at 100 Hz
    assert np.degrees(np.abs(np.diff(a.q, axis=0))).max() < 5.0


def test_ratio_recovered_exactly_without_noise_and_within_noise(user):
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 1 / 0.35})
    rec = ds.grasp_recording(user.geometry, "circular", 3000, seed=4, couplings=table, deviation_deg=0.0)
    pip, dip = rec.q[:, joint_index("index_pip_flex")], rec.q[:, joint_index("index_dip_flex")]
    slope = (pip @ dip) / (pip @ pip)
    assert abs(slope - 0.35) < 1e-9
    noisy = ds.grasp_recording(user.geometry, "circular", 3000, seed=4, couplings=table, deviation_deg=2.0)
    pip, dip = noisy.q[:, joint_index("index_pip_flex")], noisy.q[:, joint_index("index_dip_flex")]
    # the PIP carries the deviation; the slope of dip on pip is attenuated by at most the noise share
    assert abs((pip @ dip) / (pip @ pip) - 0.35) < 0.05


def test_pinch_contact_is_exact(user):
    rec = ds.grasp_recording(user.geometry, "pinch", 1200, seed=2)
    idx = np.flatnonzero(rec.pinch_finger >= 0)
    assert len(idx) > 100
    tips = np.asarray(jaxhand.fingertip_positions(user.geometry, rec.q[idx]))
    d = np.linalg.norm(tips[:, 0] - tips[np.arange(len(idx)), rec.pinch_finger[idx]], axis=-1)
    assert d.max() < 1e-6
    assert joint_limits().contains(rec.q).all()


@pytest.mark.parametrize("n", [18, 22])
def test_glove_model_inverts_to_quantisation_accuracy(user, n):
    rec = ds.grasp_recording(user.geometry, "circular", 800, seed=1, deviation_deg=2.0)
    model = ds.CyberGloveModel(n, seed=9, noise_counts=0.0)
    raw = model.to_raw(rec.q, rec.wrist)
    assert raw.dtype == np.uint8 and raw.min() >= 1 and raw.max() <= 254 and raw.shape == (800, n)
    q, wrist = model.to_angles(raw)
    half_count = 0.5 * np.abs(model.gains)  # degrees
    names = model.sensor_names
    for j in model.measured_joints():
        err = np.degrees(np.abs(q[:, joint_index(j)] - rec.q[:, joint_index(j)])).max()
        sensors = [i for i, s in enumerate(names) if j.split("_")[0] in s]
        assert err <= 1.5 * half_count[sensors].max() + 1e-9, j
    # relative abductions are measured too
    for a, b in (("index", "middle"), ("middle", "ring"), ("ring", "little")):
        d_true = rec.q[:, joint_index(f"{a}_mcp_abd")] - rec.q[:, joint_index(f"{b}_mcp_abd")]
        d_est = q[:, joint_index(f"{a}_mcp_abd")] - q[:, joint_index(f"{b}_mcp_abd")]
        assert np.degrees(np.abs(d_true - d_est)).max() <= half_count.max() + 1e-9


def test_glove_saturates_and_rejects_bad_parameters():
    m = ds.CyberGloveModel(22, seed=1, noise_counts=0)
    raw = m.to_raw(np.full((1, 24), 3.0))
    assert raw.min() >= 1 and raw.max() <= 254
    with pytest.raises(ValueError, match="18 or 22"):
        ds.CyberGloveModel(20)
    with pytest.raises(ValueError, match="zero"):
        ds.CyberGloveModel(18, gains=np.zeros(18), offsets=np.zeros(18))


def test_markers_noise_and_occlusion(user):
    q = np.zeros((2000, 24))
    m, truth = ds.marker_positions(user.geometry, q, seed=1, noise_mm=1.0, occlusion_rate=0.05)
    ok = ~np.isnan(m[..., 0])
    assert 0.8 < ok.mean() < 0.999
    err = (m - truth)[ok] * 1000
    assert abs(err.std() - 1.0) < 0.05


def test_write_then_load_is_identical(tmp_path, user):
    path = ds.synthesize_recording(tmp_path / "rec", user, "circular", 300, seed=1, occlusion_rate=0.02)
    rec = jaxhand.load_recording(path)
    gt = ds.grasp_recording(user.geometry, "circular", 300, seed=1, deviation_deg=2.0)
    np.testing.assert_allclose(rec.q, gt.q, rtol=1e-15, atol=1e-15)  # degrees <-> radians, written exactly
    assert rec.raw.shape == (300, 22) and rec.markers.shape == (300, 5, 3)
    meta = json.loads((path / "meta.json").read_text())
    assert meta["version"] == 1 and meta["ground_truth"]["user"]["user_id"] == user.user_id
    digest = hashlib.sha256((path / "recording.csv").read_bytes()).hexdigest()
    path2 = ds.synthesize_recording(tmp_path / "rec2", user, "circular", 300, seed=1, occlusion_rate=0.02)
    assert hashlib.sha256((path2 / "recording.csv").read_bytes()).hexdigest() == digest  # same seed, same bytes


def test_loader_rejects_bad_files_naming_file_and_line(tmp_path, user):
    path = ds.synthesize_recording(tmp_path / "rec", user, "prismatic", 50, seed=1)
    csv = path / "recording.csv"
    lines = csv.read_text().splitlines()
    # truncated: last line cut in half
    csv.write_text("\n".join(lines[:-1] + [lines[-1][: len(lines[-1]) // 2]]) + "\n")
    with pytest.raises(jaxhand.RecordingError, match=r"recording\.csv:51"):
        jaxhand.load_recording(path)
    # corrupted value
    bad = lines[:]
    bad[10] = bad[10].replace(",", ",x", 1)
    csv.write_text("\n".join(bad) + "\n")
    with pytest.raises(jaxhand.RecordingError, match=r"recording\.csv:11: not a number"):
        jaxhand.load_recording(path)
    # missing lines
    csv.write_text("\n".join(lines[:20]) + "\n")
    with pytest.raises(jaxhand.RecordingError, match="truncated"):
        jaxhand.load_recording(path)
    # unknown version
    csv.write_text("\n".join(lines) + "\n")
    meta = json.loads((path / "meta.json").read_text())
    meta["version"] = 99
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(jaxhand.RecordingError, match="unknown format version 99"):
        jaxhand.load_recording(path)
    meta["version"] = 1
    meta["columns"] = meta["columns"] + ["extra_col"]
    (path / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(jaxhand.RecordingError, match="missing columns extra_col"):
        jaxhand.load_recording(path)


def test_glove_byte_stream_drops_and_corrupts_records_a_reader_detects():
    from jaxhand.glove import Record, RecordParser

    model = ds.CyberGloveModel(18, seed=2, drop_prob=0.05, corrupt_prob=0.05)
    raw = model.to_raw(np.zeros((400, 24)))
    data, kept = model.to_records(raw, seed=3)
    assert 0.8 < kept.mean() < 0.97
    recs = [e for e in RecordParser(18).feed(data) if isinstance(e, Record)]
    assert [r.raw for r in recs] == [tuple(raw[i]) for i in np.flatnonzero(kept)]


def test_write_then_load_bit_identical(tmp_path):
    from jaxhand import Recording, load_recording, write_recording

    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (20, 24))
    m = rng.uniform(-0.1, 0.1, (20, 5, 3))
    t = np.arange(20) / 100.0
    write_recording(tmp_path / "r", Recording(t, q, None, m, {}))
    back = load_recording(tmp_path / "r")
    # files hold degrees and mm (written with 17 significant digits): what comes back is the
    # same array up to the two roundings of the unit conversion
    np.testing.assert_array_max_ulp(back.q, q, maxulp=2)
    np.testing.assert_array_max_ulp(back.markers, m, maxulp=2)
    np.testing.assert_array_equal(back.time, t)


@pytest.mark.parametrize("n", [18, 22])
def test_glove_representable_postures(n):
    model = ds.CyberGloveModel(n, seed=2, side="left")
    q = np.random.default_rng(1).uniform(0, 0.6, (40, 24))
    r = model.representable(q)
    np.testing.assert_allclose(model.representable(r), r, atol=1e-12)  # a projection
    # the glove reads the same sensor angles from both, and measures its own joints exactly
    np.testing.assert_allclose(model.sensor_angles_deg(r), model.sensor_angles_deg(q), atol=1e-9)
    for j in model.measured_joints():
        if not j.endswith("_abd"):
            np.testing.assert_allclose(r[:, joint_index(j)], q[:, joint_index(j)], atol=1e-12)
