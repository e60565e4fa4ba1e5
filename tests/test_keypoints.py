"""Keypoints of the model, their converters, the keypoint solver and fit_keypoints.

Oracles: the plain DH product (``forward_kinematics``) for the keypoints; synthetic
hands (random users, postures within the limits, a random rigid frame, 1 mm noise) for
the fits, whose errors and intervals are checked against the known truth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import fitting
import jaxhand
from jaxhand.io import RecordingError, read_keypoints


def _synthetic(n, seed=0, side="right", noise_m=0.0, length=0.176):
    rng = np.random.default_rng(seed)
    lim = jaxhand.joint_limits("active")
    truth = jaxhand.HandGeometry.from_hand_size(length, length * 0.45, side=side)
    q = rng.uniform(lim.lower, lim.upper, (n, 24))
    kp = np.asarray(jaxhand.keypoints(truth, q))
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(0, 0.3, (n, 3))
    y = np.einsum("nij,nkj->nki", R, kp) + t[:, None] + rng.normal(0, noise_m, kp.shape)
    return truth, q, y, R, t


# --- the keypoints ----------------------------------------------------------------------

@pytest.mark.parametrize("side", ["right", "left"])
def test_keypoints_are_the_dh_chain_joint_centres(side):
    g = jaxhand.HandGeometry.from_hand_size(0.19, 0.086, side=side)
    q = np.random.default_rng(1).uniform(-1, 1, (7, 24))
    kp = np.asarray(jaxhand.keypoints(g, q))
    F = np.asarray(jaxhand.forward_kinematics(g, q))[..., :3, 3]  # frame after each joint
    expect = [np.zeros((7, 3)), np.broadcast_to(np.asarray(g.bases)[0, :3, 3], (7, 3)), F[:, 1], F[:, 2], F[:, 3]]
    for o in (4, 9, 14, 19):
        expect += [F[:, o], F[:, o + 2], F[:, o + 3], F[:, o + 4]]
    np.testing.assert_allclose(kp, np.stack(expect, 1), atol=1e-14)
    np.testing.assert_allclose(kp[:, [4, 8, 12, 16, 20]], np.asarray(jaxhand.fingertip_positions(g, q)), atol=1e-15)
    # the bones of a model hand are its link lengths
    L = g.link_lengths_mm()
    assert np.allclose(jaxhand.bone_lengths(kp) * 1000, [L[name] for _a, _b, name in jaxhand.BONES])


def test_keypoint_names_are_mediapipes_order():
    names = jaxhand.KEYPOINT_NAMES
    assert len(names) == 21 and names[:5] == ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip")
    assert names[5:9] == ("index_mcp", "index_pip", "index_dip", "index_tip") and names[-1] == "little_tip"


@given(hnp.arrays(float, (3, 21, 3), elements=st.floats(-1, 1)))
def test_orders_round_trip(points):
    for order in ("mediapipe", "openpose", "mano"):
        there = jaxhand.convert_keypoints(points, "jaxhand", order)
        np.testing.assert_array_equal(jaxhand.convert_keypoints(there, order, "jaxhand"), points)
    leap = jaxhand.convert_keypoints(points, "jaxhand", "leap")
    assert leap.shape == (3, 25, 3)
    back = jaxhand.convert_keypoints(leap, "leap", "jaxhand")
    np.testing.assert_array_equal(back[:, 1:], points[:, 1:])
    assert np.isnan(back[:, 0]).all()  # Leap has no wrist point among its bones


def test_mano_order_is_the_mano_layer_s():
    mano = jaxhand.KEYPOINT_ORDERS["mano"]
    assert mano[0] == "wrist" and mano[1:4] == ("index_mcp", "index_pip", "index_dip")
    assert mano[7:10] == ("little_mcp", "little_pip", "little_dip") and mano[13:16] == ("thumb_cmc", "thumb_mcp", "thumb_ip")
    assert mano[16:] == ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip")
    with pytest.raises(ValueError, match="unknown keypoint order"):
        jaxhand.convert_keypoints(np.zeros((21, 3)), "kinect")
    with pytest.raises(ValueError, match=r"\(\.\.\., 16, 3\)|\(\.\.\., 21, 3\)"):
        jaxhand.convert_keypoints(np.zeros((16, 3)), "mano")


# --- the solver -------------------------------------------------------------------------

@pytest.mark.parametrize("side", ["right", "left"])
def test_noise_free_round_trip_is_exact(side):
    truth, q, y, R, t = _synthetic(64, seed=2, side=side)
    sol = jaxhand.solve_keypoints(truth, y)
    assert (np.asarray(sol.result) == 0).all()
    assert np.nanmax(np.asarray(sol.residual_mm)) < 1e-3  # 1e-6 m
    np.testing.assert_allclose(np.asarray(sol.wrist)[:, :3, :3], R, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sol.wrist)[:, :3, 3], t, atol=1e-6)
    lim = jaxhand.joint_limits("active")
    assert (np.asarray(sol.q) >= lim.lower - 1e-12).all() and (np.asarray(sol.q) <= lim.upper + 1e-12).all()
    # a warm start and another step count run the same compiled program (they are traced)
    from jaxhand._ik_points import _solve_jit

    programs = _solve_jit._cache_size()
    warm = jaxhand.solve_keypoints(truth, y, q0=sol.q, wrist0=sol.wrist, max_steps=7)
    assert _solve_jit._cache_size() == programs
    assert (np.asarray(warm.result) == 0).all() and np.asarray(warm.iterations).max() <= 7
    np.testing.assert_allclose(np.asarray(warm.q), np.asarray(sol.q), atol=1e-9)
    # the other hand too (its side is traced): the mirror image of these points is that
    # hand in the same posture
    other = jaxhand.solve_keypoints(truth.mirrored(), y * np.array([1.0, 1.0, -1.0]))
    assert _solve_jit._cache_size() == programs
    assert (np.asarray(other.result) == 0).all()
    np.testing.assert_allclose(np.asarray(other.q), np.asarray(sol.q), atol=1e-6)


def test_solver_reports_each_frame(monkeypatch):
    truth, q, y, _R, _t = _synthetic(64, seed=3)  # 64: the batch size other tests compile
    y = y.copy()
    y[1] = np.nan  # all missing
    y[2, :17] = np.nan  # 4 points left: too few
    y[3, [2, 7, 11]] = np.nan  # a few missing: still a hand
    y[4] *= 1000.0  # millimetres
    sol = jaxhand.solve_keypoints(truth, y)
    assert list(np.asarray(sol.result)[:6]) == [0, 3, 3, 0, 3, 0] and (np.asarray(sol.result)[6:] == 0).all()
    assert np.isnan(np.asarray(sol.q)[[1, 2, 4]]).all() and np.isfinite(np.asarray(sol.q)[[0, 3, 5]]).all()
    assert np.isnan(np.asarray(sol.residual_mm)[3, [2, 7, 11]]).all()
    np.testing.assert_allclose(np.asarray(sol.q)[3], q[3], atol=1e-3)
    # a large batch runs in chunks, the last padded to a bucket (here: chunks of 64, 64 + 36)
    from jaxhand import _ik_points

    more = np.concatenate([y, _synthetic(36, seed=5)[2]])
    monkeypatch.setattr(_ik_points, "CHUNK", 64)
    chunked = jaxhand.solve_keypoints(truth, more)
    for name in ("q", "wrist", "residual_mm", "result", "iterations"):
        np.testing.assert_array_equal(getattr(chunked, name)[:64], getattr(sol, name))
    np.testing.assert_array_equal(chunked.q[64:], jaxhand.solve_keypoints(truth, more[64:]).q)
    with pytest.raises(ValueError, match=r"\(\.\.\., 21, 3\)"):
        jaxhand.solve_keypoints(truth, np.zeros((4, 20, 3)))
    with pytest.raises(ValueError, match="weights must be >= 0"):
        jaxhand.solve_keypoints(truth, y[:1], weights=-np.ones(21))


def test_a_small_batch_runs_both_passes_in_one_program(monkeypatch):
    """A batch of up to SAME_PROGRAM_BUCKET frames runs its second pass (the frames still
    going after FIRST_PASS_STEPS) at its own bucket, through the program its first pass
    compiled, with each frame's answer what the smaller straggler bucket gives it."""
    from jaxhand import _ik_points

    monkeypatch.setattr(_ik_points, "_native_usable", lambda *args: False)  # the XLA program's buckets
    truth, _q, y, _R, _t = _synthetic(100, seed=11, noise_m=0.003)
    sizes = []
    solve_jit = _ik_points._solve_jit

    def recorded(*args, **kwargs):
        sizes.append(args[3].shape[0])  # the padded batch of points
        return solve_jit(*args, **kwargs)

    monkeypatch.setattr(_ik_points, "_solve_jit", recorded)
    one = jaxhand.solve_keypoints(truth, y)
    assert np.asarray(one.iterations).max() > _ik_points.FIRST_PASS_STEPS  # a second pass ran
    assert sizes == [128, 128]
    sizes.clear()
    monkeypatch.setattr(_ik_points, "SAME_PROGRAM_BUCKET", 0)
    monkeypatch.setattr(_ik_points, "REUSE_BUCKET", 0)
    two = jaxhand.solve_keypoints(truth, y)
    assert sizes[0] == 128 and set(sizes[1:]) == {_ik_points.STRAGGLER_BUCKET}
    for name in one._fields:
        np.testing.assert_array_equal(np.asarray(getattr(one, name)), np.asarray(getattr(two, name)))


