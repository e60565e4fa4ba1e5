import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import data_synth as ds
import fitting
import jaxhand
from jaxhand import CouplingTable, HandGeometry, Relation, coupling_table, joint_index
from fitting._geometry_fit import LENGTH_NAMES, _geometry_lengths_mm

FRAMES = 1500


def _marker_data(seed, frames=FRAMES):
    u = ds.sample_users(1, seed)[0]
    rec = ds.grasp_recording(u.geometry, "free", frames, seed=seed)
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=seed + 1, noise_mm=1.0, occlusion_rate=0.02)
    return u, rec.q, m


@pytest.mark.slow
def test_link_lengths_recovered_for_20_users_within_1mm_and_calibrated_intervals():
    inside, total, worst = 0, 0, 0.0
    for seed in range(20):
        u, q, m = _marker_data(100 + seed)
        init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
        with warnings.catch_warnings():
            warnings.simplefilter("error", fitting.IdentifiabilityWarning)
            f = fitting.calibrate_geometry(q, markers=m, initial=init)
        assert f.converged and not f.undetermined
        truth = _geometry_lengths_mm(u.geometry)
        for n in LENGTH_NAMES:
            err = abs(f.values_mm[n] - truth[n])
            worst = max(worst, err)
            lo, hi = f.interval_mm(n, 2.0)
            inside += lo <= truth[n] <= hi
            total += 1
    assert worst < 1.0
    # 2-sigma intervals should hold the truth ~95 % of the time (380 lengths)
    assert 0.90 <= inside / total <= 0.995, inside / total


def test_fitted_geometry_beats_the_anthropometric_default_on_held_out_frames():
    u, q, m = _marker_data(7, 2000)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    f = fitting.calibrate_geometry(q[:1500], markers=m[:1500], initial=init)
    ev = f.evaluate(q[1500:], m[1500:], init)
    assert ev["fitted"] < ev["baseline"] and ev["improvement_mm"] > 0.3
    assert "fitted (mm)" in f.report(u.geometry)


def test_marker_frame_and_bases_options():
    u = ds.sample_users(1, 9)[0]
    rec = ds.grasp_recording(u.geometry, "free", FRAMES, seed=9)
    R = np.array([[np.cos(0.1), -np.sin(0.1), 0], [np.sin(0.1), np.cos(0.1), 0], [0, 0, 1.0]])
    t = np.array([0.01, -0.02, 0.005])
    m, _ = ds.marker_positions(u.geometry, rec.q, seed=1, noise_mm=0.5, wrist_offset=(R, t))
    f = fitting.calibrate_geometry(rec.q, markers=m, initial=HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side),
                                   fit_marker_frame=True)
    Rf, tf = f.marker_frame
    np.testing.assert_allclose(Rf, R, atol=2e-3)
    np.testing.assert_allclose(tf, t, atol=1e-3)
    # base positions along each finger trade off with L4 when the CMC barely moves: named, not guessed
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        fb = fitting.calibrate_geometry(rec.q, markers=m, initial=u.geometry, fit_bases=True, fit_marker_frame=True)
    assert fb.undetermined and all(np.isnan(fb.values_mm[n]) for n in fb.undetermined)


def test_pinches_with_measured_hand_length_within_3mm():
    u = ds.sample_users(1, 4)[0]
    rec = ds.grasp_recording(u.geometry, "pinch", 1500, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        f = fitting.calibrate_geometry(rec.q, pinches=rec.pinch_finger, hand_length=u.hand_length + 0.002,
                                       hand_breadth=u.hand_breadth, anthropometric_prior=True,
                                       initial=HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side))
    truth = _geometry_lengths_mm(u.geometry)
    determined = [n for n in LENGTH_NAMES if n not in f.undetermined]
    assert {"thumb_L1", "thumb_L2", "index_L5", "middle_L5"} <= set(determined)
    assert all(abs(f.values_mm[n] - truth[n]) < 3.0 for n in determined)
    assert any(n.startswith("ring") for n in f.undetermined)  # ring lengths: not in any pinch


def test_bounded_variant_through_jaxopt():
    u, q, m = _marker_data(12, 400)
    init = HandGeometry.from_hand_size(u.hand_length, u.hand_breadth, u.side)
    f_lm = fitting.calibrate_geometry(q, markers=m, initial=init)
    f_b = fitting.calibrate_geometry(q, markers=m, initial=init, method="lbfgsb")
    for n in LENGTH_NAMES:
        assert abs(f_lm.values_mm[n] - f_b.values_mm[n]) < 0.05
    # tight bounds: the solution stays inside and says so
    f_t = fitting.calibrate_geometry(q, markers=m, initial=init.astype(jnp.float64), method="lbfgsb", bounds=(0.999, 1.001))
    L0 = _geometry_lengths_mm(init)
    assert all(0.999 * L0[n] - 1e-6 <= f_t.values_mm[n] <= 1.001 * L0[n] + 1e-6 for n in LENGTH_NAMES)
    assert any("at a bound" in note for note in f_t.notes)