def test_a_larger_batch_reuses_its_program_for_the_stragglers_until_that_costs_a_compile(monkeypatch):
    """Above SAME_PROGRAM_BUCKET and up to REUSE_BUCKET, a configuration that has not
    compiled the stragglers' program runs its second pass through the first pass's program
    until those padded passes have taken REUSE_BUDGET_S; then the stragglers' program, for
    good (ski rental), and every frame's answer the same bits whichever ran it."""
    from jaxhand import _ik_points

    monkeypatch.setattr(_ik_points, "_native_usable", lambda *args: False)  # the XLA program's buckets
    truth, _q, y, _R, _t = _synthetic(100, seed=11, noise_m=0.003)
    sizes = []
    solve_jit = _ik_points._solve_jit

    def recorded(*args, **kwargs):
        sizes.append(args[3].shape[0])
        return solve_jit(*args, **kwargs)

    monkeypatch.setattr(_ik_points, "_solve_jit", recorded)
    monkeypatch.setattr(_ik_points, "SAME_PROGRAM_BUCKET", 64)
    monkeypatch.setattr(_ik_points, "REUSE_BUDGET_S", 1e-9)  # spent by the first padded pass
    monkeypatch.setattr(_ik_points, "_padded_pass_s", {})
    runs = []
    for _ in range(3):
        sizes.clear()
        runs.append(jaxhand.solve_keypoints(truth, y))
        runs[-1].q.block_until_ready()
        assert sizes[0] == 128
        runs[-1] = (runs[-1], sorted(set(sizes[1:])))
    assert [s for _r, s in runs] == [[128], [_ik_points.STRAGGLER_BUCKET], [_ik_points.STRAGGLER_BUCKET]]
    assert list(_ik_points._padded_pass_s.values()) == [None]
    for sol, _s in runs[1:]:
        for name in sol._fields:
            np.testing.assert_array_equal(np.asarray(getattr(sol, name)), np.asarray(getattr(runs[0][0], name)))
    monkeypatch.setattr(_ik_points, "REUSE_BUCKET", 64)  # above it: the stragglers' program at once
    monkeypatch.setattr(_ik_points, "_padded_pass_s", {})
    sizes.clear()
    jaxhand.solve_keypoints(truth, y)
    assert sizes[0] == 128 and set(sizes[1:]) == {_ik_points.STRAGGLER_BUCKET}
    # a first pass at the stragglers' bucket compiles their program: no padded passes after it
    monkeypatch.setattr(_ik_points, "REUSE_BUCKET", 1024)
    monkeypatch.setattr(_ik_points, "REUSE_BUDGET_S", 1e9)
    monkeypatch.setattr(_ik_points, "_padded_pass_s", {})
    jaxhand.solve_keypoints(truth, y[:50])
    sizes.clear()
    jaxhand.solve_keypoints(truth, y)
    assert sizes[0] == 128 and set(sizes[1:]) == {_ik_points.STRAGGLER_BUCKET}