def test_minimize_bounded_adapter():
    fun = lambda x: jnp.sum((x - jnp.array([2.0, -3.0])) ** 2)  # noqa: E731
    r = fitting.minimize_bounded(fun, np.zeros(2), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(r.x, [1.0, -1.0], atol=1e-6)
    assert r.at_bound.all()
    r = fitting.minimize_bounded(fun, np.zeros(2), np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    np.testing.assert_allclose(r.x, [2.0, -3.0], atol=1e-6)
    assert not r.at_bound.any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(postures=np.zeros((5, 24)), markers=np.zeros((5, 5, 3))), "too few"),
        (dict(postures=np.zeros((50, 24)), markers=np.full((50, 5, 3), np.nan)), "too few"),
        (dict(postures=np.full((50, 24), 40.0), markers=np.zeros((50, 5, 3))), "degrees"),
        (dict(postures=np.zeros((50, 24)), markers=np.full((50, 5, 3), 100.0)), "millimetres"),
        (dict(postures=np.zeros((50, 24)), pinches=np.ones(50, int)), "scale"),
        (dict(postures=np.zeros((50, 24))), "markers, pinches"),
    ],
)
def test_degenerate_calibration_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        fitting.calibrate_geometry(**kwargs)


def test_joint_that_never_moves_is_reported_not_guessed():
    u = ds.sample_users(1, 2)[0]
    q = ds.grasp_recording(u.geometry, "free", 600, seed=2).q
    q[:, joint_index("index_dip_flex")] = 0.0
    q[:, joint_index("index_pip_flex")] = 0.0  # index PIP and DIP never move: L5, L6, L7 of the index trade off
    m, _ = ds.marker_positions(u.geometry, q, seed=1)
    with pytest.warns(fitting.IdentifiabilityWarning, match="index_L"):
        f = fitting.calibrate_geometry(q, markers=m, initial=u.geometry)
    assert {"index_L6", "index_L7"} & set(f.undetermined)
    assert all(np.isnan(f.values_mm[n]) for n in f.undetermined)


def test_contradictory_pinches_warn():
    u = ds.sample_users(1, 4)[0]
    rec = ds.grasp_recording(u.geometry, "pinch", 800, seed=5)
    wrong = np.where(rec.pinch_finger > 0, 4, -1)  # claims the little finger was touched
    with pytest.warns(fitting.IdentifiabilityWarning, match="contradict"):
        fitting.calibrate_geometry(rec.q, pinches=wrong, hand_length=u.hand_length, hand_breadth=u.hand_breadth,
                                   anthropometric_prior=True)


# --- sensors ------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [18, 22])
def test_sensor_calibration_recovers_gains_and_offsets(n):
    u = ds.sample_users(1, 3)[0]
    q = np.concatenate([ds.grasp_recording(u.geometry, g, 600, seed=k).q for k, g in enumerate(("free", "circular"))])
    wrist = np.zeros((len(q), 2))
    wrist[:, 0] = np.radians(20) * np.sin(np.arange(len(q)) / 50)
    wrist[:, 1] = np.radians(10) * np.cos(np.arange(len(q)) / 70)
    model = ds.CyberGloveModel(n, seed=6, side=u.side)
    raw = model.to_raw(q, wrist)
    fit = fitting.fit_sensor_calibration(raw, q, wrist, side=u.side)
    np.testing.assert_array_less(np.abs(fit.gains_deg / model.gains - 1), 0.02)
    np.testing.assert_array_less(np.abs(fit.offsets - model.offsets), 1.0)
    assert abs(fit.thumb_cross - model.thumb_cross) < 0.05
    # the calibration turns raw values back into angles
    qq = fit.calibration.apply(raw)
    for j in model.measured_joints():
        assert np.degrees(np.abs(qq[:, joint_index(j)] - q[:, joint_index(j)])).mean() < 1.5
    aff = fitting.fit_sensor_calibration(raw, q, wrist, model="affine")
    assert np.degrees(np.abs(aff.calibration.apply(raw) - q)).mean() < 2.0
    with pytest.raises(ValueError, match="moves less than"):
        fitting.fit_sensor_calibration(raw, np.zeros_like(q))


# --- couplings ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dip_035():
    u = ds.sample_users(1, 2)[0]
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): 1 / 0.35})
    rec = ds.grasp_recording(u.geometry, "circular", 3000, seed=1, couplings=table, deviation_deg=2.0)
    return rec.q