@pytest.mark.slow
def test_a_frames_answer_does_not_depend_on_how_it_was_batched(monkeypatch):
    """The XLA path runs an eager batch of 33 frames or more in two passes (12 steps, then
    the frames still going, afresh), a smaller batch and a user's jit in one pass whose LM
    restarts its damping at step 12, the kernel in one call that does the same: every way
    gives each frame the same answer and reports the same frames the same way (noisy
    frames, some running past 12 steps, where a pass that never restarts ends elsewhere)."""
    import jax

    from jaxhand import _ik_points

    truth, _q, y, _R, _t = _synthetic(64, seed=11, noise_m=0.003)
    y = y.copy()
    y[0] = np.nan
    kernel = jaxhand.solve_keypoints(truth, y)  # float64 on CPU: the kernel
    monkeypatch.setattr(_ik_points, "_native_usable", lambda *args: False)
    two_passes = jaxhand.solve_keypoints(truth, y)
    assert np.asarray(two_passes.iterations).max() > _ik_points.FIRST_PASS_STEPS
    small = [jaxhand.solve_keypoints(truth, y[i:i + 16]) for i in range(0, 64, 16)]
    small = jaxhand.KeypointSolution(*(np.concatenate([getattr(s, f) for s in small]) for f in small[0]._fields))
    jitted = jax.jit(lambda pts: jaxhand.solve_keypoints(truth, pts))(y)
    for other in (kernel, small, jitted):
        for name in ("result", "iterations"):
            np.testing.assert_array_equal(np.asarray(getattr(other, name)), np.asarray(getattr(two_passes, name)))
        np.testing.assert_allclose(np.asarray(other.q), np.asarray(two_passes.q), rtol=0, atol=1e-12)
    assert np.isnan(np.asarray(jitted.q)[0]).all() and int(jitted.result[0]) == 3


def test_a_mirrored_hand_is_reported_not_fitted():
    truth, _q, y, _R, _t = _synthetic(64, seed=4, side="left")
    right = truth.mirrored()
    good = jaxhand.solve_keypoints(truth, y)
    wrong = jaxhand.solve_keypoints(right, y)
    med_good = np.nanmedian(np.asarray(good.residual_mm), 1)
    med_wrong = np.nanmedian(np.asarray(wrong.residual_mm), 1)
    assert (med_good < 1e-3).all()
    assert np.median(med_wrong) > 5.0  # a left hand is no right hand in any posture
    assert (np.asarray(wrong.result)[med_wrong > 15.0] == 2).all()


# --- fit_keypoints ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def noisy():
    return _synthetic(400, seed=5, noise_m=0.001)


@pytest.mark.slow
def test_angles_and_their_errors_on_noisy_keypoints(noisy):
    truth, q, y, _R, _t = noisy
    fit = fitting.fit_keypoints(y, geometry=truth)
    err = fit.q - q
    rms = np.degrees(np.sqrt(np.mean(err ** 2)))
    assert rms < 4.5, rms  # the least-squares optimum is about 3.4 degrees
    cover = np.mean(np.abs(err) < 1.96 * fit.q_stderr)
    assert 0.90 <= cover <= 0.99, cover
    assert 0.9 < fit.noise_mm < 1.1  # estimated from the residuals
    assert (fit.status == 0).mean() > 0.99


def test_missing_points_confidence_and_outliers(noisy):
    truth, q, y, _R, _t = noisy
    y = y[:64].copy()
    y[:, 10] += 0.05  # middle PIP 5 cm off in every frame
    robust = fitting.fit_keypoints(y, geometry=truth)
    plain = fitting.fit_keypoints(y, geometry=truth, loss="l2")
    weighted = fitting.fit_keypoints(y, geometry=truth, loss="l2", confidence=np.where(np.arange(21) == 10, 0, 1))
    mid = slice(9, 14)

    def rms(f):
        return np.degrees(np.sqrt(np.mean((f.q[:, mid] - q[:64, mid]) ** 2)))

    assert rms(robust) < 0.6 * rms(plain)
    assert rms(weighted) < 6.0
    y[:, 10] = np.nan
    missing = fitting.fit_keypoints(y, geometry=truth)
    assert np.isnan(missing.residual_mm[:, 10]).all() and rms(missing) < 6.0