def test_regression_finds_ratios_that_differ_from_the_paper(dip_035):
    fit = fitting.fit_couplings(dip_035, "circular")
    pair = ("index_pip_flex", "index_dip_flex")
    lo, hi = fit.interval[pair]
    assert lo <= 1 / 0.35 <= hi and not lo <= 1.5 <= hi
    assert abs(fit.ratio[("middle_pip_flex", "middle_dip_flex")] - 1.5) < 0.05
    table = fit.table()
    assert table.relation_for("index_pip_flex").ratio == pytest.approx(fit.ratio[pair])
    d = jaxhand.ReducedDescription.from_table(table)
    assert d.names == jaxhand.reduced_description("circular-9").names
    # errors in variables: mid-chain relations have noise in both joints
    eiv = fitting.fit_couplings(dip_035, "circular", method="deming")
    assert abs(eiv.ratio[("index_mcp_flex", "index_pip_flex")] - 4 / 3) < 0.05
    assert "paper" in fit.summary()


def test_per_user_and_pooled():
    users = ds.sample_users(3, 21)
    qs, labels = [], []
    for k, u in enumerate(users):
        q = ds.grasp_recording(u.geometry, "prismatic", 800, seed=k, deviation_deg=2.0).q
        qs.append(q)
        labels += [k] * len(q)
    res = fitting.fit_couplings(np.concatenate(qs), "prismatic", groups=np.array(labels))
    assert set(res) == {0, 1, 2, "pooled"}
    assert abs(res["pooled"].ratio[("index_pip_flex", "index_dip_flex")] - 2.0) < 0.05


@pytest.mark.parametrize(
    "q, match",
    [
        (np.zeros((10, 24)), "too few"),
        (np.zeros((200, 24)), "never moves"),
        (np.full((200, 24), np.nan), "all NaN"),
        (np.full((200, 24), 30.0), "degrees"),
    ],
)
def test_degenerate_coupling_input(q, match):
    with pytest.raises(ValueError, match=match):
        fitting.fit_couplings(q, "circular")


# --- emcee ---------------------------------------------------------------------------------

def test_emcee_posterior_reports_convergence_and_saves_chains(dip_035, tmp_path):
    path = tmp_path / "chain.npz"
    p = fitting.sample_couplings(dip_035, "circular", walkers=40, steps=1500, max_steps=6000, seed=3, chain_path=path)
    pair = ("index_pip_flex", "index_dip_flex")
    lo, hi = p.interval[pair]
    assert lo < 1 / 0.35 < hi and p.contradicts_paper()[pair]
    assert 0.15 < p.acceptance < 0.7 and p.ess.min() > 100
    assert ("converged" in p.message) and (p.converged == ("NOT" not in p.message))
    saved = np.load(path, allow_pickle=False)
    assert saved["chain"].shape == (p.steps, 40, 15)
    p2 = fitting.sample_couplings(dip_035, "circular", walkers=40, steps=1500, max_steps=6000, seed=3)
    np.testing.assert_array_equal(p.chain, p2.chain)  # seeded, reproducible
    assert "data contradict it" in p.summary()


def test_log_posterior_is_minus_inf_outside_the_support_never_nan(dip_035):
    from fitting._posterior import _sufficient_stats, make_log_posterior

    table = coupling_table("circular")
    stats, taus, _ = _sufficient_stats(dip_035, table, False)
    lp = make_log_posterior(stats, taus, False, ratio_bounds=(-5, 5))
    th = np.ones((4, len(table)))
    th[1, 0] = 7.0
    th[2, 3] = np.inf
    th[3, 2] = -6.0
    out = lp(th)
    assert np.isfinite(out[0]) and np.all(out[1:] == -np.inf) and not np.isnan(out).any()


@pytest.mark.slow
def test_emcee_intervals_cover_the_true_ratio_90_to_99_percent():
    u = ds.sample_users(1, 2)[0]
    true = 1 / 0.35
    table = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): true})
    sub = CouplingTable([Relation("index_pip_flex", "index_dip_flex", true)], "pip")
    hits = 0
    for k in range(100):
        q = ds.grasp_recording(u.geometry, "circular", 1200, seed=1000 + k, couplings=table, deviation_deg=2.0).q
        p = fitting.sample_couplings(q, sub, walkers=16, steps=600, chunk=600, seed=k)
        lo, hi = p.interval[("index_pip_flex", "index_dip_flex")]
        hits += lo <= true <= hi
    assert 90 <= hits <= 99, hits


def test_hierarchical_population_ratio():
    users = ds.sample_users(4, 31)
    by_user = {}
    for k, u in enumerate(users):
        r = 1 / (0.3 + 0.03 * k)
        t = coupling_table("circular").with_ratios({("index_pip_flex", "index_dip_flex"): r})
        by_user[k] = ds.grasp_recording(u.geometry, "circular", 800, seed=k, couplings=t, deviation_deg=1.0).q
    out = fitting.sample_hierarchical(by_user, "circular", pairs=[("index_pip_flex", "index_dip_flex")], walkers=24,
                                      steps=1500, seed=1)
    res = out[("index_pip_flex", "index_dip_flex")]
    lo, hi = res["mu"][1]
    truths = [1 / (0.3 + 0.03 * k) for k in range(4)]
    assert lo < np.mean(truths) < hi
    assert all(abs(res["users"][k] - truths[k]) < 0.1 for k in range(4))