def test_bad_keypoint_input_is_named():
    truth, _q, y, _R, _t = _synthetic(63, seed=6)
    with pytest.raises(ValueError, match="millimetres or pixels"):
        fitting.fit_keypoints(y * 1000.0)
    with pytest.raises(ValueError, match="normalised"):
        fitting.fit_keypoints(y / 100.0)
    with pytest.raises(ValueError, match=r"\(N, 21, 3\)"):
        fitting.fit_keypoints(y[:, :20])
    with pytest.raises(ValueError, match="every keypoint is missing"):
        fitting.fit_keypoints(np.full((2, 21, 3), np.nan))
    fit = fitting.fit_keypoints(np.concatenate([y, np.full((1, 21, 3), np.nan)]), geometry=truth)
    assert (fit.status[:-1] == 0).all() and fit.status[-1] == 3  # the empty frame keeps its place


def test_rescaling_states_the_hand_length():
    truth, q, y, _R, _t = _synthetic(64, seed=7)
    fit = fitting.fit_keypoints(y * 3.0, hand_length=0.176, geometry=truth)
    assert abs(fit.scale - 1 / 3) < 0.02
    assert np.degrees(np.sqrt(np.mean((fit.q - q) ** 2))) < 3.0


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("fit_bases", [(0, 1, 2, 3, 4), (0, 1, 3, 4)])
def test_the_calibrations_length_and_base_jacobians_are_their_derivatives(side, fit_bases):
    """The calibration's derivatives of the keypoints in the 15 phalanx lengths and the
    bases' offsets (mm), read off the model's keypoints (a length moves the points distal
    to it along its bone), and in the angles (``marker_jacobian`` of the keypoints as
    markers), against ``jax.jacfwd`` through the kinematics, at postures up to the limits
    and a geometry away from the average."""
    from fitting._keypoint_fit import _geometry, _keypoint_point_model

    rng = np.random.default_rng(7)
    lim = jaxhand.joint_limits("active")
    q = rng.uniform(lim.lower, lim.upper, (6, 24))
    q[0] = lim.lower
    q[1] = lim.upper
    g = jaxhand.HandGeometry.from_hand_size(0.201, 0.091, side=side)
    theta = _keypoint_point_model(g, fit_bases).theta * rng.uniform(0.9, 1.1, 15 + 3 * len(fit_bases))
    theta[15:] = rng.normal(0.0, 3.0, 3 * len(fit_bases))
    pm = _keypoint_point_model(g, fit_bases, theta)
    leaves = (np.asarray(g.thumb_lengths), np.asarray(g.finger_lengths), np.asarray(g.bases))
    J = pm.theta_jacobian(q, np.asarray(pm.positions(q)))
    oracle = jax.jacfwd(lambda th: jaxhand.keypoints(_geometry(th, leaves, side, fit_bases), jnp.asarray(q)))(
        jnp.asarray(theta))
    np.testing.assert_allclose(J, np.asarray(oracle), rtol=0, atol=1e-12)
    assert np.abs(J).max() > 1e-4  # m per mm: not vacuous
    # and the angles' Jacobian, the keypoints as markers at their links' ends
    Jq = np.asarray(pm.jacobian(q))
    oracle_q = jax.vmap(jax.jacfwd(lambda x: jaxhand.keypoints(_geometry(theta, leaves, side, fit_bases), x)))(
        jnp.asarray(q))
    np.testing.assert_allclose(Jq, np.asarray(oracle_q), rtol=0, atol=1e-12)


def test_the_fits_per_frame_algebra_in_chunks_gives_the_same_answers(monkeypatch):
    """``fit_keypoints`` holds at most ``FRAME_CHUNK`` frames' Jacobians at once: in chunks
    of 16 (three of them, the last short) its calibration, angles and errors are the one
    chunk's to rounding."""
    from fitting import _keypoint_fit

    _truth, _q, y, _R, _t = _synthetic(40, seed=5, noise_m=0.001)
    whole = fitting.fit_keypoints(y, calibrate=True)
    monkeypatch.setattr(_keypoint_fit, "FRAME_CHUNK", 16)
    chunked = fitting.fit_keypoints(y, calibrate=True)
    cal = [np.array([f.calibration[k][n] for n in f.calibration["names"]]) for f in (whole, chunked)
           for k in ("values_mm", "stderr_mm")]
    np.testing.assert_allclose(cal[2], cal[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(cal[3], cal[1], rtol=1e-9)
    np.testing.assert_allclose(chunked.q, whole.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(chunked.q_stderr, whole.q_stderr, rtol=1e-8)
    assert chunked.calibration["steps"] == whole.calibration["steps"]


@pytest.mark.slow
def test_a_float32_calibration_lands_where_float64s_does(tmp_path):
    """Without ``jax_enable_x64`` (the CLI, a user's script) the fit runs in float32: in a
    fresh process its calibrated lengths and bases are within a tenth of a standard error
    of float64's. (A float32 answer clipped to its limit is the float32 limit, 6e-8 rad
    from float64's: taken for a free joint, it left the Schur complement's gradient wrong
    and the calibration 9 standard errors away, stopped after 2 steps.)"""
    _truth, _q, y, _R, _t = _synthetic(1000, seed=8, noise_m=0.001, length=0.171)
    np.save(tmp_path / "y.npy", y)
    script = textwrap.dedent(f"""
        import json, warnings, numpy as np, fitting
        warnings.simplefilter("ignore")
        fit = fitting.fit_keypoints(np.load({str(tmp_path / "y.npy")!r}), calibrate=True)
        c = fit.calibration
        print(json.dumps({{"dtype": str(fit.q.dtype), "values": [c["values_mm"][n] for n in c["names"]],
                          "q": np.nanmedian(fit.q, 0).tolist()}}))
    """)
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    out = json.loads(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True,
                                    env=env).stdout.strip().splitlines()[-1])
    fit = fitting.fit_keypoints(y, calibrate=True)
    names = fit.calibration["names"]
    v64 = np.array([fit.calibration["values_mm"][n] for n in names])
    se = np.array([fit.calibration["stderr_mm"][n] for n in names])
    z = np.abs(np.array(out["values"]) - v64) / se
    assert out["dtype"] == "float32" and np.max(z) < 0.1, dict(zip(names, z.round(3)))
    np.testing.assert_allclose(out["q"], np.nanmedian(fit.q, 0), atol=2e-3)


@pytest.mark.slow
def test_calibration_recovers_the_lengths():
    truth, q, y, _R, _t = _synthetic(1000, seed=8, noise_m=0.001, length=0.171)
    fit = fitting.fit_keypoints(y, calibrate=True)
    L = truth.link_lengths_mm()
    cal = fit.calibration
    for name in fitting.CALIBRATED_LINKS:
        assert abs(cal["values_mm"][name] - L[name]) < 1.0, name
        assert cal["stderr_mm"][name] < 0.5
    assert cal["converged"] and "index_L4" in cal["kept"]
    # the errors are honest: the truth within 3 standard errors
    z = [(cal["values_mm"][n] - L[n]) / cal["stderr_mm"][n] for n in fitting.CALIBRATED_LINKS]
    assert np.max(np.abs(z)) < 4.0, z


# --- files and the command --------------------------------------------------------------

def test_keypoint_files(tmp_path):
    truth, q, y, _R, _t = _synthetic(5, seed=9)
    csv = tmp_path / "k.csv"
    cols = [f"{n}_{a}_mm" for n in jaxhand.KEYPOINT_NAMES for a in "xyz"]
    rows = (y * 1000).reshape(5, -1)
    lines = ["time_s,side," + ",".join(cols)] + [f"{i / 30},left," + ",".join(f"{v:.6f}" for v in r)
                                                 for i, r in enumerate(rows)]
    lines[3] = lines[3].replace(f"{rows[2, 0]:.6f}", "", 1)  # an empty cell: a missing coordinate
    csv.write_text("\n".join(lines) + "\n")
    (seq,) = read_keypoints(csv)
    assert seq.side == "left" and seq.time_s[1] == pytest.approx(1 / 30)
    assert np.isnan(seq.points[2, 0, 0]) and np.allclose(seq.points[3], y[3], atol=1e-9)
    np.save(tmp_path / "k.npy", y)
    np.testing.assert_array_equal(read_keypoints(tmp_path / "k.npy")[0].points, y)
    pb = "classifications {\n  classification {\n    label: \"Left\"\n  }\n}\nworld_landmarks {\n" + "".join(
        f"  landmark {{\n    x: {p[0]}\n    y: {p[1]}\n    z: {p[2]}\n  }}\n" for p in y[0]) + "}\n"
    (tmp_path / "h.pbtxt").write_text(pb)
    (seq,) = read_keypoints(tmp_path / "h.pbtxt")
    assert seq.side == "left" and np.allclose(seq.points[0], y[0])
    js = [{"worldLandmarks": [{"landmark": [{"x": p[0], "y": p[1], "z": p[2]} for p in f]}],
           "handedness": [{"classification": [{"label": "Right"}]}]} for f in y[:2]]
    (tmp_path / "h.json").write_text(json.dumps(js))
    (seq,) = read_keypoints(tmp_path / "h.json")
    assert seq.side == "right" and seq.points.shape == (2, 21, 3)
    (tmp_path / "bad.pbtxt").write_text("world_landmarks {\n  landmark { x: 1 }\n")
    with pytest.raises(RecordingError, match="unterminated"):
        read_keypoints(tmp_path / "bad.pbtxt")
    (tmp_path / "img.pbtxt").write_text("landmarks {\n" + "  landmark { x: 0.5 y: 0.5 z: 0 }\n" * 21 + "}\n")
    with pytest.raises(RecordingError, match="no world_landmarks"):
        read_keypoints(tmp_path / "img.pbtxt")
    bad = csv.read_text().splitlines()
    bad[2] = bad[2].replace(f"{rows[1, 5]:.6f}", "abc", 1)
    (tmp_path / "bad.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(RecordingError, match=r"bad.csv:3: column .*abc"):
        read_keypoints(tmp_path / "bad.csv")


def test_fit_keypoints_command(tmp_path, capsys):
    from jaxhand.cli import main

    truth, q, y, _R, _t = _synthetic(64, seed=10, noise_m=0.0005)
    np.save(tmp_path / "k.npy", y)
    out = tmp_path / "fit.csv"
    assert main(["fit-keypoints", str(tmp_path / "k.npy"), str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["sequences"][0]["status"] == {"converged": 64}
    back = jaxhand.read_postures(out)
    assert np.degrees(np.sqrt(np.mean((back - q) ** 2))) < 4.0
    assert (tmp_path / "fit.json").exists() and (tmp_path / "fit.png").stat().st_size > 10_000
    assert main(["fit-keypoints", str(tmp_path / "k.npy"), str(out)]) == 2  # exists: needs --force
    assert "--force" in capsys.readouterr().err
    assert main(["fit-keypoints", str(tmp_path / "k.npy"), str(tmp_path / "fit.txt")]) == 2


@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.integers(1, 23)),
                  elements=st.one_of(st.sampled_from([0.0, 1.0, 1.0, np.nan, np.inf]), st.floats(-5, 5))),
       st.data())
def test_the_residual_median_is_nanmedian(x, data):
    """The solvers' per-frame median residual (exact rank selection instead of a sort)
    equals ``np.nanmedian`` over the present entries, ties, NaN and inf included."""
    import warnings

    import jax.numpy as jnp

    from jaxhand._ik_points import _median_present

    present = data.draw(hnp.arrays(bool, x.shape))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # rows without any: NaN
        expected = np.nanmedian(np.where(present, x, np.nan), axis=-1)
    np.testing.assert_array_equal(np.asarray(_median_present(jnp.asarray(x), jnp.asarray(present))), expected)
